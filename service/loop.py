"""FDIR in one process: the satellite, estimator and diagnosis services, the very classes the
processes run, wired over the in-memory bus (bus.py), where delivery is synchronous, so every
command issued on step k's estimate takes effect at step k + 1, exactly as in the lock-step
loop over Zenoh. `fdir simulate --fdir` runs it; the thesis experiments are measured with it.

The detector is one of fdir.models.DETECTORS, a trained bundle's folder (models/served.py),
or "oracle" (perfect detection and isolation from the truth labels, models/oracle.py), which
only an in-process run can have.
"""

from __future__ import annotations

import contextlib
import logging
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from fdir import telemetry
from fdir.models import DETECTORS, IN_PROCESS_DETECTORS, ORACLE
from fdir.models.degraded import DegradedDiagnosis, TruthActivity
from fdir.models.oracle import TruthLabels, TruthOracle
from fdir.models.served import ServedBundle, is_bundle
from fdir.simulator import environment as env
from fdir.simulator.records import Records
from fdir.simulator.scenario import Scenario

from .bus import InMemoryBus
from .diagnose import DiagnoseService
from .estimator import EstimatorService
from .pipeline import DiagnosisPipeline
from .satellite import SatelliteService

DETECTOR_CHOICES = IN_PROCESS_DETECTORS


_SERVICES = ("satellite", "estimator", "diagnose")


@contextlib.contextmanager
def quiet_services():
    """Within the block the in-process services log errors only: a run that flies many
    passes (a dataset, an evaluation) would otherwise print every pass's lifecycle lines,
    alerts and commands, which are its data, not news."""
    loggers = [logging.getLogger(f"fdir.{name}") for name in _SERVICES]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        for logger, level in zip(loggers, levels):
            logger.setLevel(level)


@dataclass
class LoopResult:
    records: Records
    events: list  # alert events, in the order emitted
    commands: list  # (command, outcome: ack, refused or no_reply), in the order sent
    replies: dict  # outcome -> count
    summary: dict


def _recorder(records: Records):
    """Observers that copy what each step flew and estimated into `records`."""
    first = records.first_step

    def on_flight(flight, k, sample, truth, active, wheel, dipole, applied):
        i = k - first
        records.sample[i] = sample
        records.truth_q[i] = truth["q"]
        records.truth_q_eci[i] = truth["q_eci"]
        records.truth_w[i] = truth["w"]
        records.truth_h[i] = truth["h"]
        records.eclipse[i] = truth["eclipse"]
        records.anomaly_active[i] = active
        records.wheel_cmd[i] = wheel
        records.dipole_cmd[i] = dipole
        records.wheel_torque[i] = applied

    def on_estimate(satellite, k, fsw):
        i = k - first
        s, o = fsw.state, fsw.out
        records.x[i] = s.x
        records.p_diag[i] = s.p.diagonal()
        records.innovation[i] = o.innovation
        records.innovation_cov[i] = o.innovation_cov
        records.valid[i] = o.valid
        records.applied[i] = o.applied
        records.excluded[i] = s.excluded
        records.mode[i] = s.misc[1]

    return on_flight, on_estimate


def _degraded_factory(bus, satellite_id: str, inner: Callable, degraded: dict) -> Callable:
    activity = TruthActivity()
    bus.subscribe(telemetry.key(satellite_id, "truth"), lambda k, m: activity.observe(m))
    return lambda: DegradedDiagnosis(inner(), activity,
                                     detection_accuracy=degraded.get("detection"),
                                     isolation_accuracy=degraded.get("isolation"),
                                     seed=int(degraded.get("seed", 0)))


def fly(scenario: Scenario, detector: str | None = "innovation-chi2", recovery: str = "ignore",
        duration_s: float | None = None, buffer_steps: int = 30,
        progress: Callable[[int, int], None] | None = None,
        oracle_delay_steps: int = 0, degraded: dict | None = None) -> LoopResult:
    """One satellite's pass with FDIR in the loop (detector None: without FDIR, through the
    same services); the oracle detects `oracle_delay_steps` late. With `degraded`
    ({"detection": X} or {"isolation": X}, and "seed"), the detector's half named is read off
    the truth labels, right with probability X (models/degraded.py)."""
    if detector is not None and detector not in DETECTOR_CHOICES and not is_bundle(detector):
        raise ValueError(f"detector must be one of {', '.join(DETECTOR_CHOICES)}, or a "
                         f"bundle folder (written by fdir train)")
    bus = InMemoryBus()
    satellite_id = scenario.satellite_id
    diagnose = None
    if degraded is not None and (detector is None or detector == ORACLE):
        raise ValueError("a degraded diagnosis wraps a detector or a bundle, not the oracle")
    if detector is not None:
        if detector == ORACLE:
            labels = TruthLabels()
            bus.subscribe(telemetry.key(satellite_id, "truth"), lambda k, m: labels.observe(m))
            factory = lambda: TruthOracle(labels, oracle_delay_steps)  # noqa: E731
        elif detector in DETECTORS:
            factory = DETECTORS[detector]
        else:
            factory = ServedBundle.factory(detector)
        if degraded is not None:
            factory = _degraded_factory(bus, satellite_id, factory, degraded)
        diagnose = DiagnoseService(bus, pipeline=DiagnosisPipeline(factory),
                                   measure_latency=False)
    satellite = SatelliteService(bus, [scenario], speed="max", duration_s=duration_s,
                                 wait_for=("diagnose",) if diagnose else ())
    flight = satellite.flights[0]
    plant = flight.plant
    records = Records.allocate(plant.n_steps, 0, plant.step_s, plant.n_slots, plant.labels)
    on_flight, on_estimate = _recorder(records)
    satellite.observer = on_flight
    estimator = EstimatorService(bus, [scenario], recovery=recovery, buffer_steps=buffer_steps,
                                 observer=on_estimate, environments={satellite_id: plant.env})
    satellite.wait_until_ready()
    started = time.perf_counter()
    while flight.step():
        if progress is not None and (flight.done % 1000 == 0 or flight.done == plant.n_steps):
            progress(flight.done, plant.n_steps)
    records.wall_seconds = time.perf_counter() - started
    rows = plant.env.rows(0, plant.n_steps)
    records.sun_orbit[:] = np.einsum("nij,nj->ni", rows[:, env.A_IO].reshape(-1, 3, 3),
                                     rows[:, env.SUN])
    if flight.done != plant.n_steps:
        raise RuntimeError(f"the in-process loop stopped at step {flight.done} of "
                           f"{plant.n_steps}")
    summary = records.summary()
    events = diagnose.events if diagnose else []
    replies = dict(diagnose.replies) if diagnose else {}
    summary.update({
        "alerts_opened": sum(e["event"] == "opened" for e in events),
        "alerts_closed": sum(e["event"] == "closed" for e in events),
        "commands_sent": sum(replies.values()),
        "commands_acked": replies.get("ack", 0),
        "fdir": {"detector": None if detector is None else str(detector), "recovery": recovery,
                 "model_version": diagnose.pipeline.model_version if diagnose else None},
    })
    for service in (satellite, estimator) + ((diagnose,) if diagnose else ()):
        service.close()
    return LoopResult(records=records, events=events,
                      commands=diagnose.sent if diagnose else [], replies=replies,
                      summary=summary)
