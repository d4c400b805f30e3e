"""Per-sample latency of a bundle in process: one recorded pass's steps (its sensors,
actuators and estimate messages, rebuilt from the pass's arrays as `fdir evaluate` does)
through `ServedBundle.update`, each step timed; prints p50, p99 and max over the steps and
the samples per second.

    python bench/served_latency.py --model BUNDLE --dataset DIR [--seed N] [--scenario NAME]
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
    args = parser.parse_args(argv)
    passes = read_dataset(args.dataset, scenarios=[args.scenario],
                          seeds=None if args.seed is None else [args.seed])
    served = ServedBundle(bundle.load(args.model))
    elapsed_ms = []
    clock = time.perf_counter
    for p in passes:
        steps = [dict(zip(("sensors", "actuators", "estimate"), step_messages(p, i)))
                 for i in range(len(p))]
        for step in steps:
            started = clock()
            served.update(step)
            elapsed_ms.append((clock() - started) * 1e3)
    ms = np.array(elapsed_ms)
    print(json.dumps({"model": served.model_version, "samples": int(ms.size),
                      "p50_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
                      "max_ms": float(ms.max()), "samples_per_second": float(ms.size / ms.sum()
                                                                            * 1e3)}, indent=2))


if __name__ == "__main__":
    main()
