"""Step 6: interstory drift ratios, floors without data, and the tag's inputs.

Story k joins floor k-1 and floor k (CONTRACT §2); its drift ratio is
(u_k - u_{k-1}) / h_k. A floor whose displacement could not be estimated is
filled, at every instant, by the piecewise cubic polynomial interpolation
(PWCPI) of seed §5.2.4: a not-a-knot cubic spline over elevation through the
measured floors (MATLAB's ``spline``; scipy's ``CubicSpline`` with
``bc_type="not-a-knot"``, which is linear through 2 points and a parabola
through 3). Only floors *between* measured floors are interpolated;
extrapolating a spline above the highest or below the lowest measured floor
is guesswork, so those floors, and every story touching them, stay unknown.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

MEASURED, INTERPOLATED, UNKNOWN = "measured", "interpolated", "unknown"


def floor_elevations_m(story_heights_m: np.ndarray | list[float]) -> np.ndarray:
    """Elevation of floors 0..N above grade, m."""
    heights = np.asarray(story_heights_m, dtype=float)
    if heights.ndim != 1 or heights.size == 0 or np.any(heights <= 0):
        raise ValueError(f"story heights must be positive, got {heights}")
    return np.concatenate([[0.0], np.cumsum(heights)])


@dataclass(frozen=True)
class FloorDisplacements:
    """Displacement histories (n, N+1) of every floor and where each came from."""

    disp_m: np.ndarray
    floor_source: tuple[str, ...]


def fill_missing_floors(
    disp_m: np.ndarray, measured: np.ndarray, story_heights_m: np.ndarray | list[float]
) -> FloorDisplacements:
    """Fill unmeasured floors by a not-a-knot spline over height (seed §5.2.4, PWCPI).

    ``disp_m`` (n, N+1): displacement histories (values of unmeasured floors
    are ignored); ``measured`` (N+1,) bool. Floors outside the measured range
    are NaN with source ``unknown``.
    """
    disp = np.asarray(disp_m, dtype=float)
    known = np.asarray(measured, dtype=bool)
    z = floor_elevations_m(story_heights_m)
    if disp.ndim != 2 or disp.shape[1] != z.size or known.shape != (z.size,):
        raise ValueError(
            f"disp_m {disp.shape} and measured {known.shape} do not match {z.size} floors"
        )
    out = np.full_like(disp, np.nan)
    source = [UNKNOWN] * z.size
    idx = np.flatnonzero(known)
    out[:, idx] = disp[:, idx]
    for i in idx:
        source[i] = MEASURED
    if idx.size >= 2:
        inside = np.arange(idx[0], idx[-1] + 1)
        missing = inside[~known[inside]]
        if missing.size:
            spline = CubicSpline(z[idx], disp[:, idx], axis=1, bc_type="not-a-knot")
            out[:, missing] = spline(z[missing])
            for i in missing:
                source[i] = INTERPOLATED
    return FloorDisplacements(disp_m=out, floor_source=tuple(source))


def story_drift_ratios(disp_m: np.ndarray, story_heights_m: np.ndarray | list[float]) -> np.ndarray:
    """Drift ratio histories (n, N): (u_k - u_{k-1}) / h_k (CONTRACT §2)."""
    heights = np.asarray(story_heights_m, dtype=float)
    disp = np.asarray(disp_m, dtype=float)
    if disp.shape[-1] != heights.size + 1:
        raise ValueError(f"{heights.size} stories need {heights.size + 1} floors, got {disp.shape}")
    return np.diff(disp, axis=-1) / heights


def story_sources(floor_source: tuple[str, ...]) -> tuple[str, ...]:
    """A story is measured if both its floors are, unknown if either is, else interpolated."""
    out = []
    for below, above in itertools.pairwise(floor_source):
        if UNKNOWN in (below, above):
            out.append(UNKNOWN)
        elif below == above == MEASURED:
            out.append(MEASURED)
        else:
            out.append(INTERPOLATED)
    return tuple(out)


def peak_length(components: Sequence[np.ndarray]) -> np.ndarray:
    """Peak over time (axis 0) of the length of a vector given by its ``components`` (each
    (n, k) or (n,)): for one component :func:`peak_abs`; NaN where a column is all NaN in
    every component."""
    if len(components) == 1:
        return peak_abs(components[0])
    stacked = np.stack([np.asarray(c, dtype=float) for c in components])
    length = np.sqrt(np.sum(np.nan_to_num(stacked, nan=0.0) ** 2, axis=0))
    return np.where(np.all(np.isnan(stacked), axis=(0, 1)), np.nan, np.max(length, axis=0))


def peak_abs(x: np.ndarray) -> np.ndarray:
    """Peak over time (axis 0) of |x|; NaN where a column is all NaN."""
    x = np.asarray(x, dtype=float)
    peak = np.max(np.abs(np.nan_to_num(x, nan=0.0)), axis=0)
    return np.where(np.all(np.isnan(x), axis=0), np.nan, peak)
