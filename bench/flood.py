"""Memory under a flood: 50 payloads of 5 MB, then 20 000 valid 4 KB messages to a handler
that is slower than they arrive, sent by another process (a Zenoh router) to a ZenohBus
client here. Prints the receiver's resident memory growth and what it dropped, by reason
(docs/performance.md).

    python bench/flood.py
"""

from __future__ import annotations

import resource
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from fdir import telemetry  # noqa: E402
from fdir.service import zenoh_io  # noqa: E402
from zenoh_helpers import until  # noqa: E402


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def diagnosed(i: int, pad: int = 0) -> bytes:
    message = telemetry.encode({
        "satellite": "sat-f", "time": "2026-03-20T00:00:00Z", "t_s": float(i),
        "session": "flood", "sequence": i, "source": {"session": "s", "sequence": i},
        "commands": 0})
    return b" " * pad + message


SENDER = """
import select, sys, time
import zenoh
from fdir import telemetry
from fdir.service import zenoh_io
sys.path.insert(0, sys.argv[2])
from flood import diagnosed
session = zenoh_io.open_session(listen=[sys.argv[1]], mode="router")
print("up", flush=True)
key = telemetry.key("sat-f", "diagnosed")
probe = telemetry.encode({"satellite": "sat-f", "time": "2026-03-20T00:00:00Z", "t_s": 0.0,
                          "session": "probe", "sequence": 0,
                          "source": {"session": "s", "sequence": 0}, "commands": 0})
while not select.select([sys.stdin], [], [], 0.05)[0]:
    session.put(key, probe)
sys.stdin.readline()
big = b" " * (5 * 2**20) + diagnosed(0)
block = zenoh.CongestionControl.BLOCK  # count at the receiver all that was sent
for _ in range(50):
    session.put(key, big, congestion_control=block)
for i in range(int(sys.argv[3])):
    session.put(key, diagnosed(i, pad=4000), congestion_control=block)
print("sent", flush=True)
sys.stdin.readline()
session.close()
"""


def main():
    small = 20_000
    hub = f"tcp/127.0.0.1:{zenoh_io.free_port()}"
    sender = subprocess.Popen([sys.executable, "-c", SENDER, hub, str(Path(__file__).parent),
                               str(small)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True)
    assert sender.stdout.readline().strip() == "up"
    session = zenoh_io.open_session(connect=[hub], mode="client")
    receiver = zenoh_io.ZenohBus(session)
    try:
        handled, release = [], threading.Event()

        def slow(key, message):
            if message["session"] == "flood":
                release.wait(30)
            handled.append(message["session"])

        receiver.subscribe(telemetry.all_satellites("diagnosed"), slow)
        until(lambda: bool(handled), 30, "routed")
        until(receiver.idle, 10, "probes handled")
        before = rss_mb()
        started = time.perf_counter()
        sender.stdin.write("go\n")
        sender.stdin.flush()
        assert sender.stdout.readline().strip() == "sent"
        until(lambda: receiver.dropped["oversize"] == 50 and
              receiver.dropped["queue_full"] + receiver._queue.qsize() >= small - 1, 60,
              "every message queued or dropped")
        peak = rss_mb()
        release.set()
        until(receiver.idle, 60, "drained")
        wall = time.perf_counter() - started
        flood = handled.count("flood")
        print(f"received 50 x 5 MB + {small} x 4 KB in {wall:.1f} s; receiver RSS "
              f"{before:.0f} -> {peak:.0f} MB at the peak (+{peak - before:.0f} MB; queue "
              f"limit {receiver.max_queued_bytes / 2**20:.0f} MB); dropped "
              f"{dict(receiver.dropped)}; handled {flood}; all accounted for: "
              f"{flood + receiver.dropped['queue_full'] == small}")
    finally:
        receiver.close()
        session.close()
        sender.stdin.write("end\n")
        sender.stdin.flush()
        sender.wait(timeout=30)


if __name__ == "__main__":
    main()
