"""IR horizon (nadir) sensor that finds the Earth's centre from limb points (thesis 5.2).

The Earth's limb, seen from the satellite, is the small circle of directions at the Earth's
angular radius rho = asin(R_E/|r|) from nadir; the sensor sees it as N discrete points (its
pixels), of which only those inside its field of view count. The thesis fits a circle to them
with the algebraic (Kasa) fit of eq 5.10-5.12, with c = r^2 - x_c^2 - y_c^2 (docs/model.md, C13).

To make that fit exact in the nominal case the points are mapped into the sensor's image
plane by the stereographic projection from the point opposite the boresight, which maps
circles on the sphere to circles in the plane (Needham, Visual Complex Analysis, 3.IV). The
circle's two points on the line through the image centre and the fitted centre are the limb
points nearest to and farthest from the boresight; nadir bisects them. The moon's limb
(the moon_in_horizon_fov anomaly) changes the point set, and so the fit. The Table 3.2 angular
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
    # filled, not array literals, which the compiled code builds through lists
    normal = np.empty((3, 3))
    normal[0, 0], normal[0, 1], normal[0, 2] = sxx, sxy, sx
    normal[1, 0], normal[1, 1], normal[1, 2] = sxy, syy, sy
    normal[2, 0], normal[2, 1], normal[2, 2] = sx, sy, float(n)
    if abs(det3(normal)) < 1e-18:
        return np.zeros(3), False
    rhs = np.empty(3)
    rhs[0], rhs[1], rhs[2] = sxz, syz, sz
    a, b, c = mv(inv3(normal), rhs)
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
def moon_overlaps_limb(moon_b, moon_radius, nadir_b, earth_radius):
    """Does the moon's disc straddle the Earth's limb? (thesis 5.2.1, moon condition 1 and 3:
    part of it inside the Earth's disc, part outside). Wholly inside, it is behind the Earth."""
    gap = np.arccos(min(max(dot(moon_b, nadir_b), -1.0), 1.0))
    return earth_radius - moon_radius < gap < earth_radius + moon_radius


@njit
def horizon_sensor(nadir_b, angular_radius, azimuths, basis, cos_half_fov, min_points,
                   sigma_rad, normal3, moon_b, moon_radius, with_moon):
    """(measured nadir unit vector, noise-free fit, valid, moon changed the point set).

    With `with_moon`, the moon's limb joins the fit when it straddles the Earth's limb (thesis
    5.2.1): Earth points inside the moon's disc are dropped (the edge there is between two warm
    bodies, not Earth and space) and moon points outside the Earth's disc and inside the field
    of view are added. The moon's point count keeps the Earth limb's angular pixel pitch
    (at least one point), the thesis's N R_moon / R_Earth."""
    points = limb_points(nadir_b, angular_radius, azimuths)
    use = mv(points, basis[2]) > cos_half_fov
    moon_used = False
    if with_moon and moon_overlaps_limb(moon_b, moon_radius, nadir_b, angular_radius):
        cos_moon = np.cos(moon_radius)
        for k in range(points.shape[0]):
            if use[k] and dot(points[k], moon_b) > cos_moon:
                use[k] = False
                moon_used = True
        count = max(1, int(np.ceil(azimuths.shape[1] * np.sin(moon_radius) / np.sin(angular_radius))))
        moon_az = np.empty((2, count))
        for k in range(count):
            moon_az[0, k] = np.cos(2.0 * np.pi * k / count)
            moon_az[1, k] = np.sin(2.0 * np.pi * k / count)
        moon_points = limb_points(moon_b, moon_radius, moon_az)
        cos_earth = np.cos(angular_radius)
        extra = np.zeros(count, dtype=np.bool_)
        for k in range(count):
            extra[k] = (dot(moon_points[k], nadir_b) < cos_earth
                        and dot(moon_points[k], basis[2]) > cos_half_fov)
        if extra.any():
            moon_used = True
            points = np.vstack((points, moon_points))
            use = np.concatenate((use, extra))
    nadir, valid = fit_nadir(points, use, basis, min_points)
    if not valid:
        return nadir, nadir, False, False
    return angular_noise(nadir, sigma_rad, normal3), nadir, True, moon_used
