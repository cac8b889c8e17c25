"""The floor plan and an eccentric building's floor rotation (torsion), for 2-D scenarios.

Each floor is a rigid rectangular plate of ``size_m`` = (Lx, Ly) along the building's x and y
axes, its centre of mass (CM) at the plan's centre, which is the origin of ``position_m`` on the
floor (CONTRACT §1; the building frame's x, y axes, metres). The story's centre of rigidity (CR)
sits at ``eccentricity_m`` = (ex, ey) from the CM on every story.

Torsion is a LINEAR, ONE-WAY model beside the two nonlinear translational shear buildings
(:mod:`clients.sim.building`, one per axis):

- the story restoring forces V_x, V_y of the x and y frames act at the CR, so floor j takes the
  torque tau_j = ex F_y,j - ey F_x,j about its CM, with F_j = V_{j+1} - V_j the net restoring
  force on floor j from the story below (j) and above (j+1);
- the floors' rotations theta obey J theta'' + C_theta theta' + K_theta theta = tau, a shear chain
  with polar mass moment J_j = m_j (Lx^2 + Ly^2) / 12 (a uniform plate) and story torsional
  stiffness K_theta,k = k_x,k (Ly/2)^2 + k_y,k (Lx/2)^2 (each frame's elastic stiffness split
  between two frames on opposite edges of the plan), modal damping at the building's ratio.

The rotation does not feed back into the translations (the cross stiffness k e theta is left
out), which holds for an eccentricity of a small fraction of the plan; yielding changes the
story shears that drive the torsion but not K_theta. A phone at ``p`` on a rigid floor moves as
u + theta x (p - CM): its acceleration gains theta'' (-p_y, p_x) (the centripetal term
theta'^2 p is some 1e-6 of it and is left out).

Building keys (``building.json``, optional, beside CONTRACT §2's):

- ``plan_size_m``: [Lx, Ly] in m; default a square of the floor area that the mean floor mass
  gives at ``FLOOR_MASS_PER_AREA_KG_M2`` (500 t -> about 30 m x 30 m).
- ``eccentricity_m``: [ex, ey] in m, or one number (ex, with ey = 0); default [0, 0]: no torsion.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy import linalg, signal

from clients.sim.building import ShearBuilding

FLOOR_MASS_PER_AREA_KG_M2 = 550.0
"""Seismic mass per floor area of a steel office floor, kg/m^2 (sets the default plan)."""


@dataclass(frozen=True)
class FloorPlan:
    """Rigid floor plan: its size (Lx, Ly) and the CR's offset from the CM (ex, ey), m."""

    size_m: tuple[float, float]
    eccentricity_m: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        lx, ly = self.size_m
        if not all(math.isfinite(v) and v > 0.0 for v in (lx, ly)):
            raise ValueError(f"plan_size_m must be two positive lengths, got {self.size_m!r}.")
        ex, ey = self.eccentricity_m
        if not (math.isfinite(ex) and math.isfinite(ey)) or abs(ex) > lx / 2 or abs(ey) > ly / 2:
            raise ValueError(
                f"eccentricity_m {self.eccentricity_m!r} must lie inside the plan {self.size_m!r} "
                "(|ex| <= Lx/2, |ey| <= Ly/2)."
            )

    @property
    def eccentric(self) -> bool:
        """True where the floors rotate (a non-zero eccentricity)."""
        return self.eccentricity_m != (0.0, 0.0)

    def random_position_m(self, rng: np.random.Generator) -> tuple[float, float]:
        """A position drawn uniformly over the plan, m from the CM."""
        lx, ly = self.size_m
        return (float(rng.uniform(-lx / 2, lx / 2)), float(rng.uniform(-ly / 2, ly / 2)))

    def corners_m(self) -> np.ndarray:
        """The plan's four corners, (4, 2), m from the CM."""
        lx, ly = self.size_m
        return np.array([[sx * lx / 2, sy * ly / 2] for sx in (-1, 1) for sy in (-1, 1)])


def _pair(value: object, key: str) -> tuple[float, float]:
    items = [value, 0.0] if isinstance(value, int | float) else value
    if (
        not isinstance(items, list | tuple)
        or len(items) != 2
        or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in items)
    ):
        raise ValueError(f"'{key}' must be [x, y] in m (or one number), got {value!r}.")
    return (float(items[0]), float(items[1]))


def plan_from_json(doc: Mapping[str, object], building: ShearBuilding) -> FloorPlan:
    """The floor plan of a building document (keys in the module docstring)."""
    if doc.get("plan_size_m") is None:
        side = math.sqrt(float(np.mean(building.floor_mass_kg)) / FLOOR_MASS_PER_AREA_KG_M2)
        size = (side, side)
    else:
        size = _pair(doc["plan_size_m"], "plan_size_m")
        if isinstance(doc["plan_size_m"], int | float):
            size = (size[0], size[0])
    ecc = (
        (0.0, 0.0)
        if doc.get("eccentricity_m") is None
        else _pair(doc["eccentricity_m"], "eccentricity_m")
    )
    return FloorPlan(size_m=size, eccentricity_m=ecc)


@dataclass(frozen=True)
class TorsionResponse:
    """Floor rotations about the CM (z up, counter-clockwise positive), floors 0..N.

    ``rotation_rad`` and ``rotation_acc_rad_s2`` are (n, N+1); column 0 (the ground) is zero.
    ``periods_s`` are the torsional modal periods, longest first.
    """

    rotation_rad: np.ndarray
    rotation_acc_rad_s2: np.ndarray
    periods_s: np.ndarray


def _chain_stiffness(story_k: np.ndarray) -> np.ndarray:
    """Stiffness matrix of a fixed-base shear chain (floors 1..N) from its story stiffnesses."""
    n = story_k.size
    k = np.zeros((n, n))
    for s in range(n):  # story s+1 joins floor s (row s-1) and floor s+1 (row s)
        k[s, s] += story_k[s]
        if s > 0:
            k[s - 1, s - 1] += story_k[s]
            k[s - 1, s] -= story_k[s]
            k[s, s - 1] -= story_k[s]
    return k


def simulate_torsion(
    plan: FloorPlan,
    frame_x: ShearBuilding,
    frame_y: ShearBuilding,
    story_shear_x_n: np.ndarray,
    story_shear_y_n: np.ndarray,
    fs: float,
) -> TorsionResponse:
    """Floor rotations driven by the eccentric story shears (module docstring's model).

    ``story_shear_*_n`` are the two frames' story restoring forces, (n, N), N (positive with a
    positive drift, as :class:`clients.sim.building.BuildingResponse` gives them), sampled at
    ``fs`` Hz. Each torsional mode is integrated exactly for torques linear between samples
    (first-order hold).
    """
    lx, ly = plan.size_m
    ex, ey = plan.eccentricity_m
    mass = np.asarray(frame_x.floor_mass_kg)
    inertia = mass * (lx**2 + ly**2) / 12.0
    k_theta = (
        np.asarray(frame_x.story_stiffness_n_m) * (ly / 2) ** 2
        + np.asarray(frame_y.story_stiffness_n_m) * (lx / 2) ** 2
    )
    vx, vy = np.asarray(story_shear_x_n), np.asarray(story_shear_y_n)
    n, n_st = vx.shape
    above = np.zeros((n, 1))
    fx = np.hstack([vx[:, 1:], above]) - vx  # net restoring force on floors 1..N
    fy = np.hstack([vy[:, 1:], above]) - vy
    torque = ex * fy - ey * fx

    eigenvalues, modes = linalg.eigh(_chain_stiffness(k_theta), np.diag(inertia))
    omega = np.sqrt(eigenvalues)  # modes are mass-normalised: modes.T J modes = I
    zeta = frame_x.damping_ratio
    modal_force = torque @ modes
    q = np.empty((n, n_st))
    q_acc = np.empty((n, n_st))
    for m in range(n_st):
        w = omega[m]
        a = np.array([[0.0, 1.0], [-(w**2), -2.0 * zeta * w]])
        b = np.array([[0.0], [1.0]])
        c = np.array([[1.0, 0.0], [-(w**2), -2.0 * zeta * w]])
        d = np.array([[0.0], [1.0]])
        ad, bd, cd, dd, _ = signal.cont2discrete((a, b, c, d), 1.0 / fs, method="foh")
        for row, out in ((0, q), (1, q_acc)):
            num, den = signal.ss2tf(ad, bd, cd[row : row + 1], dd[row : row + 1])
            out[:, m] = signal.lfilter(num[0], den, modal_force[:, m])
    rotation = np.zeros((n, n_st + 1))
    rotation_acc = np.zeros((n, n_st + 1))
    rotation[:, 1:] = q @ modes.T
    rotation_acc[:, 1:] = q_acc @ modes.T
    return TorsionResponse(
        rotation_rad=rotation,
        rotation_acc_rad_s2=rotation_acc,
        periods_s=np.sort(2.0 * np.pi / omega)[::-1],
    )


def point_motion(centre: np.ndarray, rotation: np.ndarray, position_m: np.ndarray) -> np.ndarray:
    """Rigid-floor kinematics: the motion of a point at ``position_m`` (m from the CM).

    ``centre`` (n, 2) is the CM's displacement, velocity or acceleration and ``rotation`` (n,) the
    matching rotation (rad, rad/s, rad/s^2, counter-clockwise): returns centre + theta x p, (n, 2).
    """
    px, py = np.asarray(position_m, dtype=float).reshape(2)
    return centre + np.column_stack([-py * rotation, px * rotation])
