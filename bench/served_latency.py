"""Per-sample latency of a bundle in process: one recorded pass's steps (its sensors,
actuators and estimate messages, rebuilt from the pass's arrays as `fdir evaluate` does)
through `ServedBundle.update`, each step timed; prints p50, p99 and max over the steps and
the samples per second. With `--parts`, also the mean time a step of each part, each over
all the steps in turn (the best of three turns): the feature stream, its innovation and
regression rows, the detector, and the isolator (on every row, though it runs only where the
detector alarms).

    python bench/served_latency.py --model BUNDLE --dataset DIR [--seed N] [--scenario NAME]
        [--parts]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from fdir.models import bundle
from fdir.models.served import ServedBundle
from fdir.service.evaluate import step_messages
from fdir.service.passes import read_dataset


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", required=True)
    parser.add_argument("--dataset", required=True)
    parser.add_argument("--seed", type=int)
    parser.add_argument("--scenario", default="nominal")
    parser.add_argument("--parts", action="store_true")
    args = parser.parse_args(argv)
    passes = read_dataset(args.dataset, scenarios=[args.scenario],
                          seeds=None if args.seed is None else [args.seed])
    served = ServedBundle(bundle.load(args.model))
    elapsed_ms, every_step = [], []
    clock = time.perf_counter
    for p in passes:
        steps = [dict(zip(("sensors", "actuators", "estimate"), step_messages(p, i)))
                 for i in range(len(p))]
        every_step += steps
        for step in steps:
            started = clock()
            served.update(step)
            elapsed_ms.append((clock() - started) * 1e3)
    ms = np.array(elapsed_ms)
    out = {"model": served.model_version, "samples": int(ms.size),
           "p50_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
           "max_ms": float(ms.max()), "samples_per_second": float(ms.size / ms.sum() * 1e3)}
    if args.parts:
        out["parts_us_per_step"] = parts(served, every_step)
    print(json.dumps(out, indent=2))


def parts(served: ServedBundle, steps: list) -> dict:
    """Mean microseconds a step of each part of `ServedBundle.update`, the best of 3 turns."""
    stream, detector, isolator = served.stream, served.bundle.detector, served.bundle.isolator
    stream.reset()
    rows = [stream.update(s["sensors"], s["actuators"], s["estimate"]) for s in steps]

    def turn(reset, each, items):
        best = float("inf")
        for _ in range(3):
            reset()
            started = time.perf_counter()
            for item in items:
                each(item)
            best = min(best, time.perf_counter() - started)
        return best / len(items) * 1e6

    out = {"whole": turn(lambda: (stream.reset(), detector.reset()), served.update, steps),
           "features": turn(stream.reset, lambda s: stream.update(s["sensors"], s["actuators"],
                                                                  s["estimate"]), steps)}
    if "nis" in stream.fitted.spec.features or "window" in stream.fitted.spec.features:
        out["features: innovation rows"] = turn(stream._window.reset,
                                                lambda s: stream._innovation_row(s["estimate"]),
                                                steps)
    if stream._features.regression is not None:
        out["features: regression rows"] = turn(
            stream._features.regression.reset,
            lambda s: stream._regression_row(s["sensors"], s["actuators"]), steps)
    out["detector"] = turn(detector.reset, detector.step, rows)
    out["isolator, every row"] = turn(lambda: None, isolator.assess_one, rows)
    return out


if __name__ == "__main__":
    main()
