"""One run of `fdir report experiments`: a scenario flown in process (service/loop.py) with one
diagnosis in the loop, summarised as the report reads it, and cached by what it was flown
with, so that an interrupted report flies only what it had not.

A run's summary: the attitude estimation error (mean, p95, max, and the mean of each whole
orbit: the thesis's "average of the estimation metric for each orbit"), the alerts and
commands, and the diagnosis's alerts scored against the truth of that flight as
`fdir evaluate` scores them (service/evaluate.py `score`: the per-step alarm accuracy, the
thesis's prediction accuracy; event-wise and channel-aware isolation F0.5; detection delay).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fdir.models import bundle as bundles

from .passes import Pass


@dataclass
class FlownPass:
    """What scoring reads of a pass, taken from an in-process flight's records (the rows are
    the steps, numbered from 0 as the satellite numbers its samples)."""

    scenario: str
    t_s: np.ndarray
    sequence: np.ndarray
    labels: list
    label_active: np.ndarray

    __len__ = Pass.__len__
    anomalous = Pass.anomalous
    sensor_anomalous = Pass.sensor_anomalous
    active = Pass.active

    @classmethod
    def of(cls, records, scenario: str) -> "FlownPass":
        slots = [lab.slot for lab in records.labels]
        return cls(scenario=scenario, t_s=records.t_s,
                   sequence=np.arange(records.first_step, records.first_step + len(records)),
                   labels=[(lab.kind, tuple(lab.affects)) for lab in records.labels],
                   label_active=records.anomaly_active[:, slots])


def key(case: dict) -> str:
    """The run's cache name: a hash of everything it is flown with. A bundle is named by its
    card's bytes as well as its folder, since retraining writes a new model to the same folder
    and the runs flown with the old one must not be taken for its."""
    identity = dict(case)
    card = Path(str(case.get("detector"))) / bundles.CARD
    if card.is_file():
        identity["card_sha256"] = hashlib.sha256(card.read_bytes()).hexdigest()
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:20]


def per_orbit_means(errors: np.ndarray, steps_per_orbit: int) -> list[float]:
    """Mean of each whole orbit, and of the part orbit left at the end."""
    return [float(errors[i:i + steps_per_orbit].mean())
            for i in range(0, len(errors), steps_per_orbit)]


def _figures(block: dict) -> dict:
    delay = block["detection_delay_s"]
    return {"accuracy": block["sample"]["accuracy"], "precision": block["sample"]["precision"],
            "recall": block["sample"]["recall"], "event_f05": block["event"]["f05"],
            "isolation_f05": block["isolation_f05"],
            "events": block["event"].get("events"),
            "delay_median_s": delay.get("median"), "delay_p95_s": delay.get("p95")}


def fly_case(case: dict) -> dict:
    """Fly one case: {"scenario": path, "seed", "orbits", "detector": None, "oracle",
    "innovation-chi2" or a bundle folder, "recovery", "degraded": None or {"detection" or
    "isolation": accuracy, "seed"}, "anomalies": false to fly the scenario anomaly-free}."""
    from fdir.simulator.scenario import load

    from .evaluate import alert_outputs, score
    from .loop import fly, quiet_services

    scenario = load(case["scenario"])
    scenario.run.seed = int(case["seed"])
    if not case.get("anomalies", True):
        scenario.anomalies = []
    duration_s = scenario.duration_s(orbits=float(case["orbits"]))
    started = time.perf_counter()
    with quiet_services():
        result = fly(scenario, case["detector"], case["recovery"], duration_s=duration_s,
                     degraded=case.get("degraded"))
    wall_s = time.perf_counter() - started
    records = result.records
    errors = records.attitude_error_deg()
    steps_per_orbit = int(round(scenario.orbit().period_s / scenario.run.step_s))
    out = {"steps": len(records), "wall_s": wall_s,
           "error_deg": {"mean": float(errors.mean()),
                         "p95": float(np.percentile(errors, 95)), "max": float(errors.max())},
           "per_orbit_mean_deg": per_orbit_means(errors, steps_per_orbit),
           "alerts": result.summary["alerts_opened"],
           "commands": result.summary["commands_sent"],
           "anomalous_fraction": float(records.anomaly_active.any(axis=1).mean())}
    if case["detector"] is not None:
        flown = FlownPass.of(records, str(case["scenario"]))
        scored = score([flown], [alert_outputs(flown, result.events)],
                       {flown.scenario: scenario.orbit().period_s})
        out["scores"] = _figures(scored)
    return out


def run_cached(case: dict, folder: str) -> dict:
    """`fly_case` once: the summary is kept in `folder`/<key>.json (written whole, then
    renamed, so an interrupted write leaves nothing half done) and read from there again."""
    path = Path(folder) / f"{key(case)}.json"
    if path.exists():
        return json.loads(path.read_text())["result"]
    result = fly_case(case)
    partial = path.with_suffix(f".{os.getpid()}.part")
    partial.write_text(json.dumps({"case": case, "result": result}, indent=1) + "\n")
    partial.replace(path)
    return result
