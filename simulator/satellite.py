"""One satellite's two halves as objects: the `Plant` (truth, sensors, actuators, anomalies)
and the `FlightSoftware` (EKF, control, exclusions and recovery). `Simulation` wires them
in-process for batch runs; the `fdir satellite` and `fdir estimator` processes each drive one
of them over Zenoh, a step at a time, through the same compiled kernels.
"""

from __future__ import annotations

from functools import cached_property

import numpy as np

from . import anomalies
from . import environment as env
from ._jit import bind
from .flight_software import (HOR_OK, MAG_OK, SAMPLE_SIZE, STAR_OK, SUN_OK, FswParams,
                              FswState, context_buffered_step, context_step, fsw_context,
                              fsw_replay_step, load_state, new_output, new_ring, new_state,
                              save_state, triad_start)
from .frames import dcm_to_quat, quat_to_dcm, sensor_basis
from .horizon_sensor import pixel_angles
from .plant import (NOISE_WIDTH, READ_DIPOLE, READ_H, READ_Q, READ_Q_ECI, READ_SAMPLE, READ_W,
                    SensorParams, actuate, initial_state, observe, plant_context)
from .scenario import Scenario
from .spacecraft import SENSORS, STAR_TRACKER

STAR_REFERENCE_ECI = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


NOISE_BLOCK_STEPS = 1024  # rows drawn at a time: a satellite holds 120 KB of noise, not 4 MB


class NoiseStream:
    """The standard normals of one seed, step by step: one generator per chunk of
    `CHUNK_STEPS` absolute steps, seeded [seed, chunk index], drawn `NOISE_BLOCK_STEPS` rows
    at a time. A generator's draws in pieces are the very numbers of one draw of the whole
    chunk, so this is the same noise whatever the access pattern; going back in a chunk
    draws it again from its start."""

    def __init__(self, seed: int):
        self.seed = int(seed)
        self._chunk = -1
        self._rng: np.random.Generator | None = None
        self._first = 0  # chunk row of _block's first row
        self._block = np.empty((0, NOISE_WIDTH))

    def _seek(self, index: int, offset: int):
        if index != self._chunk or offset < self._first:
            self._chunk, self._first = index, 0
            self._rng = np.random.default_rng([self.seed, index])
            self._block = self._draw(0)
        while offset >= self._first + len(self._block):
            self._first += len(self._block)
            self._block = self._draw(self._first)

    def _draw(self, first: int) -> np.ndarray:
        return self._rng.standard_normal((min(NOISE_BLOCK_STEPS, env.CHUNK_STEPS - first),
                                          NOISE_WIDTH))

    def row(self, step: int) -> np.ndarray:
        """The normals of one step (a view: read it, do not write it)."""
        index, offset = divmod(step, env.CHUNK_STEPS)
        self._seek(index, offset)
        return self._block[offset - self._first]

    def rows(self, first_step: int, count: int) -> np.ndarray:
        """The normals of steps first_step .. first_step + count - 1."""
        out = np.empty((count, NOISE_WIDTH))
        done = 0
        while done < count:
            index, offset = divmod(first_step + done, env.CHUNK_STEPS)
            self._seek(index, offset)
            start = offset - self._first
            take = min(len(self._block) - start, count - done)
            out[done: done + take] = self._block[start: start + take]
            done += take
        return out


def noise_rows(seed: int, first_step: int, count: int) -> np.ndarray:
    """Standard normals for steps first_step.., from one generator per chunk of steps."""
    return NoiseStream(seed).rows(first_step, count)


def _random_axis(rng: np.random.Generator) -> np.ndarray:
    axis = rng.standard_normal(3)
    return axis / np.linalg.norm(axis)


def uplinked_orbit(scenario: Scenario):
    """The element set as uplinked: the scenario's orbit through a TLE. The plant flies it
    too (the thesis's setup: SGP4 from one TLE on both sides), so there is no orbit-knowledge
    error and one environment table can serve both."""
    orbit = scenario.orbit()
    return type(orbit).from_tle(*orbit.tle())


class Plant:
    """Truth of one satellite. The true attitude starts nadir pointing, at rest in the orbit
    frame (plus [initial] rate_error_deg_s about a random axis)."""

    def __init__(self, scenario: Scenario, duration_s: float | None = None):
        sc = scenario.spacecraft
        self.scenario = scenario
        self.satellite_id = scenario.satellite_id
        self.step_s = float(scenario.run.step_s)
        self.substeps = int(scenario.run.substeps)
        self.orbit = uplinked_orbit(scenario)
        self.epoch = scenario.epoch
        self.env = env.Environment(self.orbit, self.epoch, self.step_s)
        self.n_steps = int(round(scenario.duration_s(duration_s=duration_s) / self.step_s))
        self.seed = int(scenario.run.seed)
        self.plant_params = sc.plant_params()
        self.sensor_params = SensorParams(
            sun_boresight=np.asarray(sc.sun_sensor_boresight, dtype=float),
            sun_cos_half_fov=float(np.cos(np.deg2rad(sc.sun_sensor_fov_deg / 2))),
            horizon_basis=sensor_basis(sc.horizon_sensor_boresight),
            horizon_cos_half_fov=float(np.cos(np.deg2rad(sc.horizon_sensor_fov_deg / 2))),
            horizon_azimuths=pixel_angles(int(sc.horizon_limb_points)),
            horizon_min_points=int(sc.horizon_min_points),
            sigma=sc.sensor_sigma_rad(),
            star_enabled=bool(sc.star_tracker_enabled),
            star_ref_eci=STAR_REFERENCE_ECI,
            wheel_inertia=float(sc.wheel_inertia_kg_m2),
        )
        self.max_dipole = float(sc.magnetorquer_max_dipole_am2)
        self.anomaly_params, self.labels, self.n_slots = anomalies.build(
            scenario.anomalies, sc, self.step_s, self.orbit.period_s)
        self.frozen = np.zeros((3, 4))
        ini = scenario.initial
        rng = np.random.default_rng([self.seed, 2**31 - 1])
        row = self.env.row(0)
        w_true = (np.array([0.0, -row[env.OMEGA_O], 0.0])
                  + np.deg2rad(ini.rate_error_deg_s) * _random_axis(rng))
        self.state = initial_state(dcm_to_quat(row[env.A_IO].reshape(3, 3)), w_true,
                                   np.asarray(ini.wheel_momentum_nms, float))
        self.k = 0
        self.noise = NoiseStream(self.seed)
        self._row = row  # the environment row of the step sensed last
        self._pending_dipole = np.zeros(3)  # and the panel dipole its advance adds

    # The live kernels are loaded on first use, not when the plant is made: a batch run
    # (simulation.closed_loop_block) never calls them, and loading them took 0.6 s of its start.
    @cached_property
    def _context(self):
        return plant_context(self.sensor_params, self.anomaly_params, self.plant_params,
                             self.frozen, self.max_dipole, self.step_s, self.substeps)

    def load_kernels(self) -> Plant:
        """Load the live kernels now (a live plant's first step is then not late by them)."""
        self._observe, self._actuate
        return self

    @cached_property
    def _observe(self):
        return bind(observe, self._context, self.state, self._row, self.noise.row(0), 0)

    @cached_property
    def _actuate(self):
        return bind(actuate, self._context, self.state, np.zeros(3), np.zeros(3), self._row, 0,
                    self._pending_dipole)

    def sense(self):
        """Step k's sample and truth: (sample, active anomaly slots, truth dict)."""
        k = self.k
        row = self.env.row(k)
        reading, active = self._observe(self._context, self.state, row, self.noise.row(k), k)
        self._row, self._pending_dipole = row, reading[READ_DIPOLE]
        truth = {"q": reading[READ_Q], "q_eci": reading[READ_Q_ECI], "w": reading[READ_W],
                 "h": reading[READ_H], "eclipse": row[env.ECLIPSE] != 0.0}
        return reading[READ_SAMPLE], active, truth

    def advance(self, wheel_cmd, dipole_cmd) -> np.ndarray:
        """Apply the commands from step k to k+1 (after `sense`); returns the wheel torque."""
        self.state, wheel = self._actuate(
            self._context, self.state, np.asarray(wheel_cmd, float),
            np.asarray(dipole_cmd, float), self._row, self.k, self._pending_dipole)
        self.k += 1
        return wheel


VECTORS_NEEDED = 2
_SAMPLE_VALID = (MAG_OK, HOR_OK, SUN_OK, STAR_OK)
_NONE_EXCLUDED = bytes(len(SENSORS))


class FlightSoftware:
    """On-board software of one satellite: EKF, control, sensor exclusions and recovery.

    Recovery modes (thesis chapter 7): `ignore` leaves an excluded sensor out from the next
    update on; `reset` also goes back to the state saved before the oldest of the last N
    buffered samples and runs them again without the sensor, each with the actuator commands
    that were really applied after it (the estimate of the past changes; what was commanded
    then does not), and when the sensor is restored runs them again with it back in, since
    the diagnosis restores a sensor only after its recent readings were found normal;
    `combination` ignores, and resets only once the same sensor has been excluded
    `combination_after` times. An exclusion that lapses (its lease ran out, or it had to be
    lifted to keep the attitude observable) ends without a re-run: nobody vouched for the
    buffered readings.
    """

    RECOVERY_MODES = ("ignore", "reset", "combination")

    def __init__(self, scenario: Scenario, environment: env.Environment | None = None,
                 recovery: str = "ignore", buffer_steps: int = 30, combination_after: int = 3):
        if recovery not in self.RECOVERY_MODES:
            raise ValueError(f"recovery must be one of {', '.join(self.RECOVERY_MODES)}")
        sc = scenario.spacecraft
        est, ctl = scenario.estimator, scenario.control
        self.satellite_id = scenario.satellite_id
        self.step_s = float(scenario.run.step_s)
        self.epoch = scenario.epoch
        self.star_tracker = bool(sc.star_tracker_enabled)
        self.env = environment or env.Environment(uplinked_orbit(scenario), self.epoch, self.step_s)
        sigma = sc.sensor_sigma_rad()
        self.params = FswParams(
            inertia=sc.inertia, inertia_inv=np.linalg.inv(sc.inertia),
            rate_noise=float(est.rate_noise_rad_s),
            sensor_sigma=np.sqrt(sigma**2 + np.deg2rad(est.reference_sigma_deg) ** 2),
            step_s=self.step_s, substeps=int(est.substeps),
            natural_freq=float(ctl.natural_frequency_rad_s), damping=float(ctl.damping),
            dump_gain=float(ctl.dumping_gain_per_s), dump_delay_s=float(ctl.dumping_delay_s),
            panel_normal=sc.main_panel_normal,
            max_torque_nm=float(sc.wheel_max_torque_nm),
            max_momentum_nms=float(sc.wheel_max_momentum_nms),
            max_dipole_am2=float(sc.magnetorquer_max_dipole_am2),
            wheel_inertia=float(sc.wheel_inertia_kg_m2), star_ref_eci=STAR_REFERENCE_ECI,
            initial_rate_sigma=float(est.initial_rate_sigma_rad_s),
        )
        # initial estimate: off by [initial] attitude_error_deg about a random axis from the
        # nadir attitude, rate assumed at rest in the orbit frame
        rng = np.random.default_rng([int(scenario.run.seed), 2**31 - 2])
        angle = np.deg2rad(scenario.initial.attitude_error_deg)
        q_hat = np.concatenate([np.sin(angle / 2) * _random_axis(rng), [np.cos(angle / 2)]])
        omega_o = self.env.row(0)[env.OMEGA_O]
        w_hat = quat_to_dcm(q_hat) @ np.array([0.0, -omega_o, 0.0])
        p0 = np.diag([self.params.initial_rate_sigma**2] * 3 + [(angle / 2) ** 2 + 1e-6] * 4)
        self.state: FswState = new_state(np.concatenate([w_hat, q_hat]), p0)
        self.out = new_output()
        self.k = 0
        self.recovery = recovery
        self.combination_after = combination_after
        self.exclusions_seen = dict.fromkeys(SENSORS, 0)
        self.resets = 0
        self._reset_sensors: set[str] = set()
        n = max(1, buffer_steps)
        self._ring = new_ring(n)  # the reset buffer: state before each buffered sample,
        self._samples = np.zeros((n, SAMPLE_SIZE))  # the sample,
        self._applied = np.zeros((n, 6))  # the wheel torque and dipole commanded after it,
        self._steps = np.zeros(n, dtype=np.int64)  # its step
        self._buffered = 0
        self._next_slot = 0

    # loaded on first use, as the plant's: a batch run never calls them (0.3 s of its start)
    @cached_property
    def _context(self):
        return fsw_context(self.state, self.params, self.out, self._ring, self._samples,
                           self._applied)

    def load_kernels(self) -> FlightSoftware:
        """Load the live kernels now (the estimator's first step is then not late by them)."""
        self._step, self._buffered_step, self._replay, self._save, self._load
        return self

    @cached_property
    def _step(self):
        return bind(context_step, self._context, np.zeros(SAMPLE_SIZE), self.env.row(0))

    @cached_property
    def _buffered_step(self):
        return bind(context_buffered_step, self._context, np.zeros(SAMPLE_SIZE),
                    self.env.row(0), 0)

    @cached_property
    def _replay(self):
        return bind(fsw_replay_step, self.state, self.params, np.zeros(SAMPLE_SIZE),
                    self.env.row(0), self.out, np.zeros(3), np.zeros(3))

    @cached_property
    def _save(self):
        return bind(save_state, self.state, self._ring, 0)

    @cached_property
    def _load(self):
        return bind(load_state, self._ring, 0, self.state)

    def step(self, k: int, sample: np.ndarray):
        """Run the flight software on step k's sample; commands are in self.state after."""
        sample = np.asarray(sample, dtype=float)
        if self.recovery == "ignore":
            self._step(self._context, sample, self.env.row(k))
        else:
            slot = self._next_slot
            self._buffered_step(self._context, sample, self.env.row(k), slot)
            self._steps[slot] = k
            self._next_slot = (slot + 1) % self._steps.size
            self._buffered = min(self._buffered + 1, self._steps.size)
        self.k = k + 1

    def start_mid_pass(self, k: int, sample: np.ndarray) -> bool:
        """Before a first sample that is not the pass's first (a restarted or late estimator):
        the scenario's initial estimate is for step 0, so start from TRIAD on this sample
        instead (flight_software.triad_start, as a lost filter starts again). False, and the
        estimate left as it is, without two usable non-parallel vectors."""
        row = self.env.row(k)
        a_io = row[env.A_IO].reshape(3, 3)
        found, x, p = triad_start(self.state, self.params, np.asarray(sample, dtype=float),
                                  a_io @ row[env.B], a_io @ row[env.SUN],
                                  float(row[env.OMEGA_O]))
        if found:
            self.state.x[:] = x
            self.state.p[...] = p
        return found

    def any_excluded(self) -> bool:
        return self.state.excluded.tobytes() != _NONE_EXCLUDED

    def excluded(self) -> list[str]:
        if not self.any_excluded():
            return []
        return [name for i, name in enumerate(SENSORS) if self.state.excluded[i]]

    def set_excluded(self, sensor: str, excluded: bool, rerun: bool = True) -> bool:
        """Exclude or restore a sensor; returns whether the buffer was run again (reset).
        `rerun=False` is a lapse: the flag changes, the past is left as it is."""
        index = SENSORS.index(sensor)
        if bool(self.state.excluded[index]) == excluded:
            return False
        self.state.excluded[index] = excluded
        if excluded:
            self.exclusions_seen[sensor] += 1
            reset = self.recovery == "reset" or (
                self.recovery == "combination"
                and self.exclusions_seen[sensor] >= self.combination_after)
            if reset:
                self._reset_sensors.add(sensor)
        else:
            reset = sensor in self._reset_sensors
            self._reset_sensors.discard(sensor)
        if reset and rerun and self._buffered:
            self._rerun_buffer()
            return True
        return False

    def _rerun_buffer(self):
        """EKF reset: back to the state before the oldest buffered sample, then through the
        buffered samples again with the current exclusions and the applied commands. Each
        entry's saved state becomes the re-estimated one, so a later reset starts from it."""
        n = self._steps.size
        oldest = (self._next_slot - self._buffered) % n
        self._load(self._ring, oldest, self.state)
        for j in range(self._buffered):
            slot = (oldest + j) % n
            if j:
                self._save(self.state, self._ring, slot)
            self._replay(self.state, self.params, self._samples[slot],
                         self.env.row(int(self._steps[slot])), self.out,
                         self._applied[slot, 0:3], self._applied[slot, 3:6])
        self.resets += 1

    def valid_vectors(self, valid, excluded) -> int:
        """Reference vectors the EKF would have: each valid, not excluded vector sensor gives
        one, the star tracker two."""
        count = 0
        for i, name in enumerate(SENSORS):
            if valid[i] and not excluded[i]:
                count += 2 if i == STAR_TRACKER else 1
        return count

    def observable_without(self, sensor: str) -> tuple[bool, str]:
        """Would the attitude stay observable with `sensor` excluded too, with the sensors
        valid at the last sample? It needs two non-parallel reference vectors. (ok, why)"""
        excluded = self.state.excluded.copy()
        excluded[SENSORS.index(sensor)] = True
        left = self.valid_vectors(self.out.valid, excluded)
        if left >= VECTORS_NEEDED:
            return True, ""
        notes = [f"{n} excluded" if excluded[i] and n != sensor else f"{n} not valid now"
                 for i, n in enumerate(SENSORS)
                 if n != sensor and (excluded[i] or not self.out.valid[i])
                 and (n != "star_tracker" or self.star_tracker)]
        return False, (f"excluding {sensor} would leave {left} valid reference vector"
                       f"{'' if left == 1 else 's'} ({', '.join(notes)}); the attitude needs "
                       f"{VECTORS_NEEDED}")

    def lift_for_observability(self, sample: np.ndarray) -> list[str]:
        """Before a sample: lift exclusions (lapses, no re-run) while the sensors valid in it,
        minus the excluded ones, would give fewer than two reference vectors."""
        if not self.any_excluded():
            return []
        valid = [sample[i] != 0.0 for i in _SAMPLE_VALID]
        lifted = []
        for i, name in enumerate(SENSORS):
            if self.valid_vectors(valid, self.state.excluded) >= VECTORS_NEEDED:
                break
            if self.state.excluded[i] and valid[i]:
                self.set_excluded(name, False, rerun=False)
                lifted.append(name)
        return lifted

