"""Every detector (with one isolator, or each of --isolators) against the χ² baseline on the
same held-out passes, each diagnosis in the loop as the service runs it (served bundle,
persistence rule, alert machine, exclusions, the estimator's recovery).

Datasets flown (or reused): the anomaly scenarios with seeds 1..S, flown with the oracle in
the loop (`fdir dataset --fdir oracle`: the estimate stays healthy, as a working diagnosis
keeps it) and, to train on them (--train free), without FDIR, and one long anomaly-free pass
with a seed no other pass has.
Each pair is trained on seeds 1..S of the --train dataset (validation S, `fdir train`'s
split by seed and epoch). Held out: seeds S+1..S+H of every scenario, flown as the training
passes into a dataset of their own, each pass flown again with the diagnosis in the loop (`fdir evaluate --closed-loop`, its `in_loop` figures: recorded
innovations would carry the recording's exclusions), and the long nominal pass, scored as
recorded (anomaly-free and without FDIR, it holds nothing a diagnosis would have changed but
its own false exclusions). One table: event-wise F0.5 (ESA-ADB corrected), channel-aware
isolation F0.5, median detection delay, recall of the panel dipole and of the biases,
false alerts per 30 anomaly-free orbits, mean attitude error in the loop, streaming
samples/s, training seconds.

    python bench/learned.py [--seeds 5] [--held-out-seeds 4] [--orbits 1] [--nominal-orbits 30] [--jobs 2]
                            [--detectors ...] [--isolators random-forest] [--train oracle]
                            [--oracle-delay-steps 5]
                            [--features nis,window] [--persistence auto] [--max-error-deg X]
                            [--frozen-repeats 3]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from fdir.models.detectors import DETECTORS
from fdir.service.dataset import build_dataset
from fdir.service.evaluate import evaluate
from fdir.service.train import train

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ["sun_reflection", "panel_dipole", "moon_in_horizon_fov", "magnetometer_bias_3deg",
             "bias", "noise", "stuck", "nominal"]
NOMINAL_SEED = 1000  # no pass of the anomaly dataset has it


def _scenario(name: str) -> str:
    return str(ROOT / "examples" / "scenarios" / f"{name}.toml")


def _fly(out: Path, scenarios, seeds: int, orbits: float, jobs: int, **options) -> Path:
    if not (out / "index.json").exists():
        started = time.perf_counter()
        build_dataset(scenarios, seeds, out, jobs=jobs, orbits=orbits, **options)
        print(f"dataset {out.name}: {len(scenarios)} scenarios x {seeds} seeds x {orbits:g} "
              f"orbits in {time.perf_counter() - started:.0f} s", file=sys.stderr)
    return out


def _kind_recall(block: dict, scenario_kind: str) -> str:
    kind = block["by_kind"].get(scenario_kind)
    recall = kind["event"]["recall"] if kind else None
    return "-" if recall is None else f"{recall:.2f}"


def _figures(held_out: dict, error: dict, nominal: dict) -> list:
    def f(v, digits=3):
        return "-" if v is None else f"{v:.{digits}f}"
    return [f(held_out["event"]["f05"]), f(held_out["isolation_f05"]),
            f(held_out["detection_delay_s"]["median"], 1),
            _kind_recall(held_out, "panel_dipole"), _kind_recall(held_out, "bias"),
            f(nominal["false_alerts_per_30_orbits"], 1), f(error["mean"], 2),
            f(nominal["samples_per_second"], 0)]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenarios", nargs="+", default=[_scenario(s) for s in SCENARIOS])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--held-out-seeds", type=int, default=4)
    parser.add_argument("--orbits", type=float, default=1.0)
    parser.add_argument("--nominal-orbits", type=float, default=30.0)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--detectors", nargs="+", default=sorted(DETECTORS))
    parser.add_argument("--isolators", nargs="+", default=["random-forest"])
    parser.add_argument("--features", default="nis,window")
    parser.add_argument("--persistence", default="auto")
    parser.add_argument("--detector-params", default="{}",
                        help="JSON hyper-parameters given to every detector that takes them")
    parser.add_argument("--train", choices=("oracle", "free"), default="oracle",
                        help="train on the dataset flown with the oracle or without FDIR")
    parser.add_argument("--oracle-delay-steps", type=int, default=5,
                        help="the training oracle's delay (fdir dataset --oracle-delay-steps)")
    parser.add_argument("--max-error-deg", type=float,
                        help="learn from the steps whose estimate is within this of the truth")
    parser.add_argument("--frozen-repeats", type=int, default=3,
                        help="the bundles' frozen-value check (0: none; default 3)")
    parser.add_argument("--out", default="/tmp/fdir-bench-learned")
    args = parser.parse_args(argv)
    out = Path(args.out)
    late = args.oracle_delay_steps
    data = _fly(out / f"oracle{late}-{args.seeds}x{args.orbits:g}", args.scenarios, args.seeds,
                args.orbits, args.jobs, fdir="oracle", oracle_delay_steps=late)
    free = _fly(out / f"free-{args.seeds}x{args.orbits:g}", args.scenarios, args.seeds,
                args.orbits, args.jobs) if args.train == "free" else None
    held_out = _fly(out / f"heldout{late}-{args.seeds + 1}to{args.seeds + args.held_out_seeds}",
                    args.scenarios, args.held_out_seeds, args.orbits, args.jobs,
                    first_seed=args.seeds + 1, fdir="oracle", oracle_delay_steps=late)
    nominal = _fly(out / f"nominal-{args.nominal_orbits:g}", [_scenario("nominal")], 1,
                   args.nominal_orbits, 1, first_seed=NOMINAL_SEED)
    features = [f for f in args.features.split(",") if f]
    persistence = None if args.persistence == "auto" else \
        tuple(int(v) for v in args.persistence.split("/"))
    extra = json.loads(args.detector_params)
    training_seeds = list(range(1, args.seeds + 1))
    rows, baseline = [], None
    for detector in args.detectors:
        for isolator in args.isolators:
            bundle = out / f"{detector}+{isolator}-{args.train}{late if args.train == 'oracle' else ''}"
            started = time.perf_counter()
            # the LOF detector thresholds the LOF feature itself
            wanted = features + (["lof"] if detector == "lof" and "lof" not in features else [])
            accepted = {k: v for k, v in extra.items()
                        if k in DETECTORS[detector]().get_params()}
            train(data if args.train == "oracle" else free, detector, isolator, bundle,
                  features=wanted, seeds=training_seeds, persistence=persistence,
                  detector_params=accepted or None, max_error_deg=args.max_error_deg,
                  quiet=True, frozen_repeats=args.frozen_repeats or None)
            trained_s = time.perf_counter() - started
            summary = evaluate(bundle, held_out, baseline=baseline is None,
                               quiet=True, closed_loop_recovery="reset")
            quiet = evaluate(bundle, nominal, baseline=baseline is None, quiet=True)
            if baseline is None:
                baseline = (summary["in_loop"]["innovation_chi2"],
                            summary["attitude_error_deg"]["innovation_chi2"],
                            quiet["innovation_chi2"])
            rows.append([detector, isolator, *_figures(summary["in_loop"]["with_model"],
                                                       summary["attitude_error_deg"]["with_model"],
                                                       quiet), f"{trained_s:.1f}"])
            (out / f"{bundle.name}.json").write_text(
                json.dumps({"held_out": summary, "nominal": quiet}, indent=2) + "\n")
    header = ["detector", "isolator", "event F0.5", "isolation F0.5", "delay s (median)",
              "dipole recall", "bias recall", "false alerts / 30 orbits",
              "error deg (mean)", "samples/s", "training s"]
    rows.append(["innovation-chi2 (the service's baseline)", "-", *_figures(*baseline), "-"])
    without = summary["attitude_error_deg"]["without_fdir"]["mean"]
    samples = sum(p["steps"] for p in json.loads((held_out / "index.json").read_text())
                  ["passes"])
    quiet_samples = sum(p["steps"] for p in json.loads((nominal / "index.json").read_text())
                        ["passes"])
    print(f"trained on seeds {training_seeds[0]}-{training_seeds[-1]} (validation "
          f"{training_seeds[-1]}), held out: seeds {args.seeds + 1}-{args.seeds + args.held_out_seeds}, "
          f"{samples} samples of "
          f"{len(args.scenarios)} scenarios, and {args.nominal_orbits:g} anomaly-free orbits "
          f"({quiet_samples} samples, seed {NOMINAL_SEED}); features {args.features}, "
          f"persistence {args.persistence}, frozen-value check "
          f"{args.frozen_repeats or 'none'}, detector parameters {extra or 'default'}, trained "
          f"on the {args.train} dataset (oracle {late} steps late), max error {args.max_error_deg or '-'} deg; mean "
          f"attitude error of the held-out passes without FDIR {without:.2f} deg")
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for row in rows:
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
