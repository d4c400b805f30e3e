"""IR horizon (nadir) sensor that finds the Earth's centre from limb points (thesis 5.2).

The Earth's limb, seen from the satellite, is the small circle of directions at the Earth's
angular radius rho = asin(R_E/|r|) from nadir; the sensor sees it as N discrete points (its
pixels), of which only those inside its field of view count. The thesis fits a circle to them
with the algebraic (Kasa) fit of eq 5.10-5.12, with the ERRATA fix c = r^2 - x_c^2 - y_c^2.

To make that fit exact in the nominal case the points are mapped into the sensor's image
plane by the stereographic projection from the point opposite the boresight, which maps
circles on the sphere to circles in the plane (Needham, Visual Complex Analysis, 3.IV). The
circle's two points on the line through the image centre and the fitted centre are the limb
points nearest to and farthest from the boresight; nadir bisects them. Extra points (the
moon's limb, in the anomaly of the next issue) simply join the fit. The Table 3.2 angular
noise is then added to the fitted nadir.
"""

from __future__ import annotations

import numpy as np

from ._jit import njit
from .linalg import det3, dot, inv3, mv, norm
from .sensors import angular_noise


def pixel_angles(count: int) -> np.ndarray:
    """(cos, sin) of the `count` evenly spaced limb-point azimuths, shape (2, count): fixed for
    a sensor, so computed once rather than every step."""
    phi = 2.0 * np.pi * np.arange(count) / count
    return np.stack([np.cos(phi), np.sin(phi)])


@njit
def limb_points(nadir_b, angular_radius, azimuths):
    """Unit vectors on the Earth's limb at the given azimuths (see pixel_angles), body axes,
    shape (count, 3)."""
    seed = np.array([1.0, 0.0, 0.0]) if abs(nadir_b[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(nadir_b, seed)
    e1 /= norm(e1)
    e2 = np.cross(nadir_b, e1)
    count = azimuths.shape[1]
    out = np.empty((count, 3))
    c, s = np.cos(angular_radius), np.sin(angular_radius)
    for k in range(count):
        a, b = s * azimuths[0, k], s * azimuths[1, k]
        for i in range(3):
            out[k, i] = c * nadir_b[i] + a * e1[i] + b * e2[i]
    return out


@njit
def fit_nadir(points_b, use, basis, min_points):
    """(nadir unit vector, valid) from the limb points with use[k] true. `basis` rows are the
    sensor axes (s1, s2, boresight) in body axes."""
    sxx = sxy = syy = sx = sy = 0.0
    sxz = syz = sz = 0.0
    n = 0
    for k in range(points_b.shape[0]):
        if not use[k]:
            continue
        u = points_b[k]
        denom = 1.0 + dot(u, basis[2])
        x = dot(u, basis[0]) / denom
        y = dot(u, basis[1]) / denom
        z = x * x + y * y
        sxx += x * x
        sxy += x * y
        syy += y * y
        sx += x
        sy += y
        sxz += x * z
        syz += y * z
        sz += z
        n += 1
    if n < max(min_points, 3):
        return np.zeros(3), False
    normal = np.array([[sxx, sxy, sx], [sxy, syy, sy], [sx, sy, float(n)]])
    if abs(det3(normal)) < 1e-18:
        return np.zeros(3), False
    a, b, c = mv(inv3(normal), np.array([sxz, syz, sz]))
    xc, yc = 0.5 * a, 0.5 * b
    radius2 = c + xc * xc + yc * yc
    if radius2 <= 0.0:
        return np.zeros(3), False
    radius = np.sqrt(radius2)
    dist = np.sqrt(xc * xc + yc * yc)
    if dist > 1e-12:
        ux, uy = xc / dist, yc / dist
    else:
        ux, uy = 1.0, 0.0
    nadir = np.zeros(3)
    for sign in (1.0, -1.0):
        px = xc + sign * radius * ux
        py = yc + sign * radius * uy
        rho2 = px * px + py * py
        nadir += (2.0 * px * basis[0] + 2.0 * py * basis[1] + (1.0 - rho2) * basis[2]) / (1.0 + rho2)
    return nadir / norm(nadir), True


@njit
def horizon_sensor(nadir_b, angular_radius, azimuths, basis, cos_half_fov, min_points,
                   sigma_rad, normal3):
    """(measured nadir unit vector, valid) for the nominal Earth limb."""
    points = limb_points(nadir_b, angular_radius, azimuths)
    use = mv(points, basis[2]) > cos_half_fov
    nadir, valid = fit_nadir(points, use, basis, min_points)
    if not valid:
        return nadir, False
    return angular_noise(nadir, sigma_rad, normal3), True
