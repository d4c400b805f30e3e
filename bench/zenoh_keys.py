"""What a subscriber's Zenoh receive threads cost when its session has declared many keys, and
what declaring the keys it receives (`ZenohBus.expect`) saves.

    python bench/zenoh_keys.py [--keys 1000] [--duration-s 12]

A router, one publisher putting `--keys` keys once a second (1.2 KB each, as a fleet's
estimates), and three subscribers of `t/*/sensors` at once, clients of the router: one with
nothing declared, one with two publishers a key declared (a diagnosis shard's `diagnosed` and
`alerts`), one with those publishers and the incoming keys declared too. Prints each
subscriber's CPU by thread name (Zenoh's receive threads are `rx-*`; zenoh-python runs the
callbacks on them) over `--duration-s`, in percent of one core, and the messages it got.
"""

from __future__ import annotations

import argparse
import collections
import multiprocessing as mp
import os
import sys
import time

CLOCK_TICKS = os.sysconf("SC_CLK_TCK")
VARIANTS = ("nothing declared", "publishers declared", "publishers and incoming keys declared")


def _thread_cpu_s() -> collections.Counter:
    """This process's CPU seconds so far, by thread name."""
    out: collections.Counter = collections.Counter()
    for tid in os.listdir("/proc/self/task"):
        try:
            stat = open(f"/proc/self/task/{tid}/stat").read()
        except FileNotFoundError:
            continue
        name = stat[stat.index("(") + 1:stat.rindex(")")]
        fields = stat.rsplit(")", 1)[1].split()
        out[name] += (int(fields[11]) + int(fields[12])) / CLOCK_TICKS
    return out


def _router(hub: str, stop):
    from fdir.service import zenoh_io

    session = zenoh_io.open_session(listen=[hub], mode="router")
    stop.wait()
    session.close()


def _publisher(hub: str, keys: int, duration_s: float, stop):
    import zenoh

    from fdir.service import zenoh_io

    session = zenoh_io.open_session(connect=[hub], mode="client")
    publishers = [session.declare_publisher(f"t/{i}/sensors",
                                            congestion_control=zenoh.CongestionControl.BLOCK)
                  for i in range(keys)]
    payload = b"x" * 1200
    start = time.monotonic()
    second = 0
    while not stop.is_set() and time.monotonic() - start < duration_s:
        while time.monotonic() < start + second:
            time.sleep(0.001)
        for publisher in publishers:
            publisher.put(payload)
        second += 1
    session.close()


def _subscriber(hub: str, keys: int, variant: int, warmup_s: float, duration_s: float,
                results):
    import zenoh

    from fdir.service import zenoh_io

    session = zenoh_io.open_session(connect=[hub], mode="client")
    kept = []
    if variant >= 1:
        kept += [session.declare_publisher(f"t/{i}/{kind}",
                                           congestion_control=zenoh.CongestionControl.BLOCK)
                 for i in range(keys) for kind in ("diagnosed", "alerts")]
    if variant >= 2:
        kept += [session.declare_keyexpr(f"t/{i}/sensors") for i in range(keys)]
    got = [0]

    def on_sample(sample):
        got[0] += 1

    subscriber = session.declare_subscriber("t/*/sensors", on_sample)
    time.sleep(warmup_s)
    before, n0 = _thread_cpu_s(), got[0]
    time.sleep(duration_s)
    after, n1 = _thread_cpu_s(), got[0]
    subscriber.undeclare()
    session.close()
    by_thread = {name: 100.0 * (after[name] - before[name]) / duration_s for name in after}
    results.put((variant, by_thread, n1 - n0))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--keys", type=int, default=1000)
    parser.add_argument("--duration-s", type=float, default=12.0)
    args = parser.parse_args(argv)
    if args.keys < 1 or args.duration_s <= 0:
        parser.error("--keys must be >= 1 and --duration-s > 0")
    from fdir.service import zenoh_io

    ctx = mp.get_context("spawn")
    hub = f"tcp/127.0.0.1:{zenoh_io.free_port()}"
    stop, results = ctx.Event(), ctx.Queue()
    router = ctx.Process(target=_router, args=(hub, stop))
    router.start()
    time.sleep(2.0)
    warmup_s = 5.0
    subscribers = [ctx.Process(target=_subscriber,
                               args=(hub, args.keys, v, warmup_s, args.duration_s, results))
                   for v in range(len(VARIANTS))]
    for p in subscribers:
        p.start()
    time.sleep(2.0)
    publisher = ctx.Process(target=_publisher,
                            args=(hub, args.keys, warmup_s + args.duration_s + 2.0, stop))
    publisher.start()
    try:
        rows = sorted(results.get(timeout=120) for _ in subscribers)
    finally:
        stop.set()
        for p in [publisher, *subscribers, router]:
            p.join(timeout=20)
            if p.is_alive():
                p.kill()
    print(f"{args.keys} keys a second through a router, {args.duration_s:g} s; "
          "subscriber CPU in % of one core")
    for variant, by_thread, messages in rows:
        rx = sum(v for name, v in by_thread.items() if name.startswith("rx-"))
        print(f"  {VARIANTS[variant]:<40} rx {rx:5.1f} %, all threads "
              f"{sum(by_thread.values()):5.1f} %, {messages} messages")
    return 0


if __name__ == "__main__":
    sys.exit(main())
