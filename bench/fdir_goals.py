"""The closed loop's goals: on each practical sensor anomaly and a magnetometer bias, the mean
attitude error with the chi-square detector in the loop against the same pass with perfect
detection and isolation (the oracle) and without FDIR, for EKF-ignore and EKF-reset.

    python bench/fdir_goals.py [--orbits 30] [--jobs 2] [--json out.json]

Every pass is flown in process (fdir.service.loop: the processes' own services over the
in-memory bus, commands effective one step after the estimate that caused them); "none" is the
same pass without a diagnosis, and "anomaly-free" the same satellite, epoch and seed with the
anomaly table removed. Goals: chi2 <= 1.25 x oracle and chi2 <= none, for both recoveries.
Prints a markdown table and the wall time of each in-process pass.
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = {
    "sun reflection": "examples/scenarios/sun_reflection.toml",
    "panel dipole": "examples/scenarios/panel_dipole.toml",
    "moon in the horizon sensor's view": "examples/scenarios/moon_in_horizon_fov.toml",
    "magnetometer bias 6 deg": "examples/scenarios/magnetometer_bias.toml",
}
RECOVERIES = ("ignore", "reset")


def _run(job):
    from fdir.service.loop import fly
    from fdir.simulator.scenario import load

    name, path, detector, recovery, orbits, nominal = job
    scenario = load(ROOT / path)
    if nominal:
        scenario.anomalies = []
    duration = scenario.duration_s(orbits=orbits)
    started = time.perf_counter()
    result = fly(scenario, detector, recovery, duration_s=duration)
    s = result.summary
    return {"scenario": name, "detector": detector or ("anomaly-free" if nominal else "none"),
            "recovery": recovery, "steps": s["steps"], "wall_s": time.perf_counter() - started,
            "mean_deg": s["attitude_error_deg"]["mean"], "p99_deg": s["attitude_error_deg"]["p99"],
            "alerts": s["alerts_opened"], "commands": s["commands_sent"],
            "acked": s["commands_acked"]}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--orbits", type=float, default=30.0)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--json", help="also write the results here")
    args = parser.parse_args()
    jobs = []
    for name, path in SCENARIOS.items():
        jobs.append((name, path, None, "ignore", args.orbits, True))
        jobs.append((name, path, None, "ignore", args.orbits, False))
        for detector in ("oracle", "innovation-chi2"):
            for recovery in RECOVERIES:
                jobs.append((name, path, detector, recovery, args.orbits, False))
    started = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        results = list(pool.map(_run, jobs))
    by = {(r["scenario"], r["detector"], r["recovery"]): r for r in results}
    print(f"{args.orbits:g} orbits per pass ({results[0]['steps']} steps), mean attitude error "
          f"[deg]; {len(results)} passes in {time.perf_counter() - started:.0f} s, "
          f"{args.jobs} at a time\n")
    print("| pass | anomaly-free | none | recovery | oracle | chi2 | chi2 / oracle | "
          "chi2 <= 1.25 oracle | chi2 <= none | chi2 alerts / commands |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    verdicts = []
    for name in SCENARIOS:
        free = by[(name, "anomaly-free", "ignore")]["mean_deg"]
        none = by[(name, "none", "ignore")]["mean_deg"]
        for recovery in RECOVERIES:
            oracle = by[(name, "oracle", recovery)]["mean_deg"]
            chi2 = by[(name, "innovation-chi2", recovery)]
            ratio = chi2["mean_deg"] / oracle
            met = (ratio <= 1.25, chi2["mean_deg"] <= none)
            verdicts.append(all(met))
            print(f"| {name} | {free:.3f} | {none:.3f} | {recovery} | {oracle:.3f} | "
                  f"{chi2['mean_deg']:.3f} | {ratio:.2f} | {'met' if met[0] else 'NOT met'} | "
                  f"{'met' if met[1] else 'NOT met'} | {chi2['alerts']} / {chi2['commands']} |")
    print(f"\ngoals met on {sum(verdicts)} of {len(verdicts)} (pass, recovery) pairs")
    walls = [r["wall_s"] for r in results if r["detector"] == "innovation-chi2"]
    print("in-process wall time with chi2 in the loop: "
          + ", ".join(f"{w:.1f}" for w in walls) + " s")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
