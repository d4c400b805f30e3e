"""TRIAD attitude from two vector observations (Black 1964; Shuster & Oh 1981; Markley &
Crassidis, Fundamentals of Spacecraft Attitude Determination and Control, 5.2.1).

With v1, v2 measured in body axes and r1, r2 their reference directions, the triads
    t1 = v1, t2 = v1 x v2 / |v1 x v2|, t3 = t1 x t2 (and likewise s_i from r_i)
give A = [t1 t2 t3] [s1 s2 s3]^T, the matrix that takes reference to body axes (v = A r).
v1 is trusted fully and v2 only for the rotation about it, so v1 should be the more precise.
The flight software uses it to start its filter mid-pass, when the scenario's initial
estimate (for the start of the pass) no longer applies, and to start a lost filter again
(flight_software.triad_start).
"""

from __future__ import annotations

import numpy as np

from ._jit import njit
from .linalg import norm


@njit
def _frame(a, b):
    t1 = a / norm(a)
    t2 = np.cross(a, b)
    t2 = t2 / norm(t2)
    t3 = np.cross(t1, t2)
    frame = np.empty((3, 3))
    for i in range(3):
        frame[i, 0], frame[i, 1], frame[i, 2] = t1[i], t2[i], t3[i]
    return frame


@njit
def parallel(a, b) -> bool:
    """Too close to parallel for TRIAD: |a x b| < 1e-6 |a| |b|."""
    return norm(np.cross(a, b)) < 1e-6 * norm(a) * norm(b)


@njit
def triad_matrix(v1_b, v2_b, r1, r2):
    """A (reference -> body) from two observations that are not `parallel`, nor their
    references."""
    return _frame(v1_b, v2_b) @ _frame(r1, r2).T


def triad(v1_b, v2_b, r1, r2) -> np.ndarray:
    """A (reference -> body) from two non-parallel observations; ValueError if parallel."""
    v1_b, v2_b, r1, r2 = (np.asarray(v, dtype=float) for v in (v1_b, v2_b, r1, r2))
    if parallel(v1_b, v2_b) or parallel(r1, r2):
        raise ValueError("TRIAD needs two non-parallel vectors")
    return triad_matrix(v1_b, v2_b, r1, r2)
