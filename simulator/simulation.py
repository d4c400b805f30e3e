"""The thesis CubeSat in closed loop: plant and flight software wired in-process.

`Simulation.step()` advances one step; `Simulation.run()` advances many, in compiled blocks
that call the very same step kernel, so a run gives the same numbers either way. Everything
that does not depend on attitude comes from environment tables computed a chunk at a time,
and the sensor noise from a generator seeded per chunk of absolute steps.
"""

from __future__ import annotations

import time as walltime
from typing import Callable

import numpy as np

from . import anomalies
from . import environment as env
from ._jit import literally, njit
from .flight_software import FswParams, fsw_step, new_output, new_state
from .frames import dcm_to_quat, quat_mul, quat_to_dcm, sensor_basis
from .horizon_sensor import pixel_angles
from .plant import NOISE_WIDTH, SensorParams, advance, initial_state, orbit_attitude, sense
from .records import Records
from .scenario import Scenario


def noise_rows(seed: int, first_step: int, count: int) -> np.ndarray:
    """Standard normals for steps first_step.., from one generator per chunk of steps."""
    out = np.empty((count, NOISE_WIDTH))
    step = first_step
    while step < first_step + count:
        index, offset = divmod(step, env.CHUNK_STEPS)
        take = min(env.CHUNK_STEPS - offset, first_step + count - step)
        block = np.random.default_rng([seed, index]).standard_normal((env.CHUNK_STEPS, NOISE_WIDTH))
        out[step - first_step: step - first_step + take] = block[offset: offset + take]
        step += take
    return out


@njit
def _closed_loop_step(plant_state, fsw, fsw_out, row, ref, noise, pp, sp, fp, ap, frozen, k,
                      max_dipole, step_s, substeps):
    """One step: sense, flight software, actuate.
    Returns (plant state, sample, wheel torque, active anomaly slots)."""
    sample, active, panel_dipole = sense(plant_state, row, noise, sp, ap, k, step_s, frozen)
    fsw_step(fsw, fp, sample, ref, fsw_out)
    new_state, wheel = advance(plant_state, fsw.wheel_cmd, fsw.dipole_cmd, row, pp, max_dipole,
                               step_s, substeps, ap, k, panel_dipole)
    return new_state, sample, wheel, active


@njit
def closed_loop_block(plant_state, fsw, fsw_out, rows, refs, noise, pp, sp, fp, ap, frozen,
                      first_step, max_dipole, step_s, substeps, rec_active, rec_sample, rec_wheel_cmd, rec_dipole_cmd, rec_wheel,
                      rec_x, rec_p_diag, rec_innovation, rec_cov, rec_valid, rec_applied,
                      rec_excluded, rec_mode, rec_truth_q, rec_truth_q_eci, rec_truth_w,
                      rec_truth_h):
    literally(substeps)
    # Element loops: numba's whole-row array assignment checks for aliasing and is
    # several times slower than the copies themselves.
    for k in range(rows.shape[0]):
        q_true = orbit_attitude(plant_state[0:4], rows[k])
        for i in range(4):
            rec_truth_q[k, i] = q_true[i]
            rec_truth_q_eci[k, i] = plant_state[i]
        for i in range(3):
            rec_truth_w[k, i] = plant_state[4 + i]
            rec_truth_h[k, i] = plant_state[7 + i]
        plant_state, sample, wheel, active = _closed_loop_step(
            plant_state, fsw, fsw_out, rows[k], refs[k], noise[k], pp, sp, fp, ap, frozen,
            first_step + k, max_dipole, step_s, substeps)
        for i in range(active.shape[0]):
            rec_active[k, i] = active[i]
        for i in range(sample.shape[0]):
            rec_sample[k, i] = sample[i]
        for i in range(3):
            rec_wheel_cmd[k, i] = fsw.wheel_cmd[i]
            rec_dipole_cmd[k, i] = fsw.dipole_cmd[i]
            rec_wheel[k, i] = wheel[i]
        for i in range(7):
            rec_x[k, i] = fsw.x[i]
            rec_p_diag[k, i] = fsw.p[i, i]
        for s in range(fsw_out.valid.shape[0]):
            for i in range(3):
                rec_innovation[k, s, i] = fsw_out.innovation[s, i]
                for j in range(3):
                    rec_cov[k, s, i, j] = fsw_out.innovation_cov[s, i, j]
            rec_valid[k, s] = fsw_out.valid[s]
            rec_applied[k, s] = fsw_out.applied[s]
            rec_excluded[k, s] = fsw.excluded[s]
        rec_mode[k] = fsw.misc[1]
    return plant_state


def _random_axis(rng: np.random.Generator) -> np.ndarray:
    axis = rng.standard_normal(3)
    return axis / np.linalg.norm(axis)


class Simulation:
    """Plant + flight software of one satellite, from a scenario."""

    def __init__(self, scenario: Scenario, duration_s: float | None = None):
        self.scenario = scenario
        sc = scenario.spacecraft
        run = scenario.run
        self.step_s = float(run.step_s)
        self.substeps = int(run.substeps)
        # The plant flies the element set the flight software was given (the thesis's setup:
        # SGP4 from one TLE on both sides), so there is no orbit-knowledge error and one
        # environment table serves both the truth and the on-board reference models.
        self.orbit = type(scenario.orbit()).from_tle(*scenario.orbit().tle())
        self.epoch = scenario.epoch
        self.truth_env = env.Environment(self.orbit, self.epoch, self.step_s)
        self.onboard_env = self.truth_env
        total = scenario.duration_s(duration_s=duration_s)
        self.n_steps = int(round(total / self.step_s))
        self.seed = int(run.seed)
        self.k = 0

        self.plant_params = sc.plant_params()
        star_ref = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        basis = sensor_basis(np.asarray(sc.horizon_sensor_boresight, dtype=float))
        sigma = sc.sensor_sigma_rad()
        self.sensor_params = SensorParams(
            sun_boresight=np.asarray(sc.sun_sensor_boresight, dtype=float),
            sun_cos_half_fov=float(np.cos(np.deg2rad(sc.sun_sensor_fov_deg / 2))),
            horizon_basis=basis,
            horizon_cos_half_fov=float(np.cos(np.deg2rad(sc.horizon_sensor_fov_deg / 2))),
            horizon_azimuths=pixel_angles(int(sc.horizon_limb_points)),
            horizon_min_points=int(sc.horizon_min_points),
            sigma=sigma,
            star_enabled=bool(sc.star_tracker_enabled),
            star_ref_eci=star_ref,
            wheel_inertia=float(sc.wheel_inertia_kg_m2),
        )
        est, ctl = scenario.estimator, scenario.control
        ref_sigma = np.deg2rad(est.reference_sigma_deg)
        self.fsw_params = FswParams(
            inertia=sc.inertia, inertia_inv=np.linalg.inv(sc.inertia),
            rate_noise=float(est.rate_noise_rad_s),
            sensor_sigma=np.sqrt(sigma**2 + ref_sigma**2),
            step_s=self.step_s, substeps=int(est.substeps),
            natural_freq=float(ctl.natural_frequency_rad_s), damping=float(ctl.damping),
            dump_gain=float(ctl.dumping_gain_per_s), dump_delay_s=float(ctl.dumping_delay_s),
            panel_normal=sc.main_panel_normal,
            max_torque_nm=float(sc.wheel_max_torque_nm),
            max_momentum_nms=float(sc.wheel_max_momentum_nms),
            max_dipole_am2=float(sc.magnetorquer_max_dipole_am2),
            wheel_inertia=float(sc.wheel_inertia_kg_m2), star_ref_eci=star_ref,
        )
        self.max_dipole = float(sc.magnetorquer_max_dipole_am2)
        self.anomaly_params, self.labels, self.n_slots = anomalies.build(
            scenario.anomalies, sc, self.step_s, self.orbit.period_s)
        self.frozen = np.zeros((3, 4))
        self._initialise()

    def _initialise(self):
        """True attitude: nadir pointing, at rest in the orbit frame. Estimate: off by
        [initial] attitude_error_deg about a random axis, rate assumed at rest in ORC."""
        ini = self.scenario.initial
        rng = np.random.default_rng([self.seed, 2**31 - 1])
        row = self.truth_env.rows(0, 1)[0]
        a_io = row[env.A_IO].reshape(3, 3)
        omega_o = row[env.OMEGA_O]
        q_io = dcm_to_quat(a_io)
        w_true = np.array([0.0, -omega_o, 0.0]) + np.deg2rad(ini.rate_error_deg_s) * _random_axis(rng)
        self.plant_state = initial_state(q_io, w_true, np.asarray(ini.wheel_momentum_nms, float))
        angle = np.deg2rad(ini.attitude_error_deg)
        delta = np.concatenate([np.sin(angle / 2) * _random_axis(rng), [np.cos(angle / 2)]])
        q_hat = quat_mul(np.array([0.0, 0.0, 0.0, 1.0]), delta)
        w_hat = quat_to_dcm(q_hat) @ np.array([0.0, -omega_o, 0.0])
        est = self.scenario.estimator
        p0 = np.diag([est.initial_rate_sigma_rad_s**2] * 3 + [(angle / 2) ** 2 + 1e-6] * 4)
        self.fsw = new_state(np.concatenate([w_hat, q_hat]), p0)
        self.fsw_out = new_output()

    def exclude(self, sensor: int, excluded: bool = True):
        self.fsw.excluded[sensor] = excluded

    def step(self) -> dict:
        """Advance one step (a run of one step: the same compiled kernel as `run`); returns
        that step's sample, estimate, truth and commands."""
        rec = self.run(1)
        return {"k": rec.first_step, "sample": rec.sample[0], "x": rec.x[0],
                "truth_q": rec.truth_q[0], "wheel_cmd": rec.wheel_cmd[0],
                "dipole_cmd": rec.dipole_cmd[0], "wheel": rec.wheel_torque[0]}

    def run(self, steps: int | None = None, block: int = env.CHUNK_STEPS,
            progress: Callable[[int, int], None] | None = None) -> Records:
        """Advance `steps` steps (default: to the end of the scenario) and record them."""
        steps = self.n_steps - self.k if steps is None else int(steps)
        rec = Records.allocate(steps, self.k, self.step_s, self.n_slots, self.labels)
        started = walltime.perf_counter()
        done = 0
        while done < steps:
            take = min(block - (self.k % block), steps - done)
            rows = self.truth_env.rows(self.k, take)
            refs = rows if self.onboard_env is self.truth_env else self.onboard_env.rows(self.k, take)
            noise = noise_rows(self.seed, self.k, take)
            sl = slice(done, done + take)
            rec.eclipse[sl] = rows[:, env.ECLIPSE] != 0.0
            rec.sun_orbit[sl] = np.einsum("nij,nj->ni", rows[:, env.A_IO].reshape(-1, 3, 3),
                                          rows[:, env.SUN])
            self.plant_state = closed_loop_block(
                self.plant_state, self.fsw, self.fsw_out, rows, refs, noise, self.plant_params,
                self.sensor_params, self.fsw_params, self.anomaly_params, self.frozen, self.k,
                self.max_dipole, self.step_s, self.substeps, rec.anomaly_active[sl],
                rec.sample[sl], rec.wheel_cmd[sl], rec.dipole_cmd[sl], rec.wheel_torque[sl],
                rec.x[sl], rec.p_diag[sl], rec.innovation[sl], rec.innovation_cov[sl],
                rec.valid[sl], rec.applied[sl], rec.excluded[sl], rec.mode[sl], rec.truth_q[sl],
                rec.truth_q_eci[sl], rec.truth_w[sl], rec.truth_h[sl])
            self.k += take
            done += take
            if progress is not None:
                progress(done, steps)
        rec.wall_seconds = walltime.perf_counter() - started
        return rec
