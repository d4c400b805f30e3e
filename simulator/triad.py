"""TRIAD attitude from two vector observations (Black 1964; Shuster & Oh 1981; Markley &
Crassidis, Fundamentals of Spacecraft Attitude Determination and Control, 5.2.1).

With v1, v2 measured in body axes and r1, r2 their reference directions, the triads
    t1 = v1, t2 = v1 x v2 / |v1 x v2|, t3 = t1 x t2 (and likewise s_i from r_i)
give A = [t1 t2 t3] [s1 s2 s3]^T, the matrix that takes reference to body axes (v = A r).
v1 is trusted fully and v2 only for the rotation about it, so v1 should be the more precise.
The flight software uses it to start its filter mid-pass, when the scenario's initial
estimate (for the start of the pass) no longer applies.
"""

from __future__ import annotations

import numpy as np


def _triad(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    t1 = a / np.linalg.norm(a)
    t2 = np.cross(a, b)
    t2 /= np.linalg.norm(t2)
    return np.column_stack([t1, t2, np.cross(t1, t2)])


def triad(v1_b, v2_b, r1, r2) -> np.ndarray:
    """A (reference -> body) from two non-parallel observations; ValueError if parallel."""
    v1_b, v2_b, r1, r2 = (np.asarray(v, dtype=float) for v in (v1_b, v2_b, r1, r2))
    for a, b in ((v1_b, v2_b), (r1, r2)):
        if np.linalg.norm(np.cross(a, b)) < 1e-6 * np.linalg.norm(a) * np.linalg.norm(b):
            raise ValueError("TRIAD needs two non-parallel vectors")
    return _triad(v1_b, v2_b) @ _triad(r1, r2).T
