"""Generic sensor faults, for the thesis's "general versus practical" comparison: applied to a
sensor's reading after its physics (and any practical anomaly) and its nominal noise.

Kinds, each with the parameter it takes:
    bias     rotate the reading by bias_deg about a fixed body axis
    drift    rotate it by drift_deg_per_s * (time since the fault began, counting the step the
             reading is taken in, so the first faulty reading already carries one step's drift)
    noise    redraw the angular noise with sigma * noise_factor (the same normal draw, scaled)
    stuck    repeat the last reading from before the fault began (valid flag included)
    dropout  no valid reading
A fault is active, and changes the reading, on the steps of its window where the sensor has a
reading to change: a valid one (stuck: a valid one now or a valid frozen one).
"""

from __future__ import annotations

import numpy as np

from ._jit import njit
from .sensors import angular_noise

BIAS, DRIFT, NOISE, STUCK, DROPOUT = range(5)
KINDS = {"bias": BIAS, "drift": DRIFT, "noise": NOISE, "stuck": STUCK, "dropout": DROPOUT}
# fault table columns
F_SENSOR, F_KIND, F_START, F_END, F_PARAM = range(5)
FAULT_COLUMNS = 5


@njit
def rotate(v, axis, angle):
    """Rodrigues rotation of v by `angle` about the unit `axis`."""
    c, s = np.cos(angle), np.sin(angle)
    return v * c + np.cross(axis, v) * s + axis * (axis[0] * v[0] + axis[1] * v[1] + axis[2] * v[2]) * (1.0 - c)


@njit
def apply_faults(sensor, vec, valid, true_vec, noise3, sigma, faults, axes, k, step_s, frozen,
                 active):
    """Apply every fault of `sensor` in window at step k, in table order. `frozen` (4,) holds the
    sensor's last output before a stuck fault (vector and valid flag) and is refreshed here
    while no stuck fault holds it; `active[j]` is set for each fault j that acted."""
    held = False
    for j in range(faults.shape[0]):
        if int(faults[j, F_SENSOR]) != sensor:
            continue
        start, end = faults[j, F_START], faults[j, F_END]
        if k < start or k >= end:
            continue
        kind = int(faults[j, F_KIND])
        if kind == STUCK:
            if valid or frozen[3] != 0.0:
                vec = frozen[0:3].copy()
                valid = frozen[3] != 0.0
                active[j] = True
            held = True
            continue
        if not valid:
            continue
        active[j] = True
        if kind == BIAS:
            vec = rotate(vec, axes[j], faults[j, F_PARAM])
        elif kind == DRIFT:
            vec = rotate(vec, axes[j], faults[j, F_PARAM] * (k - start + 1) * step_s)
        elif kind == NOISE:
            magnitude = np.sqrt(true_vec[0] ** 2 + true_vec[1] ** 2 + true_vec[2] ** 2)
            vec = magnitude * angular_noise(true_vec / magnitude, sigma * faults[j, F_PARAM], noise3)
        elif kind == DROPOUT:
            vec = np.zeros(3)
            valid = False
    if not held:
        frozen[0:3] = vec
        frozen[3] = 1.0 if valid else 0.0
    return vec, valid
