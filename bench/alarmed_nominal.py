"""Where a bundle's alarmed anomaly-free steps lie (what lowers the TNR of the corrected
event-wise precision), over a dataset's passes as recorded, from the table decisions
`fdir evaluate` scores:

* inside an alarm run that holds active steps, between two of them (an alert bridging the
  gaps of an intermittent event);
* after an alarm run's last active step (the alert clearing after the event);
* in alarm runs without any active step (false alarm runs).

    python bench/alarmed_nominal.py --model BUNDLE --dataset DIR [--jobs 2]
"""

from __future__ import annotations

import argparse

import numpy as np

from fdir.models import bundle as bundles
from fdir.models.scoring import runs
from fdir.service.evaluate import table_bundle
from fdir.service.passes import read_dataset


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--model", required=True)
    parser.add_argument("--dataset", required=True)
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()
    loaded = bundles.load(args.model)
    nominal = between = after = false = 0
    for p in read_dataset(args.dataset, jobs=args.jobs):
        alarms, active = table_bundle(loaded, p).alarms, p.anomalous
        nominal += int((~active).sum())
        for start, end in zip(*runs(alarms)):
            inside = np.flatnonzero(active[start:end])
            if inside.size == 0:
                false += end - start
                continue
            tail = end - start - 1 - inside[-1]
            after += int(tail)
            between += int((~active[start:end]).sum() - tail)
    alarmed = between + after + false
    print(f"{args.model} on {args.dataset}: {nominal} anomaly-free steps, {alarmed} alarmed "
          f"(TNR {1 - alarmed / nominal:.4f}): {between} between active steps of one alarm "
          f"run, {after} after a run's last active step, {false} in false alarm runs")


if __name__ == "__main__":
    main()
