"""The one-step NIS of each sensor's first valid reading after a gap (out of eclipse, back in
view), over datasets' passes as recorded: on the anomaly-free reacquisitions (their quantiles
and largest) and on those where the sensor's own anomaly is active. Whether a test on the
first reading could catch a fault that the EKF takes in as the sensor comes back (a bias
after eclipse) without alarming on nominal reacquisitions.

    python bench/reacquisition_nis.py DATASET_DIR [DATASET_DIR ...] [--jobs 2]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from fdir.models.nis import SensorNIS
from fdir.service.passes import read_dataset
from fdir.telemetry import SENSORS


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("datasets", nargs="+")
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()
    nominal = {s: [] for s in SENSORS}
    faulty = {s: [] for s in SENSORS}
    for folder in args.datasets:
        for p in read_dataset(folder, jobs=args.jobs):
            nis, _ = SensorNIS().transform(p.residual, p.covariance, p.innovation_valid,
                                           p.innovation_valid)
            for j, sensor in enumerate(SENSORS):
                has = ~np.isnan(nis[:, j])
                for i in np.flatnonzero(has[1:] & ~has[:-1]) + 1:
                    where = faulty if p.sensor_anomalous[i, j] else nominal
                    where[sensor].append((float(nis[i, j]), f"{Path(folder).name}/{p.file}",
                                          float(p.t_s[i])))
    for sensor in SENSORS:
        values = np.array([v for v, _, _ in nominal[sensor]])
        if values.size:
            p50, p90, p99 = np.percentile(values, [50, 90, 99])
            print(f"{sensor}: {values.size} anomaly-free reacquisitions, first-reading NIS "
                  f"p50 {p50:.2f}, p90 {p90:.2f}, p99 {p99:.2f}, max {values.max():.2f}")
        for value, name, t_s in faulty[sensor]:
            print(f"  with its anomaly active: NIS {value:.2f} ({name}, t {t_s:.0f} s)")


if __name__ == "__main__":
    main()
