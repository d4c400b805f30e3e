"""The thesis CubeSat in closed loop: plant and flight software wired in-process.

`Simulation.step()` advances one step; `Simulation.run()` advances many, in compiled blocks
that call the very same step kernel, so a run gives the same numbers either way. Everything
that does not depend on attitude comes from environment tables computed a chunk at a time,
and the sensor noise from a generator seeded per chunk of absolute steps (satellite.py).
"""

from __future__ import annotations

import time as walltime
from typing import Callable

import numpy as np

from . import environment as env
from ._jit import njit
from .flight_software import fsw_step
from .plant import advance, orbit_attitude, sense
from .records import Records
from .satellite import FlightSoftware, Plant, noise_rows  # noqa: F401 (tests import it here)
from .scenario import Scenario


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


class Simulation:
    """Plant + flight software of one satellite, from a scenario, wired in-process."""

    def __init__(self, scenario: Scenario, duration_s: float | None = None):
        self.scenario = scenario
        self.plant = Plant(scenario, duration_s)
        self.flight = FlightSoftware(scenario, self.plant.env)
        self.k = 0

    # the plant's and the flight software's parts, under the names callers use
    step_s = property(lambda self: self.plant.step_s)
    substeps = property(lambda self: self.plant.substeps)
    orbit = property(lambda self: self.plant.orbit)
    epoch = property(lambda self: self.plant.epoch)
    truth_env = property(lambda self: self.plant.env)
    onboard_env = property(lambda self: self.flight.env)
    n_steps = property(lambda self: self.plant.n_steps)
    seed = property(lambda self: self.plant.seed)
    labels = property(lambda self: self.plant.labels)
    sensor_params = property(lambda self: self.plant.sensor_params)
    anomaly_params = property(lambda self: self.plant.anomaly_params)
    fsw = property(lambda self: self.flight.state)
    plant_state = property(lambda self: self.plant.state)

    def load_kernels(self) -> Simulation:
        """Load the plant's and the flight software's live kernels now (a batch run needs only
        closed_loop_block; the processes flying this scenario need these)."""
        self.plant.load_kernels()
        self.flight.load_kernels()
        return self

    def exclude(self, sensor: int, excluded: bool = True):
        self.flight.state.excluded[sensor] = excluded

    def step(self) -> dict:
        """Advance one step (a run of one step: the same compiled kernel as `run`); returns
        that step's sample, estimate, truth and commands."""
        rec = self.run(1)
        return {"k": rec.first_step, "sample": rec.sample[0], "x": rec.x[0],
                "truth_q": rec.truth_q[0], "wheel_cmd": rec.wheel_cmd[0],
                "dipole_cmd": rec.dipole_cmd[0], "wheel": rec.wheel_torque[0]}

    def run(self, steps: int | None = None, block: int = env.CHUNK_STEPS,
            progress: Callable[[int, int], None] | None = None,
            on_block: Callable[[Records, int], None] | None = None) -> Records:
        """Advance `steps` steps (default: to the end of the scenario) and record them;
        `progress(done, steps)` and `on_block(records, done)` are called after each block,
        the latter with the records being filled (rows 0..done-1 are final)."""
        steps = self.n_steps - self.k if steps is None else int(steps)
        rec = Records.allocate(steps, self.k, self.step_s, self.plant.n_slots, self.labels)
        started = walltime.perf_counter()
        done = 0
        while done < steps:
            take = min(block - (self.k % block), steps - done)
            p, f = self.plant, self.flight
            rows = p.env.rows(self.k, take)
            refs = rows if f.env is p.env else f.env.rows(self.k, take)
            noise = p.noise.rows(self.k, take)
            sl = slice(done, done + take)
            rec.eclipse[sl] = rows[:, env.ECLIPSE] != 0.0
            rec.sun_orbit[sl] = np.einsum("nij,nj->ni", rows[:, env.A_IO].reshape(-1, 3, 3),
                                          rows[:, env.SUN])
            p.state = closed_loop_block(
                p.state, f.state, f.out, rows, refs, noise, p.plant_params, p.sensor_params,
                f.params, p.anomaly_params, p.frozen, self.k, p.max_dipole, p.step_s,
                p.substeps, rec.anomaly_active[sl],
                rec.sample[sl], rec.wheel_cmd[sl], rec.dipole_cmd[sl], rec.wheel_torque[sl],
                rec.x[sl], rec.p_diag[sl], rec.innovation[sl], rec.innovation_cov[sl],
                rec.valid[sl], rec.applied[sl], rec.excluded[sl], rec.mode[sl], rec.truth_q[sl],
                rec.truth_q_eci[sl], rec.truth_w[sl], rec.truth_h[sl])
            self.k += take
            p.k = f.k = self.k
            done += take
            if progress is not None:
                progress(done, steps)
            if on_block is not None:
                on_block(rec, done)
        rec.wall_seconds = walltime.perf_counter() - started
        return rec
