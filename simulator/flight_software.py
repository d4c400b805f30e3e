"""The on-board flight software: EKF, attitude control and momentum dumping, one step at a
time, with each sensor excludable on its own (the recovery of thesis chapter 7).

One `fsw_step` per telemetry sample, in this order: model update from the previous step
under the torque commanded then; measurement updates in the thesis order (magnetometer,
horizon sensor, sun sensor, then the optional star tracker); controller and momentum
dumping, whose commands act until the next sample. Reference vectors come from the on-board
models (environment.py evaluated on the uploaded TLE's orbit).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from . import environment as env
from ._jit import StructType, njit, struct
from .linalg import mv, norm
from .actuators import limit_dipole, limit_wheel_torque
from .control import (momentum_dumping_dipole, orbit_rate_in_body, quaternion_feedback,
                      sun_pointing_command)
from .ekf import predict, vector_update
from .frames import dcm_to_quat, quat_to_dcm
from .spacecraft import HORIZON_SENSOR, MAGNETOMETER, STAR_TRACKER, SUN_SENSOR
from .triad import parallel, triad_matrix

# Layout of one telemetry sample (the plant's sensor outputs), see plant.sense.
MAG, MAG_OK, SUN, SUN_OK, HOR, HOR_OK, WHEEL, STAR, STAR_OK = (
    slice(0, 3), 3, slice(4, 7), 7, slice(8, 11), 11, slice(12, 15), slice(15, 21), 21)
SAMPLE_SIZE = 22
N_SENSORS = 4
NADIR_MODE, SUN_MODE = 0, 1
NADIR_O = np.array([0.0, 0.0, 1.0])


@dataclass
class EstimatorConfig:
    """EKF tuning (the [estimator] scenario table)."""

    rate_noise_rad_s: float = 2e-5
    substeps: int = 10
    reference_sigma_deg: float = 0.0
    initial_rate_sigma_rad_s: float = 1e-3


@dataclass
class ControlConfig:
    """Controller and momentum-dumping tuning (the [control] scenario table)."""

    natural_frequency_rad_s: float = 0.05
    damping: float = 0.9
    dumping_gain_per_s: float = 0.002
    dumping_delay_s: float = 200.0


class FswParams(NamedTuple):
    inertia: np.ndarray
    inertia_inv: np.ndarray
    rate_noise: float
    sensor_sigma: np.ndarray  # (4,) rad, measurement plus reference-model noise
    step_s: float
    substeps: int
    natural_freq: float
    damping: float
    dump_gain: float
    dump_delay_s: float
    panel_normal: np.ndarray
    max_torque_nm: float
    max_momentum_nms: float
    max_dipole_am2: float
    wheel_inertia: float
    star_ref_eci: np.ndarray  # (2, 3)
    initial_rate_sigma: float  # rad/s, of a filter started afresh


class FswState(NamedTuple):
    """Mutable arrays of the flight software (changed in place by fsw_step)."""

    x: np.ndarray  # (7,) [w_B^I, q_ORC->B]
    p: np.ndarray  # (7, 7)
    wheel_cmd: np.ndarray  # (3,) N m, limited
    dipole_cmd: np.ndarray  # (3,) A m^2, limited
    torque_model: np.ndarray  # (3,) N_m - N_w the model update uses
    h_prev: np.ndarray  # (3,) wheel momentum at the previous sample
    excluded: np.ndarray  # (4,) bool
    misc: np.ndarray  # [initialised, mode, time in mode, restarts of a lost filter]


class StepOutput(NamedTuple):
    """Per-step diagnostics of fsw_step (written in place)."""

    innovation: np.ndarray  # (4, 3)
    innovation_cov: np.ndarray  # (4, 3, 3)
    valid: np.ndarray  # (4,) bool, a reading was there
    applied: np.ndarray  # (4,) bool, the update changed the state


def new_state(x0: np.ndarray, p0: np.ndarray) -> FswState:
    return FswState(
        x=np.array(x0, dtype=float), p=np.array(p0, dtype=float), wheel_cmd=np.zeros(3),
        dipole_cmd=np.zeros(3), torque_model=np.zeros(3), h_prev=np.zeros(3),
        excluded=np.zeros(N_SENSORS, dtype=np.bool_), misc=np.zeros(4))


def new_output() -> StepOutput:
    return StepOutput(np.zeros((N_SENSORS, 3)), np.zeros((N_SENSORS, 3, 3)),
                      np.zeros(N_SENSORS, dtype=np.bool_), np.zeros(N_SENSORS, dtype=np.bool_))


@njit
def _update(s, out, index, x, p, v_b, v_o, sigma):
    apply = not s.excluded[index]
    x, p, e, cov = vector_update(x, p, v_b, v_o, sigma, apply)
    out.innovation[index] = e
    out.innovation_cov[index] = cov
    out.valid[index] = True
    out.applied[index] = apply
    return x, p


@njit
def _estimate(s, fp, sample, ref, out):
    """Model update and measurement updates of one sample, and the mode bookkeeping; writes
    the new estimate into `s` and returns (field in body axes for the controller, wheel
    momentum)."""
    a_io = ref[env.A_IO].reshape(3, 3)
    omega_o = ref[env.OMEGA_O]
    h_w = sample[WHEEL] * fp.wheel_inertia
    x = s.x.copy()
    p = s.p.copy()
    if s.misc[0] != 0.0:
        x, p = predict(x, p, s.torque_model, 0.5 * (s.h_prev + h_w), omega_o, fp.inertia,
                       fp.inertia_inv, fp.rate_noise, fp.step_s, fp.substeps)
    out.innovation[:] = 0.0
    out.innovation_cov[:] = 0.0
    out.valid[:] = False
    out.applied[:] = False
    b_o = mv(a_io, ref[env.B])
    b_o_unit = b_o / norm(b_o)
    mag_usable = sample[MAG_OK] != 0.0
    if mag_usable:
        m = sample[MAG]
        x, p = _update(s, out, MAGNETOMETER, x, p, m / norm(m), b_o_unit,
                       fp.sensor_sigma[MAGNETOMETER])
    if sample[HOR_OK] != 0.0:
        x, p = _update(s, out, HORIZON_SENSOR, x, p, sample[HOR], NADIR_O,
                       fp.sensor_sigma[HORIZON_SENSOR])
    sun_o = mv(a_io, ref[env.SUN])
    if sample[SUN_OK] != 0.0:
        x, p = _update(s, out, SUN_SENSOR, x, p, sample[SUN], sun_o, fp.sensor_sigma[SUN_SENSOR])
    if sample[STAR_OK] != 0.0:
        for j in range(2):
            x, p = _update(s, out, STAR_TRACKER, x, p, sample[STAR][3 * j: 3 * j + 3],
                           mv(a_io, fp.star_ref_eci[j]), fp.sensor_sigma[STAR_TRACKER])

    if not (np.isfinite(x).all() and np.isfinite(p).all()):
        x, p = _restart(s, fp, sample, b_o, sun_o, omega_o)
        out.innovation[:] = 0.0
        out.innovation_cov[:] = 0.0
        out.valid[:] = False
        out.applied[:] = False
    mode = NADIR_MODE if ref[env.ECLIPSE] != 0.0 else SUN_MODE
    if s.misc[0] == 0.0 or mode != int(s.misc[1]):
        s.misc[2] = 0.0
    else:
        s.misc[2] += fp.step_s
    s.misc[1] = mode
    s.x[:] = x
    s.p[:] = p
    if mag_usable and not s.excluded[MAGNETOMETER]:
        field_b = sample[MAG].copy()
    else:
        field_b = mv(quat_to_dcm(x[3:7]), b_o)
    return field_b, h_w


@njit
def triad_start(s, fp, sample, b_o, sun_o, omega_o):
    """(found, x, P) of a filter started on this sample: the attitude from TRIAD
    (simulator/triad.py) on the most precise pair of valid, not excluded, non-parallel
    vectors (magnetometer, horizon and sun sensor), uncertain by 3 sigma of the pair's second
    (at least 1 deg); without such a pair (found False) nadir pointing, 90 deg uncertain. At
    rest in the orbit frame. `b_o`, `sun_o`: the field and the sun in orbit axes."""
    sigmas, vectors, references = np.empty(3), np.empty((3, 3)), np.empty((3, 3))
    vectors[0], vectors[1], vectors[2] = sample[MAG], sample[HOR], sample[SUN]
    references[0], references[1], references[2] = b_o, NADIR_O, sun_o
    n = 0
    for j, (index, ok) in enumerate(((MAGNETOMETER, MAG_OK), (HORIZON_SENSOR, HOR_OK),
                                     (SUN_SENSOR, SUN_OK))):
        if sample[ok] != 0.0 and not s.excluded[index]:
            sigmas[n] = fp.sensor_sigma[index]
            vectors[n] = vectors[j]
            references[n] = references[j]
            n += 1
    q = np.array([0.0, 0.0, 0.0, 1.0])
    half_angle = np.pi / 4.0
    order = np.argsort(sigmas[:n])
    found = False
    for a in range(n):  # the most precise pair that is not parallel
        for b in range(a + 1, n):
            if found:
                break
            v1, v2 = vectors[order[a]], vectors[order[b]]
            r1, r2 = references[order[a]], references[order[b]]
            if not (parallel(v1, v2) or parallel(r1, r2)):
                q = dcm_to_quat(triad_matrix(v1, v2, r1, r2))
                half_angle = max(3.0 * sigmas[order[b]], np.deg2rad(1.0)) / 2.0
                found = True
    x = np.empty(7)
    x[0:3] = mv(quat_to_dcm(q), np.array([0.0, -omega_o, 0.0]))
    x[3:7] = q
    p = np.zeros((7, 7))
    for i in range(3):
        p[i, i] = fp.initial_rate_sigma ** 2
    for i in range(3, 7):
        p[i, i] = half_angle ** 2
    return found, x, p


@njit
def _restart(s, fp, sample, b_o, sun_o, omega_o):
    """(x, P) of a filter started afresh (`triad_start`) once its state has become NaN or
    infinite (an estimate tumbling faster than its model update can follow, with sensors
    excluded); counted in misc[3]."""
    s.misc[3] += 1.0
    _, x, p = triad_start(s, fp, sample, b_o, sun_o, omega_o)
    return x, p


@njit
def _command(s, wheel, dipole, field_b, h_w):
    """The commands that act until the next sample, and the torque the next model update
    assumes they apply: N_c = N_m - N_w."""
    s.wheel_cmd[:] = wheel
    s.dipole_cmd[:] = dipole
    s.torque_model[:] = np.cross(dipole, field_b) - wheel
    s.h_prev[:] = h_w
    s.misc[0] = 1.0


@njit
def fsw_step(s, fp, sample, ref, out):
    """One sample through the flight software; `ref` is the on-board environment row."""
    field_b, h_w = _estimate(s, fp, sample, ref, out)
    a_io = ref[env.A_IO].reshape(3, 3)
    q_hat = s.x[3:7]
    w_hat = s.x[0:3]
    if int(s.misc[1]) == NADIR_MODE:
        q_c = np.array([0.0, 0.0, 0.0, 1.0])
        w_ref = orbit_rate_in_body(q_hat, ref[env.OMEGA_O])
    else:
        q_c = sun_pointing_command(mv(a_io, ref[env.SUN]), fp.panel_normal)
        w_ref = np.zeros(3)
    torque_cmd, _ = quaternion_feedback(q_hat, w_hat, h_w, q_c, w_ref, fp.inertia,
                                        fp.natural_freq, fp.damping)
    wheel = limit_wheel_torque(torque_cmd, h_w, fp.step_s, fp.max_torque_nm, fp.max_momentum_nms)
    dipole = np.zeros(3)
    if s.misc[2] >= fp.dump_delay_s:
        dipole = limit_dipole(momentum_dumping_dipole(h_w, np.zeros(3), field_b, fp.dump_gain),
                              fp.max_dipole_am2)
    _command(s, wheel, dipole, field_b, h_w)


@njit
def fsw_replay_step(s, fp, sample, ref, out, wheel, dipole):
    """One buffered sample again, with the commands that were actually applied after it the
    first time (an EKF reset re-estimates the past; it cannot re-command it)."""
    field_b, h_w = _estimate(s, fp, sample, ref, out)
    _command(s, wheel, dipole, field_b, h_w)


def new_ring(n: int) -> FswState:
    """n saved flight-software states (the EKF-reset buffer), as FswState of stacked arrays."""
    return FswState(x=np.zeros((n, 7)), p=np.zeros((n, 7, 7)), wheel_cmd=np.zeros((n, 3)),
                    dipole_cmd=np.zeros((n, 3)), torque_model=np.zeros((n, 3)),
                    h_prev=np.zeros((n, 3)), excluded=np.zeros((n, N_SENSORS), dtype=np.bool_),
                    misc=np.zeros((n, 4)))


@njit
def save_state(s, ring, i):
    ring.x[i] = s.x
    ring.p[i] = s.p
    ring.wheel_cmd[i] = s.wheel_cmd
    ring.dipole_cmd[i] = s.dipole_cmd
    ring.torque_model[i] = s.torque_model
    ring.h_prev[i] = s.h_prev
    ring.excluded[i] = s.excluded
    ring.misc[i] = s.misc


@njit
def load_state(ring, i, s):
    """State i of the ring into `s`, all but the exclusions, which stay as they are now."""
    s.x[:] = ring.x[i]
    s.p[:] = ring.p[i]
    s.wheel_cmd[:] = ring.wheel_cmd[i]
    s.dipole_cmd[:] = ring.dipole_cmd[i]
    s.torque_model[:] = ring.torque_model[i]
    s.h_prev[:] = ring.h_prev[i]
    s.misc[:] = ring.misc[i]


@njit
def buffered_step(s, fp, sample, ref, out, ring, samples, applied, slot):
    """fsw_step, keeping in slot `slot` of the reset buffer the state before it, the sample
    and the commands it issued (which are what gets applied)."""
    save_state(s, ring, slot)
    fsw_step(s, fp, sample, ref, out)
    samples[slot] = sample
    applied[slot, 0:3] = s.wheel_cmd
    applied[slot, 3:6] = s.dipole_cmd


class FswContextType(StructType):
    """What a live flight software's kernels take on every call: its state, parameters, step
    output and reset buffer, all changed in place, never replaced."""


FswContext = struct(FswContextType, ("s", "fp", "out", "ring", "samples", "applied"))


@njit
def fsw_context(s, fp, out, ring, samples, applied):
    """An FswContext, built in a cached kernel (see plant.plant_context)."""
    return FswContext(s, fp, out, ring, samples, applied)


@njit
def context_step(c, sample, ref):
    """fsw_step on the arrays of context `c`."""
    fsw_step(c.s, c.fp, sample, ref, c.out)


@njit
def context_buffered_step(c, sample, ref, slot):
    """buffered_step on the arrays of context `c`."""
    buffered_step(c.s, c.fp, sample, ref, c.out, c.ring, c.samples, c.applied, slot)
