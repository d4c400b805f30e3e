"""`fdir satellite`: the plant of one or more satellites behind Zenoh.

Each satellite publishes its sensors and truth every step and applies the latest actuator
command. `speed` is a factor of real time (1: one 1 s step per second, commands held between
arrivals) or "max": lock-step, each step waits for the estimator's command for that very step,
and goes as fast as the estimator answers. A liveliness token announces each satellite.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import zenoh

from fdir.simulator import telemetry
from fdir.simulator.satellite import Plant

LOCKSTEP_RESEND_S = 0.2


def liveliness_key(satellite: str, role: str) -> str:
    return f"fdir/@{telemetry.VERSION}/{satellite}/alive/{role}"


class _Commands:
    def __init__(self):
        self.cond = threading.Condition()
        self.latest = None  # (sequence, wheel, dipole)

    def on_sample(self, sample: zenoh.Sample):
        try:
            message = telemetry.decode("actuators", sample.payload.to_bytes())
        except telemetry.DecodeError:
            return
        with self.cond:
            if self.latest is None or message["sequence"] >= self.latest[0]:
                self.latest = (message["sequence"], np.array(message["wheel_torque_nm"]),
                               np.array(message["magnetorquer_dipole_am2"]))
            self.cond.notify_all()


class SatelliteNode:
    def __init__(self, session: zenoh.Session, scenarios: list, speed="max",
                 duration_s: float | None = None, wait_for_estimator_s: float = 30.0):
        self.session = session
        self.speed = speed
        self.stop = threading.Event()
        self.wait_for_estimator_s = wait_for_estimator_s
        self.plants = [Plant(s, duration_s) for s in scenarios]
        self.steps_done = {p.satellite_id: 0 for p in self.plants}
        self._threads = [threading.Thread(target=self._fly, args=(p,), daemon=True,
                                          name=f"satellite-{p.satellite_id}")
                         for p in self.plants]

    def start(self):
        for t in self._threads:
            t.start()

    def join(self, timeout=None):
        for t in self._threads:
            t.join(timeout)

    @property
    def finished(self) -> bool:
        return not any(t.is_alive() for t in self._threads)

    def _estimator_alive(self, sat: str) -> bool:
        replies = self.session.liveliness().get(liveliness_key(sat, "estimator"), timeout=1.0)
        return any(r.ok is not None for r in replies)

    def _fly(self, plant: Plant):
        sat = plant.satellite_id
        token = self.session.liveliness().declare_token(liveliness_key(sat, "satellite"))
        commands = _Commands()
        sub = self.session.declare_subscriber(telemetry.key(sat, "actuators"), commands.on_sample)
        pub_sensors = self.session.declare_publisher(telemetry.key(sat, "sensors"), congestion_control=zenoh.CongestionControl.BLOCK)
        pub_truth = self.session.declare_publisher(telemetry.key(sat, "truth"), congestion_control=zenoh.CongestionControl.BLOCK)
        lockstep = self.speed == "max"
        try:
            if lockstep:
                deadline = time.monotonic() + self.wait_for_estimator_s
                while not self._estimator_alive(sat) and not self.stop.is_set():
                    if time.monotonic() > deadline:
                        raise RuntimeError(f"no estimator for {sat} after "
                                           f"{self.wait_for_estimator_s:g} s")
            wheel, dipole = np.zeros(3), np.zeros(3)
            started = time.monotonic()
            for k in range(plant.n_steps):
                if self.stop.is_set():
                    break
                sample, active, truth = plant.sense()
                head = telemetry.header(sat, plant.epoch, plant.step_s, k)
                sensors = telemetry.encode(telemetry.sensors_message(head, sample))
                labels = [{"kind": lab.kind, "affects": list(lab.affects)}
                          for lab in plant.labels if active[lab.slot]]
                pub_truth.put(telemetry.encode(telemetry.truth_message(
                    head, truth["q"], truth["w"], truth["h"], truth["eclipse"], labels)))
                pub_sensors.put(sensors)
                if lockstep:
                    with commands.cond:
                        while not self.stop.is_set() and (commands.latest is None
                                                          or commands.latest[0] < k):
                            if not commands.cond.wait(timeout=LOCKSTEP_RESEND_S):
                                pub_sensors.put(sensors)  # lost on the way: ask again
                        if commands.latest is not None:
                            _, wheel, dipole = commands.latest
                else:
                    next_tick = started + (k + 1) * plant.step_s / float(self.speed)
                    time.sleep(max(0.0, next_tick - time.monotonic()))
                    with commands.cond:
                        if commands.latest is not None:
                            _, wheel, dipole = commands.latest
                plant.advance(wheel, dipole)
                self.steps_done[sat] = k + 1
        finally:
            sub.undeclare()
            pub_sensors.undeclare()
            pub_truth.undeclare()
            token.undeclare()
