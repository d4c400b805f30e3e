"""The satellite process's logic (`fdir satellite`, and in-process runs): the plant of one
satellite or of a fleet behind a bus.

Each satellite publishes its truth and sensors every step, under a session drawn at start
(so a restarted satellite is a new pass to everyone else) and numbered by step, and applies
actuator commands.
`speed` is a factor of real time (1: one 1 s step per second; the latest command for a step
up to the current one is held between arrivals; a fleet is stepped on one thread, its
satellites' ticks spread over the step) or "max": lock-step, where each step waits for the
actuator command of that very step (`source` = this session and step: no other
command is ever applied) and, while a diagnosis process is alive, for its `diagnosed`
watermark of that step, which it publishes once the step's exclusion commands have been
answered. So a command issued on step k's estimate takes effect at step k + 1, whatever the
load. A step waited on is asked again (its sensors published again) every `resend_s`; if a
live diagnosis stays silent for `diagnosis_timeout_s` the step goes on without it (counted
and logged: from then on the run is no longer reproducible).
"""

from __future__ import annotations

import heapq
import logging
import threading
import time
from collections import Counter

import numpy as np

from fdir import telemetry
from fdir.simulator.environment import BLOCK_STEPS
from fdir.simulator.satellite import Plant

from .messages import sensors_message, truth_message, utc

log = logging.getLogger("fdir.satellite")
TICK_GROUPS = 20  # a real-time fleet ticks in this many groups a step (every 50 ms at 1 Hz)


class Flight:
    """One satellite flying: its plant, the step it is on, the commands for it."""

    def __init__(self, service: "SatelliteService", plant: Plant):
        self.service = service
        self.plant = plant
        self.satellite = plant.satellite_id
        self.k = 0
        self.done = 0
        self.command: tuple[np.ndarray, np.ndarray] | None = None  # for step k (lock-step)
        self.latest: tuple[int, np.ndarray, np.ndarray] | None = None  # real time
        self.diagnosed_step = -1
        self.estimator_alive = False
        self.held = 0  # real time: steps flown in a row on an older command than their own
        self.phase_s = 0.0  # real time: when in a step this satellite ticks
        self.dropped: Counter = Counter()
        self._truth_key = telemetry.key(self.satellite, "truth")
        self._sensors_key = telemetry.key(self.satellite, "sensors")
        bus = service.bus
        self._handles = [
            bus.subscribe(telemetry.key(self.satellite, "actuators"), self._on_actuators),
            bus.watch_alive(telemetry.liveliness_key(self.satellite, "estimator"),
                            self._on_estimator)]
        if service.lockstep:  # only lock-step waits for the diagnosis's watermark
            self._handles.append(bus.subscribe(telemetry.key(self.satellite, "diagnosed"),
                                               self._on_diagnosed))

    @property
    def session(self) -> str:
        return self.service.sender.session

    def _on_estimator(self, key: str, alive: bool):
        log.info("%s: estimator %s", self.satellite, "alive" if alive else "gone")
        with self.service.cond:
            self.estimator_alive = alive
            self.service.cond.notify_all()

    def _on_actuators(self, key: str, message: dict):
        source = message["source"]
        if source["session"] != self.session:
            self.dropped["other_session"] += 1
            return
        wheel = np.array(message["wheel_torque_nm"])
        dipole = np.array(message["magnetorquer_dipole_am2"])
        with self.service.cond:
            step = source["sequence"]
            if self.service.lockstep:
                if step != self.k:
                    self.dropped["not_this_step"] += 1
                    return
                if self.command is None:
                    self.command = (wheel, dipole)
            elif step > self.k:
                self.dropped["future_step"] += 1
                return
            else:
                if self.latest is None or step >= self.latest[0]:
                    self.latest = (step, wheel, dipole)
                return  # in real time nobody waits for a command: the clock paces the steps
            self.service.cond.notify_all()

    def _on_diagnosed(self, key: str, message: dict):
        source = message["source"]
        if source["session"] == self.session:
            with self.service.cond:
                self.diagnosed_step = max(self.diagnosed_step, source["sequence"])
                self.service.cond.notify_all()

    def _ready(self) -> bool:
        return self.command is not None and (
            not self.service.diagnosis_alive() or self.diagnosed_step >= self.k)

    def step(self) -> bool:
        """Fly one step; False when the run is over or stopped."""
        if self.k >= self.plant.n_steps or self.service.stop.is_set():
            return False
        sample, truth, active, sensors_key, sensors_msg = self.publish()
        if self.service.lockstep:
            wheel, dipole = self._wait_for_step(sensors_key, sensors_msg)
        else:
            self.service.stop.wait(max(0.0, self.due() - time.monotonic()))
            wheel, dipole = self.held_command()
        if self.service.stop.is_set() and wheel is None:
            return False
        self.finish(sample, truth, active, wheel, dipole)
        return True

    def publish(self):
        """Sense step k and publish its truth and sensors; returns what `finish` needs and
        the sensors message (a lock-step wait sends it again)."""
        service, plant = self.service, self.plant
        k = self.k
        sample, active, truth = plant.sense()
        t_s = k * plant.step_s
        # both keys are numbered by step, so a truth message and the sample it describes
        # share their sequence (and truth nobody listens to need not be written)
        head = {"satellite": self.satellite, "time": utc(plant.epoch, t_s), "t_s": t_s,
                "session": self.session, "sequence": k}
        if service.bus.wants(self._truth_key):
            labels = [{"kind": lab.kind, "affects": list(lab.affects)}
                      for lab in plant.labels if active[lab.slot]]
            service.bus.publish(self._truth_key, truth_message(
                head, truth["q"], truth["w"], truth["h"], truth["eclipse"], labels))
        sensors_msg = sensors_message(head, sample)
        service.bus.publish(self._sensors_key, sensors_msg)
        return sample, truth, active, self._sensors_key, sensors_msg

    def finish(self, sample, truth, active, wheel, dipole):
        """Apply step k's commands and move on to step k + 1."""
        service, k = self.service, self.k
        applied = self.plant.advance(wheel, dipole)
        if service.observer is not None:
            service.observer(self, k, sample, truth, active, wheel, dipole, applied)
        with service.cond:
            self.command = None
            self.k = k + 1
        self.done = k + 1

    def _wait_for_step(self, sensors_key: str, sensors_msg: dict):
        service = self.service
        started = time.monotonic()
        late = False
        with service.cond:
            while not self._ready() and not service.stop.is_set():
                if (self.command is not None and not late
                        and time.monotonic() - started > service.diagnosis_timeout_s):
                    late = True
                    service.events["diagnosis_late"] += 1
                    log.warning("%s: no diagnosis of step %d after %g s: going on without it",
                                self.satellite, self.k, service.diagnosis_timeout_s)
                    break
                if not service.cond.wait(timeout=service.resend_s):
                    service.cond.release()
                    try:
                        service.bus.publish(sensors_key, sensors_msg)  # lost on the way: ask again
                    finally:
                        service.cond.acquire()
                    service.events["resent"] += 1
            command = self.command
        if command is None:
            return None, None
        return command

    def due(self) -> float:
        """Real time: the monotonic time at which step k ends."""
        speed = float(self.service.speed)
        return self.service.started + self.phase_s + (self.k + 1) * self.plant.step_s / speed

    def held_command(self):
        """Real time, at the end of step k: the latest command for a step up to k (held, and
        said so, when it is not k's own)."""
        service, k = self.service, self.k
        with service.cond:
            latest = self.latest
        if latest is None or latest[0] != k:
            if self.held == 0:
                log.warning("%s: no command for step %d in time: holding %s", self.satellite, k,
                            "none" if latest is None else f"the one for step {latest[0]}")
            self.held += 1
            service.events["held_commands"] += 1
        elif self.held:
            log.warning("%s: commands back at step %d after %d steps held", self.satellite, k,
                        self.held)
            self.held = 0
        if latest is None:
            return np.zeros(3), np.zeros(3)
        return latest[1], latest[2]

    def close(self):
        for handle in self._handles:
            handle.close()


class SatelliteService:
    def __init__(self, bus, scenarios: list, speed="max", duration_s: float | None = None,
                 wait_for: tuple[str, ...] = (), wait_s: float = 300.0, resend_s: float = 0.2,
                 diagnosis_timeout_s: float = 5.0, sender: telemetry.Sender | None = None,
                 observer=None):
        """`wait_for`: ground processes (liveliness names, e.g. "diagnose") that must be alive
        before the first lock-step step, besides each satellite's estimator.
        `observer(flight, step, sample, truth, active, wheel, dipole, wheel_applied)` is
        called after every step (in-process runs record with it)."""
        self.bus = bus
        self.speed = speed
        self.lockstep = speed == "max"
        self.sender = sender or telemetry.Sender()
        self.wait_for = tuple(wait_for)
        self.wait_s = wait_s
        self.resend_s = resend_s
        self.diagnosis_timeout_s = diagnosis_timeout_s
        self.observer = observer
        self.stop = threading.Event()
        self.cond = threading.Condition()
        self.events: Counter = Counter()
        self._alive: dict[str, set] = {}
        self._handles = []
        for name in {"diagnose", *self.wait_for}:
            self._alive[name] = set()
            self._handles.append(bus.watch_alive(telemetry.process_liveliness_key(name),
                                                 self._watcher(name)))
        self.flights = [Flight(self, Plant(s, duration_s).load_kernels()) for s in scenarios]
        bus.prepare([key for f in self.flights for key in (f._sensors_key, f._truth_key)])
        self._handles += [bus.declare_alive(telemetry.liveliness_key(f.satellite, "satellite"))
                          for f in self.flights]
        self.started = time.monotonic()
        self._threads: list[threading.Thread] = []

    def _watcher(self, name: str):
        def on_change(key: str, alive: bool):
            log.info("process %s (session %s) %s", name, key.rsplit("/", 1)[-1],
                     "alive" if alive else "gone")
            with self.cond:
                (self._alive[name].add if alive else self._alive[name].discard)(key)
                self.cond.notify_all()
        return on_change

    def diagnosis_alive(self) -> bool:
        return bool(self._alive["diagnose"])

    def wait_until_ready(self) -> None:
        """Lock-step: until every estimator and every `wait_for` process is alive; raises
        RuntimeError after `wait_s`."""
        if not self.lockstep:
            return
        deadline = time.monotonic() + self.wait_s
        with self.cond:
            while not self.stop.is_set():
                missing = [f"estimator of {f.satellite}" for f in self.flights
                           if not f.estimator_alive]
                missing += [name for name in self.wait_for if not self._alive[name]]
                if not missing:
                    return
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RuntimeError(f"not alive after {self.wait_s:g} s: {', '.join(missing)}")
                self.cond.wait(timeout=min(left, 0.2))

    def _fly(self, flight: Flight):
        started = time.monotonic()
        try:
            while flight.step():
                pass
            self._ended(flight)
        except Exception:
            log.exception("%s: the flight failed", flight.satellite)
            self.events["failed"] += 1
        wall = time.monotonic() - started
        log.info("%s: %d steps flown in %.2f s (%.0f steps/s)", flight.satellite, flight.done,
                 wall, flight.done / wall if wall > 0 else 0.0)

    def _fly_together(self):
        """Real time: every satellite on this one thread. At a satellite's tick (the end of
        its step k) the latest command for it is applied and step k + 1 is sensed and
        published at once, so each satellite is stepped as in a process of its own. The
        satellites tick in TICK_GROUPS groups spread evenly over a step, as a
        constellation's clocks would be: the ground gets a steady flow of small bursts
        rather than every satellite's sample at once, and Zenoh sends each burst in a few
        frames (one frame a message costs it about ten times more CPU). Each satellite
        computes its next environment block at its own step, not all at the tick that needs
        it."""
        started = time.monotonic()
        n = len(self.flights)
        lead = BLOCK_STEPS // 2
        groups = min(TICK_GROUPS, n)
        due = []
        for i, flight in enumerate(self.flights):
            flight.phase_s = (i * groups // n) / groups * flight.plant.step_s / float(self.speed)
            if flight.k < flight.plant.n_steps:  # its first sample, at its first tick
                heapq.heappush(due, (self.started + flight.phase_s, i, flight, None))
            else:
                self._ended(flight)
        while due and not self.stop.is_set():
            left = due[0][0] - time.monotonic()
            if left > 0 and self.stop.wait(timeout=left):
                break
            now = time.monotonic()
            while due and due[0][0] <= now:
                _, i, flight, sensed = heapq.heappop(due)
                try:
                    if sensed is not None:
                        flight.finish(*sensed, *flight.held_command())
                        if flight.k >= flight.plant.n_steps:
                            self._ended(flight)
                            continue
                        flight.plant.env.prefetch(flight.k + lead + i * lead // n)
                    heapq.heappush(due, (flight.due(), i, flight, flight.publish()[:3]))
                except Exception:
                    log.exception("%s: the flight failed", flight.satellite)
                    self.events["failed"] += 1
        wall = time.monotonic() - started
        steps = sum(f.done for f in self.flights)
        log.info("%d satellite(s): %d steps flown in %.2f s (%.0f steps/s)", n, steps, wall,
                 steps / wall if wall > 0 else 0.0)

    def _ended(self, flight: Flight):
        if not self.stop.is_set():
            # Tells the ground that the silence that follows is the end of the pass.
            self._handles.append(self.bus.declare_alive(
                telemetry.liveliness_key(flight.satellite, "ended")))

    def start(self):
        """Fly the satellites: in lock-step each on a thread of its own (each waits for its
        own commands), in real time all together on one thread (the clock paces them)."""
        self.wait_until_ready()
        self.started = time.monotonic()
        if self.lockstep:
            self._threads = [threading.Thread(target=self._fly, args=(f,), daemon=True,
                                              name=f"satellite-{f.satellite}")
                             for f in self.flights]
        else:
            self._threads = [threading.Thread(target=self._fly_together, daemon=True,
                                              name="satellites")]
        for t in self._threads:
            t.start()

    def join(self, timeout=None):
        for t in self._threads:
            t.join(timeout)

    @property
    def finished(self) -> bool:
        return not any(t.is_alive() for t in self._threads)

    def close(self):
        self.stop.set()
        with self.cond:
            self.cond.notify_all()
        self.join(timeout=5)
        for flight in self.flights:
            flight.close()
        for handle in self._handles:
            handle.close()
