"""Solar-panel reflection onto the sun sensor (thesis 5.1; eq 5.2 as docs/model.md, C12).

Each panel is a perfect mirror plane (the thesis's assumption, giving the worst case). Sunlight
falling on a panel's cell side leaves it along d = -s' with s' = s - 2 (s . n) n, the mirror
image of the sun direction s in the panel plane. The reflected beam is the panel's outline
swept along d; it reaches the sun sensor when that outline, projected along d onto the
aperture plane, overlaps the aperture rectangle and d comes onto the aperture's front face.
The thesis tests two reflected corners against the aperture's corners with line equations;
this is the same question answered exactly with a separating-axis test between the projected
panel (a parallelogram) and the aperture. When it happens the sensor reports s' instead of
the sun (the thesis's worst case; intensity is ignored).
"""

from __future__ import annotations

import numpy as np

from ._jit import njit
from .linalg import dot


@njit
def _overlap(poly, half_u, half_v):
    """Do the convex quadrilateral `poly` (4, 2) and the rectangle |u| <= half_u, |v| <= half_v
    intersect? Separating-axis theorem over both shapes' edge normals."""
    if poly[:, 0].max() < -half_u or poly[:, 0].min() > half_u:
        return False
    if poly[:, 1].max() < -half_v or poly[:, 1].min() > half_v:
        return False
    corners = np.array([[half_u, half_v], [half_u, -half_v], [-half_u, half_v], [-half_u, -half_v]])
    for i in range(4):
        ex = poly[(i + 1) % 4, 0] - poly[i, 0]
        ey = poly[(i + 1) % 4, 1] - poly[i, 1]
        nx, ny = -ey, ex
        if nx == 0.0 and ny == 0.0:
            continue
        p = poly[:, 0] * nx + poly[:, 1] * ny
        c = corners[:, 0] * nx + corners[:, 1] * ny
        if p.max() < c.min() or p.min() > c.max():
            return False
    return True


@njit
def panel_reflection(sun_b, corners, normal, centre, axis_u, axis_v, half_u, half_v,
                     aperture_normal):
    """(reaches the aperture, apparent sun direction s') for one panel, body axes."""
    cos_i = dot(sun_b, normal)
    if cos_i <= 0.0:
        return False, sun_b
    apparent = sun_b - 2.0 * cos_i * normal
    d = -apparent
    denom = dot(d, aperture_normal)
    if denom >= 0.0:
        return False, apparent
    poly = np.empty((4, 2))
    for j in range(4):
        offset = centre - corners[j]
        t = dot(offset, aperture_normal) / denom
        if t < -1e-12:
            return False, apparent
        q = corners[j] + t * d - centre
        poly[j, 0] = dot(q, axis_u)
        poly[j, 1] = dot(q, axis_v)
    return _overlap(poly, half_u, half_v), apparent
