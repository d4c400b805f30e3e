"""Per-step time of the rolling LOF (models/lof.py), one sample at a time as the service feeds
it: against the 4 000-sample reference, against the window only at several lengths, and
scikit-learn's LocalOutlierFactor fitted afresh on each step's window (what the window LOF
equals), on the same random 9-dimensional stream (the LOF's input: magnetometer, sun and
horizon sensor); medians of `--repeat` runs of `--steps` steps each.

    python bench/lof_window.py [--steps 3000] [--repeat 3] [--windows 50 100 200]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from sklearn.neighbors import LocalOutlierFactor

from fdir.models.lof import RollingLOF


def _per_step_us(model, stream) -> float:
    model.reset()
    model.score_one(stream[0])  # the kernel bound and warm
    model.reset()
    started = time.perf_counter()
    for x in stream:
        model.score_one(x)
    return 1e6 * (time.perf_counter() - started) / len(stream)


def _sklearn_per_step_us(stream, window: int, k: int, steps: int) -> float:
    started = time.perf_counter()
    for t in range(window, window + steps):
        LocalOutlierFactor(n_neighbors=k, novelty=True).fit(
            stream[t - window:t]).score_samples(stream[t:t + 1])
    return 1e6 * (time.perf_counter() - started) / steps


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--windows", type=int, nargs="+", default=[50, 100, 200])
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    training, stream = rng.normal(size=(20_000, 9)), rng.normal(size=(args.steps, 9))
    variants = {"reference (4 000 samples)": RollingLOF(k=20).fit(training)}
    for window in args.windows:
        variants[f"window {window} only"] = RollingLOF(k=20, window=window,
                                                       reference=False).fit(training)
    print(f"k = 20, {args.steps} steps a run, median of {args.repeat} runs")
    print("| LOF | us a step |")
    print("|---|---|")
    for name, model in variants.items():
        us = statistics.median(_per_step_us(model, stream) for _ in range(args.repeat))
        print(f"| {name} | {us:.1f} |", flush=True)
    for window in args.windows:
        us = statistics.median(_sklearn_per_step_us(stream, window, 20, 300)
                               for _ in range(args.repeat))
        print(f"| scikit-learn refitted on each step's window of {window} (300 steps) | "
              f"{us:.1f} |", flush=True)


if __name__ == "__main__":
    main()
