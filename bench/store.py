"""Alert queries on a full store: 1 000 000 alerts bulk-loaded into a SQLite file and into a
PostgreSQL database (a throwaway server started here, as the tests do, unless --postgresql
names an empty database), spread over satellites, sensors, kinds, severities, detectors and a
year of time, then the queries GET /alerts makes (AlertStore.alerts: the count of matches and
one page, every filter the endpoint takes, with offset and limit), timed in process.

    python bench/store.py [--alerts 1000000] [--queries 1200] [--backends sqlite,postgresql]
                          [--postgresql URL] [--seed 1] [--summary-json FILE]

Prints, per backend and per kind of query, the number timed, p50/p99/max of the wall time
and of the CPU time (this thread's and the PostgreSQL backend's: on a shared machine the wall
time also holds the waits for a CPU), and the load time; the goal is p99 <= 20 ms for every
kind on both backends (docs/performance.md).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from fdir.service.store import AlertStore  # noqa: E402
from fdir.telemetry import SENSORS, SEVERITIES  # noqa: E402

YEAR_S = 365 * 86400.0
SATELLITES = tuple(f"sat-{i:02d}" for i in range(1, 25))
DETECTORS = ("innovation-chi2/2(p=0.999)", "rf@1 (random-forest+random-forest@0123abcd)",
             "rf@2 (random-forest+random-forest@4567ef01)")
DETECTOR_SHARE = (0.6, 0.25, 0.15)
MODELS = ("innovation-chi2/2(p=0.999)", "rf@1", "rf@2")
SEVERITY_SHARE = (0.5, 0.3, 0.15, 0.05)
SENSOR_SHARE = (0.35, 0.25, 0.25, 0.15)
KIND_SHARE = {"sensor": 0.92, "telemetry_gap": 0.06, "process_lost": 0.02}
LOST = ("satellite", "estimator", "diagnose")
OPEN_SHARE = 0.02
COLUMNS = ("id", "satellite", "sensor", "severity", "status", "detector", "opened_t_s",
           "updated_t_s", "closed_t_s", "opened_sequence", "peak_statistic", "threshold",
           "reason", "created_at", "acked", "acked_at", "acked_by", "opened_time",
           "updated_time", "source_session", "source_sequence", "close_reason", "kind",
           "peak_severity")
CHUNK = 20_000


def iso(t_s: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(1.7e9 + t_s))


def alert_rows(n: int, seed: int):
    """n alert rows in the order a diagnosis writes them (by opening time), in chunks."""
    rng = np.random.default_rng(seed)
    opened = np.sort(rng.uniform(0.0, YEAR_S, n))
    satellite = rng.choice(len(SATELLITES), n, p=_zipf(len(SATELLITES)))
    kind = rng.choice(list(KIND_SHARE), n, p=list(KIND_SHARE.values()))
    sensor = np.where(kind == "sensor", rng.choice(SENSORS, n, p=SENSOR_SHARE),
                      np.where(kind == "telemetry_gap", "telemetry", rng.choice(LOST, n)))
    severity = rng.choice(SEVERITIES, n, p=SEVERITY_SHARE)
    detector = rng.choice(DETECTORS, n, p=DETECTOR_SHARE)
    is_open = rng.random(n) < OPEN_SHARE
    duration_s = rng.exponential(300.0, n)
    statistic = rng.uniform(26.0, 400.0, n)
    acked = rng.random(n) < 0.3
    for start in range(0, n, CHUNK):
        rows = []
        for i in range(start, min(n, start + CHUNK)):
            t, closed = float(opened[i]), not is_open[i]
            end = t + float(duration_s[i])
            rows.append((
                f"{SATELLITES[satellite[i]]}-{i}", SATELLITES[satellite[i]], str(sensor[i]),
                str(severity[i]), "closed" if closed else "open", str(detector[i]), t,
                end if closed else t, end if closed else None, i, float(statistic[i]), 25.9,
                "innovation above threshold", iso(t), int(acked[i]),
                iso(end) if acked[i] else None, "operator" if acked[i] else None, iso(t),
                iso(end), "bench", i, "back within limits" if closed else None,
                str(kind[i]), str(severity[i])))
        yield rows


def _zipf(k: int) -> np.ndarray:
    weights = 1.0 / np.arange(1, k + 1) ** 0.6
    return weights / weights.sum()


def load(store: AlertStore, n: int, seed: int) -> float:
    """Bulk-load n alerts (COPY on PostgreSQL, executemany on SQLite); the load's seconds."""
    started = time.perf_counter()
    if store.dialect == "postgresql":
        conn = store._backend.db.conn
        with conn.transaction(), conn.cursor() as cursor:
            with cursor.copy(f"COPY alerts ({', '.join(COLUMNS)}) FROM STDIN") as copy:
                for rows in alert_rows(n, seed):
                    for row in rows:
                        copy.write_row(row)
        store.rebuild_tallies()
        # what autovacuum does after a load: statistics, and the visibility map that lets
        # the counts read the indexes alone
        conn.execute("VACUUM ANALYZE alerts")
    else:
        insert = (f"INSERT INTO alerts ({', '.join(COLUMNS)}) VALUES "
                  f"({', '.join('?' for _ in COLUMNS)})")
        with store.transaction() as db:
            for rows in alert_rows(n, seed):
                db.executemany(insert, rows)
        store.rebuild_tallies()
    return time.perf_counter() - started


def queries(n: int, seed: int) -> list[tuple[str, dict]]:
    """n (kind, AlertStore.alerts arguments) as an operator's screens ask them, shuffled."""
    rng = np.random.default_rng(seed + 1)

    def pick(values):
        return values[int(rng.integers(len(values)))]

    def page():
        return {"limit": int(pick((20, 50, 100))), "offset": int(rng.integers(0, 5)) * 100}

    def window(longest_s):
        length = float(rng.uniform(3600.0, longest_s))
        start = float(rng.uniform(0.0, YEAR_S - length))
        return {"since_t_s": start, "until_t_s": start + length}

    kinds = {
        "latest pages": lambda: {"limit": 100, "offset": int(rng.integers(0, 100)) * 100},
        "satellite": lambda: {"satellite": pick(SATELLITES), **page()},
        "satellite, 1 day": lambda: {"satellite": pick(SATELLITES), **window(86400.0),
                                     **page()},
        "time window, up to 7 days": lambda: {**window(7 * 86400.0), **page()},
        "severity": lambda: {"severity": pick(SEVERITIES), **page()},
        "open": lambda: {"status": "open", **page()},
        "satellite, open": lambda: {"satellite": pick(SATELLITES), "status": "open",
                                    **page()},
        "sensor, severity": lambda: {"sensor": pick(SENSORS), "severity": pick(SEVERITIES),
                                     **page()},
        "kind": lambda: {"kind": pick(tuple(KIND_SHARE)), **page()},
        "model": lambda: {"model": pick(MODELS), **page()},
        "severity, status": lambda: {"severity": pick(SEVERITIES),
                                     "status": pick(("open", "closed")), **page()},
        "every filter, 30 days": lambda: {
            "satellite": pick(SATELLITES), "sensor": pick(SENSORS), "kind": "sensor",
            "severity": pick(SEVERITIES), "status": "closed", **window(30 * 86400.0),
            **page()},
    }
    names = list(kinds)
    out = [(names[i % len(names)], kinds[names[i % len(names)]]()) for i in range(n)]
    return [out[i] for i in rng.permutation(len(out))]


def _cpu_ns(server_pid: int | None) -> int:
    """CPU time so far of this thread and of the PostgreSQL backend serving it (its
    schedstat: nanoseconds on a CPU, waiting for one not counted)."""
    ns = time.thread_time_ns()
    if server_pid is not None:
        with open(f"/proc/{server_pid}/schedstat") as f:
            ns += int(f.read().split()[0])
    return ns


def time_queries(store: AlertStore, planned) -> dict[str, dict[str, list[float]]]:
    """{kind: {"wall": each query's milliseconds, "cpu": the CPU milliseconds it took, here
    and in the PostgreSQL backend}}, after one untimed round of every kind. The machine is
    shared: the wall time includes waiting for a CPU, the CPU time does not."""
    server_pid = store.query("SELECT pg_backend_pid() AS pid")[0]["pid"] \
        if store.dialect == "postgresql" else None
    seen = set()
    for kind, args in planned:
        if kind not in seen:
            seen.add(kind)
            store.alerts(**args)
    timings: dict[str, dict[str, list[float]]] = {}
    for kind, args in planned:
        cpu, started = _cpu_ns(server_pid), time.perf_counter()
        store.alerts(**args)
        wall_ms = (time.perf_counter() - started) * 1e3
        cpu_ms = (_cpu_ns(server_pid) - cpu) / 1e6
        timings.setdefault(kind, {"wall": [], "cpu": []})
        timings[kind]["wall"].append(wall_ms)
        timings[kind]["cpu"].append(cpu_ms)
    return timings


def _percentiles(values: list[float]) -> dict:
    return {"p50_ms": float(np.percentile(values, 50)),
            "p99_ms": float(np.percentile(values, 99)), "max_ms": float(np.max(values))}


def figures(timings: dict[str, dict[str, list[float]]]) -> dict:
    out = {kind: {"queries": len(t["wall"]), "wall": _percentiles(t["wall"]),
                  "cpu": _percentiles(t["cpu"])} for kind, t in timings.items()}
    every = {clock: [ms for t in timings.values() for ms in t[clock]]
             for clock in ("wall", "cpu")}
    out["all"] = {"queries": len(every["wall"]), "wall": _percentiles(every["wall"]),
                  "cpu": _percentiles(every["cpu"])}
    return out


def run_backend(backend: str, args, folder: Path) -> dict:
    server = None
    if backend == "sqlite":
        db = folder / "alerts.db"
    elif args.postgresql:
        db = args.postgresql
    else:
        from postgres_server import PostgresServer

        server = PostgresServer().start()
        db = server.new_database()
    try:
        store = AlertStore(db)
        load_s = load(store, args.alerts, args.seed)
        # closed and opened again, as a restarted API would: SQLite's statistics are
        # gathered on closing (PostgreSQL's by the load's ANALYZE)
        store.close()
        store = AlertStore(db, create=False)
        total = store.alerts(limit=1)[1]
        assert total == args.alerts, (total, args.alerts)
        timings = time_queries(store, queries(args.queries, args.seed))
        store.close()
    finally:
        if server is not None:
            server.stop()
    return {"alerts": total, "load_s": load_s, "queries": figures(timings)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--alerts", type=int, default=1_000_000)
    parser.add_argument("--queries", type=int, default=1200,
                        help="queries timed per backend")
    parser.add_argument("--backends", default="sqlite,postgresql")
    parser.add_argument("--postgresql", help="an empty PostgreSQL database's URL (default: "
                                             "a throwaway server started here)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--workdir", help="folder for the SQLite file (default: a temporary "
                                          "one, removed)")
    parser.add_argument("--summary-json")
    args = parser.parse_args()
    summary = {"alerts": args.alerts, "queries_per_backend": args.queries,
               "load_average_at_start": os.getloadavg(),
               "machine": f"{platform.machine()}, {os.cpu_count()} cores, "
                          f"{platform.python_implementation()} {platform.python_version()}",
               "backends": {}}
    with tempfile.TemporaryDirectory(dir=args.workdir) as folder:
        for backend in args.backends.split(","):
            result = run_backend(backend, args, Path(folder))
            summary["backends"][backend] = result
            print(f"{backend}: {result['alerts']} alerts loaded in {result['load_s']:.1f} s")
            print(f"  {'':28s} {'':13s}  {'wall p50':>9s} {'p99':>7s} {'max':>7s}"
                  f"  {'CPU p50':>8s} {'p99':>7s} {'max':>7s}  (ms)")
            for kind, f in result["queries"].items():
                w, c = f["wall"], f["cpu"]
                print(f"  {kind:28s} {f['queries']:5d} queries  {w['p50_ms']:9.2f}"
                      f" {w['p99_ms']:7.2f} {w['max_ms']:7.2f}  {c['p50_ms']:8.2f}"
                      f" {c['p99_ms']:7.2f} {c['max_ms']:7.2f}")
    summary["load_average_at_end"] = os.getloadavg()
    if args.summary_json:
        Path(args.summary_json).write_text(json.dumps(summary, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
