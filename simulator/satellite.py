"""One satellite's two halves as objects: the `Plant` (truth, sensors, actuators, anomalies)
and the `FlightSoftware` (EKF, control, exclusions and recovery). `Simulation` wires them
in-process for batch runs; the `fdir satellite` and `fdir estimator` processes each drive one
of them over Zenoh, a step at a time, through the same compiled kernels.
"""

from __future__ import annotations

from collections import deque
from functools import lru_cache

import numpy as np

from . import anomalies
from . import environment as env
from .flight_software import FswParams, FswState, fsw_step, new_output, new_state
from .frames import dcm_to_quat, quat_to_dcm, sensor_basis
from .horizon_sensor import pixel_angles
from .plant import NOISE_WIDTH, SensorParams, advance, initial_state, orbit_attitude, sense
from .scenario import Scenario
from .spacecraft import SENSORS

STAR_REFERENCE_ECI = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


@lru_cache(maxsize=4)
def _noise_chunk(seed: int, index: int) -> np.ndarray:
    return np.random.default_rng([seed, index]).standard_normal((env.CHUNK_STEPS, NOISE_WIDTH))


def noise_rows(seed: int, first_step: int, count: int) -> np.ndarray:
    """Standard normals for steps first_step.., from one generator per chunk of steps."""
    out = np.empty((count, NOISE_WIDTH))
    step = first_step
    while step < first_step + count:
        index, offset = divmod(step, env.CHUNK_STEPS)
        take = min(env.CHUNK_STEPS - offset, first_step + count - step)
        out[step - first_step: step - first_step + take] = _noise_chunk(seed, index)[offset: offset + take]
        step += take
    return out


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
        row = self.env.rows(0, 1)[0]
        w_true = (np.array([0.0, -row[env.OMEGA_O], 0.0])
                  + np.deg2rad(ini.rate_error_deg_s) * _random_axis(rng))
        self.state = initial_state(dcm_to_quat(row[env.A_IO].reshape(3, 3)), w_true,
                                   np.asarray(ini.wheel_momentum_nms, float))
        self.k = 0
        self._pending_dipole = np.zeros(3)

    def sense(self):
        """Step k's sample and truth: (sample, active anomaly slots, truth dict)."""
        row = self.env.rows(self.k, 1)[0]
        noise = noise_rows(self.seed, self.k, 1)[0]
        sample, active, self._pending_dipole = sense(
            self.state, row, noise, self.sensor_params, self.anomaly_params, self.k, self.step_s,
            self.frozen)
        truth = {"q": orbit_attitude(self.state[0:4], row), "w": self.state[4:7].copy(),
                 "h": self.state[7:10].copy(), "eclipse": bool(row[env.ECLIPSE])}
        return sample, active, truth

    def advance(self, wheel_cmd, dipole_cmd) -> np.ndarray:
        """Apply the commands from step k to k+1 (after `sense`); returns the wheel torque."""
        row = self.env.rows(self.k, 1)[0]
        self.state, wheel = advance(self.state, np.asarray(wheel_cmd, float),
                                    np.asarray(dipole_cmd, float), row, self.plant_params,
                                    self.max_dipole, self.step_s, self.substeps,
                                    self.anomaly_params, self.k, self._pending_dipole)
        self.k += 1
        return wheel


class FlightSoftware:
    """On-board software of one satellite: EKF, control, sensor exclusions and recovery.

    Recovery modes (thesis chapter 7): `ignore` leaves an excluded sensor out from the next
    update on; `reset` also re-runs the buffered last N samples without it, from the state
    saved N steps back; `combination` ignores, and resets only once the same sensor has been
    excluded `combination_after` times.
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
        )
        # initial estimate: off by [initial] attitude_error_deg about a random axis from the
        # nadir attitude, rate assumed at rest in the orbit frame
        rng = np.random.default_rng([int(scenario.run.seed), 2**31 - 2])
        angle = np.deg2rad(scenario.initial.attitude_error_deg)
        q_hat = np.concatenate([np.sin(angle / 2) * _random_axis(rng), [np.cos(angle / 2)]])
        omega_o = self.env.rows(0, 1)[0][env.OMEGA_O]
        w_hat = quat_to_dcm(q_hat) @ np.array([0.0, -omega_o, 0.0])
        p0 = np.diag([est.initial_rate_sigma_rad_s**2] * 3 + [(angle / 2) ** 2 + 1e-6] * 4)
        self.state: FswState = new_state(np.concatenate([w_hat, q_hat]), p0)
        self.out = new_output()
        self.k = 0
        self.recovery = recovery
        self.combination_after = combination_after
        self.exclusions_seen = dict.fromkeys(SENSORS, 0)
        self._buffer: deque = deque(maxlen=max(1, buffer_steps))

    def step(self, k: int, sample: np.ndarray):
        """Run the flight software on step k's sample; commands are in self.state after."""
        if self.recovery != "ignore":
            self._buffer.append((k, np.array(sample, dtype=float), _copy_state(self.state)))
        fsw_step(self.state, self.params, np.asarray(sample, dtype=float),
                 self.env.rows(k, 1)[0], self.out)
        self.k = k + 1

    def set_excluded(self, sensor: str, excluded: bool) -> bool:
        """Exclude or restore a sensor; returns whether the past was re-run (reset)."""
        index = SENSORS.index(sensor)
        was = bool(self.state.excluded[index])
        self.state.excluded[index] = excluded
        if not excluded or was:
            return False
        self.exclusions_seen[sensor] += 1
        reset = self.recovery == "reset" or (
            self.recovery == "combination"
            and self.exclusions_seen[sensor] >= self.combination_after)
        if reset and self._buffer:
            self._rerun_buffer()
        return reset

    def _rerun_buffer(self):
        """EKF-reset: back to the state before the oldest buffered sample, then through the
        buffered samples again with the current exclusions."""
        first_k, _, saved = self._buffer[0]
        excluded = self.state.excluded.copy()
        for name, array in zip(saved._fields, saved):
            getattr(self.state, name)[...] = array
        self.state.excluded[:] = excluded
        for k, sample, _ in list(self._buffer):
            fsw_step(self.state, self.params, sample, self.env.rows(k, 1)[0], self.out)

    def observable_without(self, sensor: str) -> bool:
        """Would the attitude stay observable with `sensor` excluded too? It needs two
        non-parallel reference vectors: two vector sensors, or the star tracker (two stars)."""
        vectors = 0
        for i, name in enumerate(SENSORS):
            if name == sensor or self.state.excluded[i]:
                continue
            if name == "star_tracker":
                vectors += 2 if self.star_tracker else 0
            else:
                vectors += 1
        return vectors >= 2


def _copy_state(state: FswState) -> FswState:
    return FswState(*(np.array(a, copy=True) for a in state))
