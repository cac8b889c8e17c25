"""Nonlinear shear-building response on OpenSees, the simulator's source of true drift.

A building of the contract (CONTRACT.md §2) with N stories has floors 0..N; floor 0 is
the ground and story k joins floor k-1 (below) and floor k (above). It is modelled as a
shear building: one lumped mass per floor 1..N and one story spring per story, a
bilinear force-drift law (OpenSees ``Steel01``: initial stiffness k, yield force F_y,
post-yield stiffness b*k, kinematic hardening) between consecutive floors. The ground
motion enters as an OpenSees ``UniformExcitation``, so the model solves in coordinates
relative to the ground.

How the properties are chosen (all SI: kg, N, N/m, m, s):

- **Mass.** ``DEFAULT_FLOOR_MASS_KG`` (500 t) per floor unless given: about a
  30 m x 30 m steel office floor at 550 kg/m^2 of seismic mass. Mass only sets the force
  scale: once the first period and the base-shear coefficient are fixed, stiffness and
  strength scale with it and the drift response does not change.
- **First period.** A target T1; default the ASCE 7-16 approximate period of steel
  moment frames times the upper-limit coefficient, T1 = Cu * Ct * hn^x with Ct = 0.0724,
  x = 0.8 (hn in m, ASCE 7-16 Table 12.8-2) and Cu = 1.4 (Table 12.8-1, high-seismicity
  value). Ta alone is a lower-bound fit to measured periods; real frames are more
  flexible, and Cu*Ta is the longest period the code lets a design use.
- **Stiffness.** A shape over height, then one scale factor. The shape is
  k_x ∝ V_x / h_x with V_x the equivalent-lateral-force (ELF) story shear and h_x the
  story height: under the ELF load pattern, which approximates the first-mode inertia
  forces, every story then drifts by the same ratio, so first-mode drift ratios are near
  uniform over height as in a code-designed frame. The shape is scaled so that the first
  period from OpenSees ``eigen`` equals the target (periods scale as 1/sqrt(stiffness)
  for a fixed mass, so one eigen solve gives the exact factor).
- **Strength.** Base shear V_base = Cy * W (W the total weight, Cy default 0.25, the
  0.2-0.3 of code steel frames with overstrength), distributed over height by ASCE 7-16
  §12.8.3: C_vx = w_x h_x^k / sum_i w_i h_i^k with h_x the floor's elevation and
  k = 1 for T1 <= 0.5 s, 2 for T1 >= 2.5 s, linear between. The yield force of story x
  is the ELF story shear, the sum of the floor forces at and above floor x. With the
  default stiffness shape all stories therefore share one yield drift ratio. If a yield
  drift ratio theta_y is given it sets the strength instead (F_y = k * theta_y * h) and
  wins over Cy.
- **Damping.** Rayleigh damping C = a0*M + a1*K_t with the damping ratio (default 5 %)
  matched at mode 1 and mode min(3, N) (modes 1..3 carry nearly all story drift and
  stay at or below the target ratio; higher modes are damped more). K_t is the
  last-committed tangent stiffness (OpenSees ``betaKcomm``), not the initial one:
  initial-stiffness damping keeps producing large spurious damping forces once a story
  has yielded (Charney 2008, "Unintended consequences of modeling damping in structures",
  J. Struct. Eng. 134(4)); the committed tangent keeps the damping matrix fixed within a
  step, which helps Newton converge. For one story the two anchor modes coincide and
  a0 = zeta*w1, a1 = zeta/w1, the exact c = 2*zeta*m*w1.

Optional keys read from ``building.json`` (top level, all optional, beside the
contract's ``story_heights_m``):

- ``first_period_s``: target first-mode period, s (> 0).
- ``floor_mass_kg``: mass of each floor 1..N, kg: one number for all floors or a list of
  N numbers (floor 1 first).
- ``base_shear_coefficient``: Cy, yield base shear over total weight (> 0).
- ``yield_drift_ratio``: story yield drift ratio, a fraction: one number or a list of N
  (story 1 first); when present it sets the strength and ``base_shear_coefficient`` is
  ignored.
- ``hardening_ratio``: post-yield over initial stiffness, 0 <= b < 1.
- ``damping_ratio``: Rayleigh damping ratio at the anchor modes, 0 <= zeta < 1.
- ``first_period_y_s``: target first-mode period of the building's y frame, s (> 0); default
  ``PERIOD_RATIO_Y`` (1.15) times the x frame's. Read only by ``building_from_json(doc,
  axis="y")``, the second of the two uncoupled shear buildings the scenario generator runs
  for two horizontal components; every other key is shared by both frames.

Time integration is Newmark's constant average acceleration (gamma = 1/2, beta = 1/4,
unconditionally stable) with Newton iterations; a step that does not converge is retried
with other algorithms and then with sub-steps, and the number of such steps is reported
(a run that still fails raises ``RuntimeError``). OpenSees is one global interpreter:
every call here wipes and rebuilds its model, so calls do not leak state into each
other, but they must not run concurrently in threads of one process.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import sys
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import openseespy.opensees as ops

from pipeline.units import STANDARD_GRAVITY_M_S2

__all__ = [
    "ASCE7_CT_STEEL_MOMENT_FRAME",
    "ASCE7_CU_UPPER_LIMIT",
    "ASCE7_X_STEEL_MOMENT_FRAME",
    "DEFAULT_BASE_SHEAR_COEFFICIENT",
    "DEFAULT_DAMPING_RATIO",
    "DEFAULT_FLOOR_MASS_KG",
    "DEFAULT_HARDENING_RATIO",
    "PERIOD_RATIO_Y",
    "BuildingResponse",
    "ShearBuilding",
    "approximate_period_s",
    "building_from_json",
    "elf_exponent",
    "elf_story_shears_n",
    "modal_periods",
    "rayleigh_coefficients",
    "shear_building",
    "simulate_building",
]

logger = logging.getLogger(__name__)

DEFAULT_FLOOR_MASS_KG = 5.0e5
"""Default seismic mass of each floor, kg (about 30 m x 30 m at 550 kg/m^2)."""

DEFAULT_BASE_SHEAR_COEFFICIENT = 0.25
"""Default yield base shear over total weight (code steel frames with overstrength)."""

DEFAULT_HARDENING_RATIO = 0.02
"""Default post-yield stiffness over initial stiffness of each story spring."""

DEFAULT_DAMPING_RATIO = 0.05
"""Default Rayleigh damping ratio at the anchor modes."""

PERIOD_RATIO_Y = 1.15
"""Default first period of the y frame over the x frame's: a building's two frames differ (bay
counts, spans), and equal periods would make the two directions respond alike."""

ASCE7_CT_STEEL_MOMENT_FRAME = 0.0724
"""ASCE 7-16 Table 12.8-2 coefficient Ct of steel moment frames, for hn in metres."""

ASCE7_X_STEEL_MOMENT_FRAME = 0.8
"""ASCE 7-16 Table 12.8-2 exponent x of steel moment frames."""

ASCE7_CU_UPPER_LIMIT = 1.4
"""ASCE 7-16 Table 12.8-1 upper-limit coefficient Cu (S_D1 >= 0.4 g)."""

# Newton iterations per step before a step counts as failed; tests lower it to exercise
# the fallback path.
_NEWTON_MAX_ITER = 25
# Unbalanced force that counts as converged, expressed as the force of this displacement
# on the softest story spring, m: far below any drift of interest, far above round-off.
_NEWTON_TOL_M = 1e-10
# Free-vibration tail after the record: long enough for the first mode to decay 1000x,
# bounded so that a lightly damped model does not run for ever.
_TAIL_DECAY_FACTOR = 1000.0
_TAIL_MIN_CYCLES = 10
_TAIL_MAX_CYCLES = 200
# The residual drift is the mean over this many first-mode periods at the tail's end.
_RESIDUAL_AVERAGE_CYCLES = 2


@dataclass(frozen=True)
class ShearBuilding:
    """A nonlinear shear building: floors 0..N, story k joins floor k-1 and floor k.

    Attributes:
        story_heights_m: height of each story 1..N, m.
        floor_mass_kg: lumped mass of each floor 1..N, kg (floor 0 is the ground).
        story_stiffness_n_m: initial (elastic) stiffness of each story spring, N/m.
        story_yield_force_n: yield force (story shear strength) of each story, N.
        hardening_ratio: post-yield stiffness over initial stiffness, 0 <= b < 1.
        damping_ratio: Rayleigh damping ratio at modes 1 and min(3, N), 0 <= zeta < 1.
        first_period_s: target first-mode period the stiffness was tuned to, s
            (``modal_periods`` gives the model's own).
    """

    story_heights_m: tuple[float, ...]
    floor_mass_kg: tuple[float, ...]
    story_stiffness_n_m: tuple[float, ...]
    story_yield_force_n: tuple[float, ...]
    hardening_ratio: float = DEFAULT_HARDENING_RATIO
    damping_ratio: float = DEFAULT_DAMPING_RATIO
    first_period_s: float = float("nan")

    def __post_init__(self) -> None:
        n = len(self.story_heights_m)
        if n == 0:
            raise ValueError("A building needs at least one story; story_heights_m is empty.")
        for name in ("story_heights_m", "floor_mass_kg", "story_stiffness_n_m",
                     "story_yield_force_n"):  # fmt: skip
            values = tuple(float(v) for v in getattr(self, name))
            if len(values) != n:
                raise ValueError(
                    f"{name} has {len(values)} entries but the building has {n} stories."
                )
            if not all(math.isfinite(v) and v > 0.0 for v in values):
                raise ValueError(f"Every entry of {name} must be finite and > 0, got {values}.")
            object.__setattr__(self, name, values)
        if not 0.0 <= self.hardening_ratio < 1.0:
            raise ValueError(f"hardening_ratio must be in [0, 1), got {self.hardening_ratio}.")
        if not 0.0 <= self.damping_ratio < 1.0:
            raise ValueError(f"damping_ratio must be in [0, 1), got {self.damping_ratio}.")

    @property
    def n_stories(self) -> int:
        """Number of stories N (floors are 0..N)."""
        return len(self.story_heights_m)

    @property
    def floor_elevation_m(self) -> np.ndarray:
        """Elevation of floors 0..N above the ground, m, shape (N+1,)."""
        return np.concatenate([[0.0], np.cumsum(self.story_heights_m)])

    @property
    def total_weight_n(self) -> float:
        """Seismic weight of floors 1..N, N."""
        return float(np.sum(self.floor_mass_kg)) * STANDARD_GRAVITY_M_S2

    @property
    def yield_drift_ratio(self) -> np.ndarray:
        """Drift ratio at which each story yields, F_y / (k * h), shape (N,)."""
        return (
            np.asarray(self.story_yield_force_n)
            / np.asarray(self.story_stiffness_n_m)
            / np.asarray(self.story_heights_m)
        )

    @property
    def base_shear_coefficient(self) -> float:
        """Yield strength of story 1 over the total weight (Cy)."""
        return self.story_yield_force_n[0] / self.total_weight_n


@dataclass(frozen=True)
class BuildingResponse:
    """Response of a shear building to one ground-acceleration record.

    All arrays are sampled at the record's instants ``t_s`` (t = i / fs, i = 0..n-1;
    row 0 is the state at rest before the first step). Column j of the floor arrays is
    floor j (0 = ground), column k-1 of the story arrays is story k.

    Attributes:
        t_s: sample times from the start of the record, s, shape (n,).
        floor_acc_m_s2: ABSOLUTE horizontal acceleration of floors 0..N, m/s^2, shape
            (n, N+1); column 0 is the ground acceleration itself.
        floor_disp_m: floor displacement RELATIVE to the ground, m, shape (n, N+1);
            column 0 is zero.
        story_drift_ratio: (u_k - u_{k-1}) / story_heights_m[k-1], shape (n, N).
        story_shear_n: restoring force of each story spring, N, shape (n, N), positive
            when the drift is positive; it excludes the Rayleigh damping force.
        peak_idr: peak over ``t_s`` of |story_drift_ratio|, shape (N,).
        residual_idr: signed residual drift ratio of each story, shape (N,): the mean
            drift ratio over the last two first-mode periods of a free-vibration tail,
            run after the record with zero ground acceleration until the first mode has
            decayed 1000-fold (10 to 200 first-mode periods); the tail is not part of
            the other arrays.
        n_fallback_steps: number of time steps that needed a fallback (another
            algorithm or sub-steps) to converge.
    """

    t_s: np.ndarray
    floor_acc_m_s2: np.ndarray
    floor_disp_m: np.ndarray
    story_drift_ratio: np.ndarray
    story_shear_n: np.ndarray
    peak_idr: np.ndarray
    residual_idr: np.ndarray
    n_fallback_steps: int = 0

    def __post_init__(self) -> None:
        for name in ("t_s", "floor_acc_m_s2", "floor_disp_m", "story_drift_ratio",
                     "story_shear_n", "peak_idr", "residual_idr"):  # fmt: skip
            getattr(self, name).setflags(write=False)

    @property
    def max_peak_idr(self) -> float:
        """Largest story peak drift ratio (the contract's ``max_peak_idr``)."""
        return float(np.max(self.peak_idr))


# ---------------------------------------------------------------------------------------
# Code formulas
# ---------------------------------------------------------------------------------------


def approximate_period_s(total_height_m: float) -> float:
    """Default first period of a steel moment frame, s: Cu * Ct * hn^x (ASCE 7-16 §12.8.2).

    Args:
        total_height_m: height hn of the roof above the base, m.
    """
    if not (math.isfinite(total_height_m) and total_height_m > 0.0):
        raise ValueError(f"Building height must be finite and > 0 m, got {total_height_m}.")
    ta_s = ASCE7_CT_STEEL_MOMENT_FRAME * total_height_m**ASCE7_X_STEEL_MOMENT_FRAME
    return ASCE7_CU_UPPER_LIMIT * ta_s


def elf_exponent(period_s: float) -> float:
    """ASCE 7-16 §12.8.3 distribution exponent k: 1 up to 0.5 s, 2 from 2.5 s, linear between."""
    return float(np.clip(1.0 + (period_s - 0.5) / 2.0, 1.0, 2.0))


def elf_story_shears_n(
    floor_mass_kg: Sequence[float],
    floor_elevation_m: Sequence[float],
    period_s: float,
    base_shear_n: float,
) -> np.ndarray:
    """ELF story shears, N: V_x = sum_{i >= x} C_vi V_base (ASCE 7-16 Eqs. 12.8-11, -12).

    Args:
        floor_mass_kg: masses of floors 1..N, kg (weights w = m g; g cancels).
        floor_elevation_m: elevations h_x of floors 1..N above the base, m.
        period_s: first period that sets the exponent k (``elf_exponent``), s.
        base_shear_n: base shear V_base to distribute, N.

    Returns:
        Shear of stories 1..N, N, shape (N,); story 1 carries ``base_shear_n``.
    """
    mass = np.asarray(floor_mass_kg, dtype=float)
    elevation = np.asarray(floor_elevation_m, dtype=float)
    weighted = mass * elevation ** elf_exponent(period_s)
    floor_force = base_shear_n * weighted / weighted.sum()
    return np.cumsum(floor_force[::-1])[::-1]


# ---------------------------------------------------------------------------------------
# Construction
# ---------------------------------------------------------------------------------------


def _per_level(value: float | Sequence[float], n: int, name: str) -> np.ndarray:
    """Broadcast a number or check a list of n positive finite numbers."""
    if isinstance(value, bool) or isinstance(value, str | bytes):
        raise ValueError(f"{name} must be a number or a list of {n} numbers, got {value!r}.")
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.ndim != 1 or arr.size not in (1, n):
        raise ValueError(f"{name} must be one number or a list of {n} numbers, got {value!r}.")
    if not np.all(np.isfinite(arr) & (arr > 0.0)):
        raise ValueError(f"Every {name} must be finite and > 0, got {value!r}.")
    return np.broadcast_to(arr, (n,)).copy()


def shear_building(
    story_heights_m: Sequence[float],
    *,
    first_period_s: float | None = None,
    floor_mass_kg: float | Sequence[float] = DEFAULT_FLOOR_MASS_KG,
    base_shear_coefficient: float | None = None,
    yield_drift_ratio: float | Sequence[float] | None = None,
    hardening_ratio: float = DEFAULT_HARDENING_RATIO,
    damping_ratio: float = DEFAULT_DAMPING_RATIO,
) -> ShearBuilding:
    """Build a shear building tuned to a first period, with ELF story strengths.

    See the module docstring for how stiffness, strength and damping are chosen.

    Args:
        story_heights_m: height of stories 1..N, m (story k joins floors k-1 and k).
        first_period_s: target first-mode period, s; default ``approximate_period_s`` of
            the total height.
        floor_mass_kg: mass of floors 1..N, kg: one number or N numbers.
        base_shear_coefficient: Cy, yield base shear over total weight; default 0.25.
            Ignored (with a warning) when ``yield_drift_ratio`` is given.
        yield_drift_ratio: story yield drift ratio (fraction), one number or N numbers;
            sets F_y = k * theta_y * h and wins over ``base_shear_coefficient``.
        hardening_ratio: post-yield over initial stiffness, 0 <= b < 1.
        damping_ratio: Rayleigh damping ratio, 0 <= zeta < 1.

    Raises:
        ValueError: on a value outside its range, naming it.
    """
    if isinstance(story_heights_m, str | bytes):
        raise ValueError(f"story_heights_m must be a list of numbers, got {story_heights_m!r}.")
    heights = np.asarray(story_heights_m, dtype=float)
    if heights.ndim != 1 or heights.size == 0:
        raise ValueError(f"story_heights_m must be a non-empty list, got {story_heights_m!r}.")
    if not np.all(np.isfinite(heights) & (heights > 0.0)):
        raise ValueError(f"Every story height must be finite and > 0 m, got {story_heights_m!r}.")
    n = heights.size
    mass = _per_level(floor_mass_kg, n, "floor_mass_kg")
    elevation = np.cumsum(heights)

    if first_period_s is None:
        period_s = approximate_period_s(float(elevation[-1]))
    else:
        period_s = _check_positive(first_period_s, "first_period_s")
    if yield_drift_ratio is not None and base_shear_coefficient is not None:
        logger.warning(
            "Both yield_drift_ratio and base_shear_coefficient were given; the yield "
            "drift ratio sets the story strengths and base_shear_coefficient=%s is ignored.",
            base_shear_coefficient,
        )
    cy = (
        DEFAULT_BASE_SHEAR_COEFFICIENT
        if base_shear_coefficient is None
        else _check_positive(base_shear_coefficient, "base_shear_coefficient")
    )
    if not 0.0 <= hardening_ratio < 1.0:
        raise ValueError(f"hardening_ratio must be in [0, 1), got {hardening_ratio}.")
    if not 0.0 <= damping_ratio < 1.0:
        raise ValueError(f"damping_ratio must be in [0, 1), got {damping_ratio}.")

    weight_n = float(mass.sum()) * STANDARD_GRAVITY_M_S2
    elf_shear_n = elf_story_shears_n(mass, elevation, period_s, cy * weight_n)

    # Stiffness shape k ∝ V_x / h_x gives equal drift ratios under the ELF pattern; the
    # eigenvalues scale linearly with a common stiffness factor, so one solve tunes T1.
    shape = elf_shear_n / heights
    shape = shape / shape.max()
    shape_period_s = _eigen_periods_s(mass, shape)[0]
    stiffness = shape * (shape_period_s / period_s) ** 2

    if yield_drift_ratio is not None:
        theta_y = _per_level(yield_drift_ratio, n, "yield_drift_ratio")
        yield_force = stiffness * theta_y * heights
    else:
        yield_force = elf_shear_n

    return ShearBuilding(
        story_heights_m=tuple(heights.tolist()),
        floor_mass_kg=tuple(mass.tolist()),
        story_stiffness_n_m=tuple(stiffness.tolist()),
        story_yield_force_n=tuple(yield_force.tolist()),
        hardening_ratio=float(hardening_ratio),
        damping_ratio=float(damping_ratio),
        first_period_s=float(period_s),
    )


def _check_positive(value: object, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise ValueError(f"{name} must be a number, got {value!r}.")
    out = float(value)
    if not (math.isfinite(out) and out > 0.0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}.")
    return out


_JSON_KEYS = (
    "first_period_s",
    "floor_mass_kg",
    "base_shear_coefficient",
    "yield_drift_ratio",
    "hardening_ratio",
    "damping_ratio",
)


def building_from_json(doc: Mapping[str, object], *, axis: str = "x") -> ShearBuilding:
    """Build the shear building of a ``building.json`` document (CONTRACT.md §2).

    Reads ``story_heights_m`` and the optional keys listed in the module docstring;
    other keys (``building_id``, ``name``, ``structure_type``, ``location``, ...) are
    not used here and are ignored. ``axis="y"`` builds the y frame: the same building
    tuned to ``first_period_y_s`` (default ``PERIOD_RATIO_Y`` times the x frame's period).

    Raises:
        ValueError: when ``story_heights_m`` is missing or a key holds a bad value, with
            a sentence naming the key and the value.
    """
    if axis not in ("x", "y"):
        raise ValueError(f"axis must be 'x' or 'y', got {axis!r}.")
    heights, kwargs = _json_kwargs(doc)
    if axis == "y":
        period_y = doc.get("first_period_y_s")
        if period_y is None:
            kwargs["first_period_s"] = PERIOD_RATIO_Y * building_from_json(doc).first_period_s
        else:
            kwargs["first_period_s"] = _json_period(period_y, "first_period_y_s")
    try:
        return shear_building(heights, **kwargs)  # type: ignore[arg-type]
    except ValueError as exc:
        raise ValueError(f"Bad building document: {exc}") from exc


def _json_kwargs(doc: Mapping[str, object]) -> tuple[list[float], dict[str, object]]:
    """Story heights and the ``shear_building`` keyword arguments of a building document."""
    if not isinstance(doc, Mapping):
        raise ValueError(f"A building document must be a JSON object, got {type(doc).__name__}.")
    if "story_heights_m" not in doc:
        raise ValueError("The building document has no 'story_heights_m' key.")
    heights = doc["story_heights_m"]
    if not isinstance(heights, list | tuple) or not heights:
        raise ValueError(f"'story_heights_m' must be a non-empty list of numbers, got {heights!r}.")
    for h in heights:
        if isinstance(h, bool) or not isinstance(h, int | float):
            raise ValueError(f"'story_heights_m' must hold numbers only, got {h!r}.")
    n = len(heights)
    kwargs: dict[str, object] = {}
    for key in _JSON_KEYS:
        if key not in doc or doc[key] is None:
            continue
        value = doc[key]
        if key in ("floor_mass_kg", "yield_drift_ratio") and isinstance(value, list | tuple):
            if len(value) != n:
                raise ValueError(
                    f"'{key}' has {len(value)} entries but the building has {n} stories."
                )
            items = list(value)
        else:
            items = [value]
        for item in items:
            if isinstance(item, bool) or not isinstance(item, int | float):
                raise ValueError(f"'{key}' must be a number or a list of numbers, got {value!r}.")
            if not math.isfinite(float(item)):
                raise ValueError(f"'{key}' must be finite, got {value!r}.")
        kwargs[key] = value
    if "yield_drift_ratio" in kwargs:
        theta = np.atleast_1d(np.asarray(kwargs["yield_drift_ratio"], dtype=float))
        if np.any((theta <= 0.0) | (theta > 0.2)):
            raise ValueError(
                f"'yield_drift_ratio' must be in (0, 0.2], got {kwargs['yield_drift_ratio']!r}."
            )
    period = kwargs.get("first_period_s")
    if isinstance(period, int | float) and period > 20.0:
        raise ValueError(f"'first_period_s' must be at most 20 s for a building, got {period!r}.")
    return [float(h) for h in heights], kwargs


def _json_period(value: object, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"'{key}' must be a number, got {value!r}.")
    if not (math.isfinite(value) and 0.0 < value <= 20.0):
        raise ValueError(f"'{key}' must be in (0, 20] s for a building, got {value!r}.")
    return float(value)


# ---------------------------------------------------------------------------------------
# OpenSees model
# ---------------------------------------------------------------------------------------


def _build_model(
    floor_mass_kg: Sequence[float],
    story_stiffness_n_m: Sequence[float],
    story_yield_force_n: Sequence[float] | None,
    hardening_ratio: float,
) -> None:
    """Wipe OpenSees and build the 1-D shear building: node j = floor j, element k = story k.

    All nodes sit at x = 0 (a zeroLength spring between coincident nodes); elevations
    play no role in a shear building's dynamics.
    """
    ops.wipe()
    ops.model("basic", "-ndm", 1, "-ndf", 1)
    ops.node(0, 0.0)
    ops.fix(0, 1)
    for k, (m, kk) in enumerate(zip(floor_mass_kg, story_stiffness_n_m, strict=True), start=1):
        ops.node(k, 0.0)
        ops.mass(k, float(m))
        # An elastic model (eigen only) gets a yield force no motion can reach.
        fy = 1e30 * kk if story_yield_force_n is None else float(story_yield_force_n[k - 1])
        ops.uniaxialMaterial("Steel01", k, fy, float(kk), float(hardening_ratio))
        # zeroLength leaves Rayleigh damping out unless asked (-doRayleigh 1).
        ops.element("zeroLength", k, k - 1, k, "-mat", k, "-dir", 1, "-doRayleigh", 1)


@contextlib.contextmanager
def _without_stderr():
    """Silence the C++ side's stderr (OpenSees warns on every -fullGenLapack solve)."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "wb") as devnull:
            os.dup2(devnull.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _eigen_periods_current_model_s(n: int) -> np.ndarray:
    # ARPACK (the default) needs fewer modes than DOFs; the full LAPACK solver returns
    # all N and is quick for the few DOFs of a shear building (its "VERY SLOW" warning
    # is about large models, so it is silenced).
    with _without_stderr():
        eigenvalues = np.asarray(ops.eigen("-fullGenLapack", n), dtype=float)
    if eigenvalues.size != n or not np.all(np.isfinite(eigenvalues) & (eigenvalues > 0.0)):
        raise RuntimeError(f"OpenSees eigen returned bad eigenvalues {eigenvalues}.")
    return np.sort(2.0 * np.pi / np.sqrt(eigenvalues))[::-1]


def _eigen_periods_s(
    floor_mass_kg: Sequence[float], story_stiffness_n_m: Sequence[float]
) -> np.ndarray:
    try:
        _build_model(floor_mass_kg, story_stiffness_n_m, None, 0.0)
        return _eigen_periods_current_model_s(len(floor_mass_kg))
    finally:
        ops.wipe()


def modal_periods(building: ShearBuilding) -> np.ndarray:
    """Elastic modal periods of the building from OpenSees ``eigen``, s, longest first, (N,)."""
    return _eigen_periods_s(building.floor_mass_kg, building.story_stiffness_n_m)


def rayleigh_coefficients(
    building: ShearBuilding, periods_s: np.ndarray | None = None
) -> tuple[float, float]:
    """Rayleigh factors (a0 on mass, 1/s; a1 on tangent stiffness, s) of the building.

    The damping ratio is matched at mode 1 and mode min(3, N):
    a0 = 2 zeta w_i w_j / (w_i + w_j), a1 = 2 zeta / (w_i + w_j) (Chopra Eq. 11.4.9).

    Args:
        building: the building.
        periods_s: its modal periods if already known (``modal_periods``), s.
    """
    periods = modal_periods(building) if periods_s is None else np.asarray(periods_s)
    w_i = 2.0 * np.pi / periods[0]
    w_j = 2.0 * np.pi / periods[min(3, building.n_stories) - 1]
    zeta = building.damping_ratio
    return float(2.0 * zeta * w_i * w_j / (w_i + w_j)), float(2.0 * zeta / (w_i + w_j))


class _Stepper:
    """Advances the OpenSees transient analysis on a time grid, with fallbacks.

    Convergence is judged on the unbalanced force, below ``tol_n``: a linear step then
    converges in one Newton iteration (a displacement-increment test needs two).
    """

    _FALLBACK_ALGORITHMS = ("KrylovNewton", "NewtonLineSearch", "ModifiedNewtonInitial")
    _SUBSTEP_FACTORS = (4, 16, 64)

    def __init__(self, tol_n: float) -> None:
        self.tol_n = tol_n
        self.n_fallback_steps = 0
        self.set_solution(_NEWTON_MAX_ITER)

    def set_solution(self, max_iter: int, algorithm: str = "Newton") -> None:
        ops.test("NormUnbalance", self.tol_n, max_iter)
        if algorithm == "ModifiedNewtonInitial":
            ops.algorithm("ModifiedNewton", "-initial")
        else:
            ops.algorithm(algorithm)

    def advance(self, n_steps: int, dt_s: float) -> None:
        """Take n_steps steps of dt_s from the current time; raise when one cannot converge."""
        t_start = ops.getTime()
        t_end = t_start + n_steps * dt_s
        while True:
            remaining = round((t_end - ops.getTime()) / dt_s)
            if remaining <= 0:
                return
            if ops.analyze(remaining, dt_s) == 0:
                return
            # The failed step was reverted; the domain holds the last converged state.
            k = math.floor((ops.getTime() - t_start) / dt_s + 1e-6)
            self._recover(t_start + (k + 1) * dt_s, dt_s)
            self.n_fallback_steps += 1

    def _recover(self, t_target: float, dt_s: float) -> None:
        """Reach t_target with other algorithms, then with sub-steps; else raise."""
        eps = 1e-9 * dt_s
        patient = max(4 * _NEWTON_MAX_ITER, 100)
        try:
            for algorithm in self._FALLBACK_ALGORITHMS:
                self.set_solution(patient, algorithm)
                if ops.analyze(1, t_target - ops.getTime()) == 0:
                    return
            for factor in self._SUBSTEP_FACTORS:
                h = dt_s / factor
                while ops.getTime() < t_target - eps:
                    step = min(h, t_target - ops.getTime())
                    ok = -1
                    for algorithm in ("Newton", "KrylovNewton"):
                        self.set_solution(patient, algorithm)
                        ok = ops.analyze(1, step)
                        if ok == 0:
                            break
                    if ok != 0:
                        break
                if ops.getTime() >= t_target - eps:
                    return
            raise RuntimeError(
                f"OpenSees could not converge at t = {ops.getTime():.6f} s even with "
                f"other algorithms and {self._SUBSTEP_FACTORS[-1]} sub-steps."
            )
        finally:
            self.set_solution(_NEWTON_MAX_ITER)


def _read_binary_recorder(path: Path, n_columns: int) -> np.ndarray:
    """Rows of an OpenSees '-binary' recorder file: n_columns doubles and a newline byte."""
    raw = path.read_bytes()
    row_bytes = 8 * n_columns + 1
    if len(raw) % row_bytes == 0:
        rows = np.frombuffer(raw, dtype=np.dtype([("v", "<f8", (n_columns,)), ("nl", "u1")]))
        return np.array(rows["v"])
    if len(raw) % (8 * n_columns) == 0:
        return np.frombuffer(raw, dtype="<f8").reshape(-1, n_columns).copy()
    raise RuntimeError(f"Unexpected size {len(raw)} B of OpenSees recorder file {path.name}.")


def simulate_building(
    building: ShearBuilding,
    ground_acc_m_s2: np.ndarray,
    fs: float,
    *,
    max_step_s: float | None = None,
) -> BuildingResponse:
    """Nonlinear response of the shear building to a horizontal ground acceleration.

    The record is applied as an OpenSees UniformExcitation (linear between samples);
    the equation of motion M u'' + C u' + f_s(u) = -M 1 a_g is integrated with Newmark's
    average-acceleration method. OpenSees node accelerations under UniformExcitation are
    relative to the ground, so the absolute floor acceleration returned is
    a_rel + a_g. A record that starts with a_g(0) != 0 starts from rest with the
    consistent initial relative acceleration -a_g(0).

    Args:
        building: the building (``shear_building``, ``building_from_json``).
        ground_acc_m_s2: ground acceleration, m/s^2, shape (n,), n >= 2; not mutated.
        fs: sampling rate of the record, Hz.
        max_step_s: largest internal time step, s; default the smaller of the sample
            interval and 1/20 of the shortest modal period (the record is sub-stepped
            when the sample interval is longer).

    Returns:
        The response at the record's instants (see ``BuildingResponse``).

    Raises:
        ValueError: on a bad record, rate or step.
        RuntimeError: when a step cannot be made to converge.
    """
    ag = np.array(ground_acc_m_s2, dtype=float)  # a copy: the caller's array is not touched
    if ag.ndim != 1 or ag.size < 2:
        raise ValueError(f"ground_acc_m_s2 must be 1-D with >= 2 samples, got shape {ag.shape}.")
    if not np.all(np.isfinite(ag)):
        raise ValueError("ground_acc_m_s2 holds NaN or infinite samples.")
    if not (math.isfinite(fs) and fs > 0.0):
        raise ValueError(f"fs must be a finite rate > 0 Hz, got {fs}.")
    if max_step_s is not None and not (math.isfinite(max_step_s) and max_step_s > 0.0):
        raise ValueError(f"max_step_s must be finite and > 0 s, got {max_step_s}.")

    n_floors = building.n_stories + 1
    n_st = building.n_stories
    n = ag.size
    dt_s = 1.0 / fs

    try:
        _build_model(
            building.floor_mass_kg,
            building.story_stiffness_n_m,
            building.story_yield_force_n,
            building.hardening_ratio,
        )
        periods_s = _eigen_periods_current_model_s(n_st)
        h_max = periods_s[-1] / 20.0 if max_step_s is None else max_step_s
        n_sub = max(1, math.ceil(dt_s / h_max - 1e-9))
        dt_int = dt_s / n_sub

        alpha_m, beta_k = rayleigh_coefficients(building, periods_s)
        # alphaM, betaK (current), betaKinit, betaKcomm: committed tangent, see module doc.
        ops.rayleigh(alpha_m, 0.0, 0.0, beta_k)
        # One trailing zero: the last step can land a round-off past the record's end,
        # where a Path series drops to 0; the ramp to 0 also ends the record smoothly.
        ops.timeSeries("Path", 1, "-dt", dt_s, "-values", *ag.tolist(), 0.0)
        ops.pattern("UniformExcitation", 1, 1, "-accel", 1)
        ops.constraints("Plain")
        ops.numberer("Plain")
        ops.system("BandGeneral")
        ops.integrator("Newmark", 0.5, 0.25)
        stepper = _Stepper(_NEWTON_TOL_M * min(building.story_stiffness_n_m))
        ops.analysis("Transient")
        if ag[0] != 0.0:
            for j in range(1, n_floors):
                ops.setNodeAccel(j, 1, -ag[0], "-commit")

        floors = list(range(1, n_floors))
        with tempfile.TemporaryDirectory(prefix="quaketag-building-") as tmp:
            files = {key: Path(tmp) / f"{key}.bin" for key in ("disp", "accel", "force")}
            for path in files.values():
                path.touch()  # OpenSees wants the output file to exist
            for key in ("disp", "accel"):
                ops.recorder(
                    "Node", "-binary", str(files[key]), "-time", "-node", *floors,
                    "-dof", 1, key,
                )  # fmt: skip
            ops.recorder(
                "Element", "-binary", str(files["force"]), "-time", "-ele", *floors, "force"
            )
            stepper.advance((n - 1) * n_sub, dt_int)
            ops.remove("recorders")  # flushes and closes the files
            disp_rec = _read_binary_recorder(files["disp"], 1 + n_st)
            acc_rec = _read_binary_recorder(files["accel"], 1 + n_st)
            force_rec = _read_binary_recorder(files["force"], 1 + 2 * n_st)

        residual_idr = _free_vibration_residual(building, periods_s, dt_int, stepper)
        n_fallback = stepper.n_fallback_steps
    finally:
        ops.wipe()

    t_s = np.arange(n) * dt_s
    disp = np.zeros((n, n_floors))
    acc_rel = np.zeros((n, n_floors))
    shear = np.zeros((n, n_st))
    acc_rel[0, 1:] = -ag[0]
    for rec, out, cols in (
        (disp_rec, disp[:, 1:], range(1, 1 + n_st)),
        (acc_rec, acc_rel[:, 1:], range(1, 1 + n_st)),
        # Element 'force' holds (force on node i, force on node j) per story; the force
        # on the upper node j is the spring's restoring force k * drift when elastic.
        (force_rec, shear, range(2, 2 + 2 * n_st, 2)),
    ):
        t_rec = rec[:, 0]
        if t_rec.size == 0 or t_rec[-1] < t_s[-1] - 1e-6 * dt_s:
            raise RuntimeError("OpenSees recorded fewer steps than the record holds.")
        for c, col in enumerate(cols):
            out[1:, c] = np.interp(t_s[1:], t_rec, rec[:, col])

    floor_acc = acc_rel
    floor_acc[:, 0] = 0.0
    floor_acc += ag[:, None]  # absolute = relative + ground, and column 0 = ground
    drift = np.diff(disp, axis=1) / np.asarray(building.story_heights_m)
    if not (np.all(np.isfinite(floor_acc)) and np.all(np.isfinite(drift))):
        raise RuntimeError("OpenSees returned non-finite response values.")
    if n_fallback:
        logger.warning(
            "%d time steps needed a fallback algorithm or sub-steps to converge.", n_fallback
        )
    return BuildingResponse(
        t_s=t_s,
        floor_acc_m_s2=floor_acc,
        floor_disp_m=disp,
        story_drift_ratio=drift,
        story_shear_n=shear,
        peak_idr=np.max(np.abs(drift), axis=0),
        residual_idr=residual_idr,
        n_fallback_steps=n_fallback,
    )


def _free_vibration_residual(
    building: ShearBuilding, periods_s: np.ndarray, dt_int: float, stepper: _Stepper
) -> np.ndarray:
    """Run the zero-ground-motion tail and return the mean drift ratio of its last cycles.

    The Path time series is zero after the record, so continuing the analysis is free
    vibration. The tail step is coarser than the record's (a decaying vibration needs
    less resolution) but at most 1/20 of the shortest period.
    """
    t1 = periods_s[0]
    zeta = building.damping_ratio
    if zeta > 0.0:
        cycles = math.log(_TAIL_DECAY_FACTOR) / (2.0 * math.pi * zeta)
    else:
        cycles = _TAIL_MAX_CYCLES
    cycles = min(max(math.ceil(cycles), _TAIL_MIN_CYCLES), _TAIL_MAX_CYCLES)
    dt_tail = max(dt_int, min(t1 / 100.0, periods_s[-1] / 20.0))
    n_average = max(1, round(_RESIDUAL_AVERAGE_CYCLES * t1 / dt_tail))
    n_tail = max(round(cycles * t1 / dt_tail), n_average)
    stepper.advance(n_tail - n_average, dt_tail)
    heights = np.asarray(building.story_heights_m)
    nodes = range(building.n_stories + 1)
    total = np.zeros(building.n_stories)
    for _ in range(n_average):
        stepper.advance(1, dt_tail)
        u = np.array([ops.nodeDisp(j, 1) for j in nodes])
        total += np.diff(u) / heights
    return total / n_average
