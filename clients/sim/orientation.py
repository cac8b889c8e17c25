"""How a simulated phone lies: its heading, the tilt of its surface, its mount, its compass.

Frames (all right-handed, z up):

- the building frame: x along the building's x axis (azimuth A = ``axes_azimuth_deg``,
  clockwise from north, CONTRACT §2; 0 where the building does not say), y 90 degrees
  counter-clockwise from x seen from above (azimuth A - 90), z up;
- the surface frame: the patch of floor (and the desk or table on it) the phone lies on,
  tilted from level by ``tilt_deg`` about a horizontal axis at ``tilt_axis_deg``
  (counter-clockwise from building x), then turned about its normal so that its x axis is the
  phone's;
- the phone frame (the accelerometer's axes, CONTRACT §1): the surface frame for a phone lying
  flat; for a phone standing in a holder, turned about its x axis so that the top of the phone
  (its y axis) points up, the holder leaning it back by ``UPRIGHT_LEAN_DEG``.

The phone's x axis points at azimuth H (``heading_deg``, the truth), which makes its yaw in the
building frame A - H (counter-clockwise). Friction acts in the surface plane: the base's specific
force s = a + (0, 0, g) splits into its in-plane part (the forcing the friction model sees, which
on a tilted surface includes the slope's pull g sin(tilt)) and its normal part (the normal force
per unit mass); the phone reads, in its own frame, the friction per unit mass in the plane plus
the normal force (see :mod:`clients.sim.friction`).

A compass indoors is tens of degrees off, more in a steel frame: the reported heading is the true
one plus a Student-t error (``COMPASS_T_DOF`` degrees of freedom: mostly moderate, now and then
far off) of scale ``COMPASS_SCALE_DEG`` (``COMPASS_SCALE_STEEL_DEG`` in a steel structure).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.units import STANDARD_GRAVITY_M_S2

ORIENTATIONS = ("aligned", "random")
"""``aligned``: every phone flat and level, its x axis along the building's x (contract v1);
``random``: a uniform heading and a random tilt per phone."""

MOUNTS = ("flat", "upright")
"""A phone lying flat on its surface, or standing in a holder on it."""

DEFAULT_MAX_TILT_DEG = 4.0
"""Largest surface tilt drawn, degrees (desks and floors are seldom level to better than this)."""

UPRIGHT_LEAN_DEG = 15.0
"""How far a holder leans an upright phone back from vertical, degrees."""

COMPASS_SCALE_DEG = 15.0
"""Scale of the compass error indoors, degrees (median |error| about 11 degrees)."""

COMPASS_SCALE_STEEL_DEG = 25.0
"""Scale of the compass error in a steel structure, degrees (its frame bends the field)."""

COMPASS_T_DOF = 3
"""Degrees of freedom of the Student-t compass error: a heavy tail of far-off readings."""


def rotation_z(angle_rad: float) -> np.ndarray:
    """Rotation by ``angle_rad`` counter-clockwise about z (3 x 3)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_about(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rotation by ``angle_rad`` about a unit ``axis`` (Rodrigues' formula, 3 x 3)."""
    x, y, z = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(angle_rad) * k + (1.0 - math.cos(angle_rad)) * (k @ k)


@dataclass(frozen=True)
class PhonePose:
    """One phone's true orientation (the module docstring's frames and angles).

    ``surface_to_building`` maps surface-frame vectors to the building frame and
    ``phone_to_building`` phone-frame vectors (v_building = R v_phone).
    """

    heading_deg: float
    yaw_deg: float
    tilt_deg: float
    tilt_axis_deg: float
    mount: str
    surface_to_building: np.ndarray
    phone_to_building: np.ndarray

    def surface_forcing(self, specific_force_m_s2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Split the base's specific force (n, 3), building frame, into the surface frame's
        in-plane part (n, 2) and normal part (n,), m/s^2."""
        local = np.asarray(specific_force_m_s2) @ self.surface_to_building
        return local[:, :2], local[:, 2]

    def phone_reading(self, friction_m_s2: np.ndarray, normal_m_s2: np.ndarray) -> np.ndarray:
        """The phone-frame specific force (n, 3) of a block on the surface: in-plane friction
        per unit mass (n, 2) plus the normal force per unit mass (n,), surface frame."""
        local = np.column_stack([friction_m_s2, normal_m_s2])
        mount = self.surface_to_building.T @ self.phone_to_building  # phone -> surface
        return local @ mount

    def to_dict(self) -> dict[str, object]:
        """JSON-ready truth."""
        return {
            "heading_deg": self.heading_deg,
            "yaw_in_building_deg": self.yaw_deg,
            "tilt_deg": self.tilt_deg,
            "tilt_axis_deg": self.tilt_axis_deg,
            "mount": self.mount,
            "phone_to_building": self.phone_to_building.tolist(),
        }


def pose(
    heading_deg: float,
    axes_azimuth_deg: float,
    *,
    tilt_deg: float = 0.0,
    tilt_axis_deg: float = 0.0,
    mount: str = "flat",
) -> PhonePose:
    """The pose of a phone whose x axis points at azimuth ``heading_deg`` (degrees)."""
    if mount not in MOUNTS:
        raise ValueError(f"unknown mount {mount!r}; known: {list(MOUNTS)}")
    yaw_deg = (axes_azimuth_deg - heading_deg) % 360.0
    axis_rad = math.radians(tilt_axis_deg)
    tilt = rotation_about(np.array([math.cos(axis_rad), math.sin(axis_rad), 0.0]),
                          math.radians(tilt_deg))  # fmt: skip
    surface = tilt @ rotation_z(math.radians(yaw_deg))
    if mount == "upright":
        phone = surface @ rotation_about(np.array([1.0, 0.0, 0.0]),
                                         math.radians(90.0 - UPRIGHT_LEAN_DEG))  # fmt: skip
    else:
        phone = surface
    return PhonePose(
        heading_deg=float(heading_deg % 360.0),
        yaw_deg=float(yaw_deg),
        tilt_deg=float(tilt_deg),
        tilt_axis_deg=float(tilt_axis_deg % 360.0),
        mount=mount,
        surface_to_building=surface,
        phone_to_building=phone,
    )


def draw_pose(
    rng: np.random.Generator,
    axes_azimuth_deg: float,
    *,
    orientation: str,
    mount: str = "flat",
    max_tilt_deg: float = DEFAULT_MAX_TILT_DEG,
) -> PhonePose:
    """A phone's pose: ``aligned`` (level, x along the building's x) or ``random`` (heading
    uniform in [0, 360), tilt uniform in [0, max_tilt_deg] about a uniform axis)."""
    if orientation not in ORIENTATIONS:
        raise ValueError(f"unknown orientation {orientation!r}; known: {list(ORIENTATIONS)}")
    if not (math.isfinite(max_tilt_deg) and 0.0 <= max_tilt_deg <= 30.0):
        raise ValueError(f"max_tilt_deg must be in [0, 30] degrees, got {max_tilt_deg!r}.")
    if orientation == "aligned":
        return pose(axes_azimuth_deg, axes_azimuth_deg, mount=mount)
    heading, tilt, axis = (
        rng.uniform(0.0, 360.0),
        rng.uniform(0.0, max_tilt_deg),
        rng.uniform(0.0, 360.0),
    )
    return pose(heading, axes_azimuth_deg, tilt_deg=tilt, tilt_axis_deg=axis, mount=mount)


def compass_heading_deg(
    true_heading_deg: float, rng: np.random.Generator, structure_type: str
) -> float:
    """What the phone's compass reports: the true heading plus a heavy-tailed error, mod 360."""
    scale = COMPASS_SCALE_STEEL_DEG if "steel" in structure_type else COMPASS_SCALE_DEG
    error = scale * float(rng.standard_t(COMPASS_T_DOF))
    return round((true_heading_deg + error) % 360.0, 1)


def level_specific_force(acc_m_s2: np.ndarray) -> np.ndarray:
    """(n, 3) specific force of a horizontally moving base, building frame: (a_x, a_y, g)."""
    acc = np.asarray(acc_m_s2)
    return np.column_stack([acc[:, 0], acc[:, 1], np.full(acc.shape[0], STANDARD_GRAVITY_M_S2)])
