"""Solar-panel current dipole (thesis 5.3; docs/model.md, C14-C15).

Each panel's cells are one current loop of the panel's area A (the thesis's assumption) carrying
    I = I_max (A_illuminated / A_total) cos(theta),
zero in eclipse and when the cell side faces away from the sun (theta > 90 deg). The
illuminated fraction accounts for the shadow the body casts on the panel: the panel is
sampled on a grid and each sample's ray to the sun is tested against the body box. The loop's
dipole m = A I n (n the cell-side normal) gives the plant the torque m x B (eq 5.15), and at
the magnetometer the dipole field (eq 5.16, Jackson eq 5.56)
    B = mu0 / (4 pi) (3 r_hat (r_hat . m) - m) / |r|^3,
r from the panel centre to the magnetometer, adds to the Earth's field in the reading.
"""

from __future__ import annotations

import numpy as np

from ._jit import njit
from .linalg import dot

MU0_OVER_4PI = 1e-7  # T m / A


@njit
def _ray_hits_box(origin, direction, half):
    """Does the ray origin + t direction, t > 0, cross the box |x_i| <= half_i?"""
    t_near, t_far = 0.0, np.inf
    for i in range(3):
        if abs(direction[i]) < 1e-15:
            if abs(origin[i]) > half[i]:
                return False
            continue
        t1 = (-half[i] - origin[i]) / direction[i]
        t2 = (half[i] - origin[i]) / direction[i]
        if t1 > t2:
            t1, t2 = t2, t1
        t_near = max(t_near, t1)
        t_far = min(t_far, t2)
        if t_near > t_far:
            return False
    return t_far > 1e-12


@njit
def illuminated_fraction(sun_b, grid, body_half):
    """Fraction of a panel's sample points (G, 3) that see the sun past the body."""
    lit = 0
    for g in range(grid.shape[0]):
        if not _ray_hits_box(grid[g], sun_b, body_half):
            lit += 1
    return lit / grid.shape[0]


@njit
def panel_currents(sun_b, eclipse, normals, grids, body_half, max_current_a):
    """Current [A] in each panel's loop."""
    out = np.zeros(normals.shape[0])
    if eclipse:
        return out
    for i in range(normals.shape[0]):
        cos_theta = dot(sun_b, normals[i])
        if cos_theta > 0.0:
            out[i] = max_current_a * illuminated_fraction(sun_b, grids[i], body_half) * cos_theta
    return out


@njit
def dipole_field_T(r_m, moment_am2):
    """Field [T] of a point dipole at displacement r_m from it."""
    dist = np.sqrt(dot(r_m, r_m))
    r_hat = r_m / dist
    return MU0_OVER_4PI * (3.0 * r_hat * dot(r_hat, moment_am2) - moment_am2) / dist**3
