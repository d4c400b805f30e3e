"""The thesis CubeSat (Tables 3.1-3.2, section 3.3; docs/model.md): geometry, mass properties,
sensor and actuator parameters, in SI units, converted once here.

Figure 3.3 (the satellite drawing) did not survive in thesis.txt, so the layout below is this
project's reading of Tables 3.1-3.2, stated once:

* Body axes: +z_B is the payload face; in eclipse the controller aligns the body with the
  orbit frame, so +z_B points to nadir. The centre of mass is the body's geometric centre.
* The sun sensor sits at (0.15, 0, 0.2) m on the +x face with its boresight along +x_B.
* Two deployable solar panels (0.3 x 0.3 x 0.002 m) are hinged on the +-y edges of the +x face
  (x = 0.15 m, y = +-0.15 m, centred on z = `panel_centre_z_m` = 0.075 m, so they span
  z = -0.075..0.225 m and cover the height of the sun sensor's aperture, which sits on the
  face's top edge at z = 0.2 m, Table 3.2) and are canted forward by `panel_cant_deg` (44 deg)
  from the face plane into a V that opens towards +x, cells facing inwards and forwards. Their
  mean normal, +x_B, is the "main solar panel" direction u_sp that sun-pointing aligns with
  the sun (eq 4.40-4.41). Thesis 5.1 has the panels' hinge corners C, D in the sensor's plane
  (C' = C, D' = D), which is this layout; the cant is ours. A panel canted by c mirrors a sun
  that is a across the hinge from the boresight back onto the +x face when 2c + a > 90 deg:
  at c above 45 deg that includes the sun on the boresight, so the reflection would strike in
  the sun-pointing attitude itself (at 60 deg on 98 % of sunlit steps); at 44 deg it needs the
  sun a few degrees off the boresight towards a panel, which the slew to the sun after each
  eclipse exit gives for a minute or so, and any loss of pointing gives at once. The reflection
  then strikes on 0.3-1.4 % of sunlit steps at nominal pointing, depending on the season
  (docs/scenarios.md), "does not occur frequently" as thesis 6.1.1 says, and runs away as soon
  as the estimate it corrupts turns the satellite. At 30 deg it would need the sun 30-60 deg
  off the boresight and never strikes in nominal flight.
* The IR horizon sensor sits at (0.15, 0, -0.2) m with its boresight along +z_B (nadir).
* The reaction wheels are along the body axes; their positions (needed only for the static
  imbalance lever arm, eq 4.23) are not given in the thesis and are set near the body centre.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

GRAM_CM_TO_KG_M = 1e-5  # docs/model.md, C16: 1 g cm = 1e-3 kg * 1e-2 m
GRAM_CM2_TO_KG_M2 = 1e-7  # 1 g cm^2 = 1e-3 kg * 1e-4 m^2

SENSORS = ("magnetometer", "horizon_sensor", "sun_sensor", "star_tracker")
"""Sensor indices used across the kernels and records, in the thesis's update order."""
MAGNETOMETER, HORIZON_SENSOR, SUN_SENSOR, STAR_TRACKER = range(4)


class PlantParams(NamedTuple):
    """Arrays and scalars the plant kernels read (a NamedTuple so numba can take it)."""

    inertia: np.ndarray
    inertia_inv: np.ndarray
    wheel_inertia_kg_m2: float
    wheel_max_torque_nm: float
    wheel_max_momentum_nms: float
    wheel_position_m: np.ndarray  # (3, 3), row i: wheel along body axis i
    static_imbalance_kg_m: float
    dynamic_imbalance_kg_m2: float
    face_area_m2: np.ndarray  # (F,)
    face_normal: np.ndarray  # (F, 3) outward unit normals
    face_centre_m: np.ndarray  # (F, 3) centre of pressure from the centre of mass
    sigma_n: float
    sigma_t: float
    exit_speed_ratio: float
    gravity_gradient_scale: float
    aero_scale: float
    imbalance_scale: float


@dataclass
class Spacecraft:
    """Physical parameters; every field may be overridden by a scenario's [satellite] table."""

    body_size_m: tuple[float, float, float] = (0.3, 0.3, 0.4)
    inertia_kg_m2: tuple[float, float, float] = (0.4, 0.45, 0.3)
    panel_size_m: tuple[float, float] = (0.3, 0.3)
    panel_cant_deg: float = 44.0
    panel_centre_z_m: float = 0.075
    sun_sensor_position_m: tuple[float, float, float] = (0.15, 0.0, 0.2)
    sun_sensor_boresight: tuple[float, float, float] = (1.0, 0.0, 0.0)
    sun_sensor_aperture_m: tuple[float, float] = (0.028, 0.023)
    sun_sensor_fov_deg: float = 180.0
    magnetometer_position_m: tuple[float, float, float] = (0.1, 0.1, 0.13)
    horizon_sensor_position_m: tuple[float, float, float] = (0.15, 0.0, -0.2)
    horizon_sensor_boresight: tuple[float, float, float] = (0.0, 0.0, 1.0)
    horizon_sensor_fov_deg: float = 180.0
    horizon_limb_points: int = 180
    horizon_min_points: int = 10
    # Table 3.2, read as 1-sigma angular error in degrees of each unit vector (docs/model.md, C17).
    magnetometer_sigma_deg: float = 0.75
    horizon_sensor_sigma_deg: float = 0.14
    sun_sensor_sigma_deg: float = 0.055
    star_tracker_enabled: bool = False
    star_tracker_sigma_deg: float = 0.01
    # Section 3.3: RW3-0.06 and the medium CubeTorquer.
    wheel_inertia_kg_m2: float = 88.1e-6
    wheel_max_torque_nm: float = 0.020
    wheel_max_momentum_nms: float = 0.18
    static_imbalance_g_cm: float = 0.0208
    dynamic_imbalance_g_cm2: float = 0.0208
    wheel_position_m: tuple = ((0.05, 0.0, -0.1), (0.0, 0.05, -0.1), (0.0, 0.0, -0.05))
    magnetorquer_max_dipole_am2: float = 0.66
    # Eq 4.19 coefficients as the thesis gives them.
    sigma_n: float = 0.8
    sigma_t: float = 0.8
    exit_speed_ratio: float = 0.8
    disturbances: dict = field(
        default_factory=lambda: {"gravity_gradient": True, "aero": True, "wheel_imbalance": True}
    )

    @property
    def inertia(self) -> np.ndarray:
        return np.diag(np.asarray(self.inertia_kg_m2, dtype=float))

    @property
    def main_panel_normal(self) -> np.ndarray:
        return np.array([1.0, 0.0, 0.0])

    def panels(self) -> list[dict]:
        """Each panel's hinge midpoint, outward span direction, cell-side normal and corners."""
        cant = np.deg2rad(self.panel_cant_deg)
        half_x, half_y, _ = (s / 2 for s in self.body_size_m)
        span, height = self.panel_size_m
        out = []
        for side in (1.0, -1.0):
            hinge = np.array([half_x, side * half_y, self.panel_centre_z_m])
            along = np.array([np.sin(cant), side * np.cos(cant), 0.0])
            normal = np.array([np.cos(cant), -side * np.sin(cant), 0.0])
            up = np.array([0.0, 0.0, height / 2])
            tip = hinge + span * along
            out.append(
                {
                    "hinge_m": hinge,
                    "along": along,
                    "normal": normal,
                    "centre_m": hinge + 0.5 * span * along,
                    "area_m2": span * height,
                    "corners_m": np.array([tip + up, tip - up, hinge - up, hinge + up]),
                }
            )
        return out

    def faces(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Aerodynamic surfaces (eq 4.19): six body faces and both sides of each panel."""
        sx, sy, sz = self.body_size_m
        areas, normals, centres = [], [], []
        for axis, (a, b) in enumerate(((sy, sz), (sx, sz), (sx, sy))):
            for sign in (1.0, -1.0):
                n = np.zeros(3)
                n[axis] = sign
                areas.append(a * b)
                normals.append(n)
                centres.append(n * self.body_size_m[axis] / 2)
        for panel in self.panels():
            for sign in (1.0, -1.0):
                areas.append(panel["area_m2"])
                normals.append(sign * panel["normal"])
                centres.append(panel["centre_m"])
        return np.array(areas), np.array(normals), np.array(centres)

    def plant_params(self) -> PlantParams:
        area, normal, centre = self.faces()
        on = self.disturbances
        return PlantParams(
            inertia=self.inertia,
            inertia_inv=np.linalg.inv(self.inertia),
            wheel_inertia_kg_m2=float(self.wheel_inertia_kg_m2),
            wheel_max_torque_nm=float(self.wheel_max_torque_nm),
            wheel_max_momentum_nms=float(self.wheel_max_momentum_nms),
            wheel_position_m=np.asarray(self.wheel_position_m, dtype=float),
            static_imbalance_kg_m=self.static_imbalance_g_cm * GRAM_CM_TO_KG_M,
            dynamic_imbalance_kg_m2=self.dynamic_imbalance_g_cm2 * GRAM_CM2_TO_KG_M2,
            face_area_m2=area,
            face_normal=normal,
            face_centre_m=centre,
            sigma_n=float(self.sigma_n),
            sigma_t=float(self.sigma_t),
            exit_speed_ratio=float(self.exit_speed_ratio),
            gravity_gradient_scale=1.0 if on.get("gravity_gradient", True) else 0.0,
            aero_scale=1.0 if on.get("aero", True) else 0.0,
            imbalance_scale=1.0 if on.get("wheel_imbalance", True) else 0.0,
        )

    def sensor_sigma_rad(self) -> np.ndarray:
        return np.deg2rad(
            [
                self.magnetometer_sigma_deg,
                self.horizon_sensor_sigma_deg,
                self.sun_sensor_sigma_deg,
                self.star_tracker_sigma_deg,
            ]
        )
