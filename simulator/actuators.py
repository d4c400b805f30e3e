"""Actuators (thesis 3.3): three RW3-0.06 reaction wheels and three magnetorquers, one of each
along every body axis.
"""

from __future__ import annotations

import numpy as np

from ._jit import njit


@njit
def limit_wheel_torque(torque_cmd, h_w, step_s, max_torque_nm, max_momentum_nms):
    """Torque the wheel motors can apply over the next step: each axis clipped to the motor's
    torque limit and to what keeps the wheel momentum within its peak (the wheel saturates)."""
    out = np.empty(3)
    for i in range(3):
        tau = min(max(torque_cmd[i], -max_torque_nm), max_torque_nm)
        upper = (max_momentum_nms - h_w[i]) / step_s
        lower = (-max_momentum_nms - h_w[i]) / step_s
        out[i] = min(max(tau, min(lower, 0.0)), max(upper, 0.0))
    return out


@njit
def limit_dipole(dipole_cmd, max_dipole_am2):
    """Magnetorquer dipole scaled down as a whole so no axis exceeds its limit, keeping the
    direction (and so the torque direction) the controller asked for."""
    largest = np.max(np.abs(dipole_cmd))
    if largest <= max_dipole_am2:
        return dipole_cmd.copy()
    return dipole_cmd * (max_dipole_am2 / largest)
