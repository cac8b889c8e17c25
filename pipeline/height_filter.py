"""Step 6a: the floors' displacements filtered over height, against their known noise.

Each floor's displacement comes from its own phones, so the phones' noise,
double-integrated into the low-frequency wander the high-pass leaves, is
independent from floor to floor, and a story drift (the difference of two
floors) carries both floors' noise. The building's motion is not independent
over height: at each instant the floors move in a few shapes (the ground's
motion and the first modes; the brief's "floors move in a smooth shape over
height"). The noise spreads evenly over every shape.

The filter is the principal-component Wiener filter of a multichannel record
whose noise is known. In noise units (each floor divided by its noise sd,
measured on noise draws integrated as the estimate is) the noise puts an
expected mean-square energy of 1 in every shape over height, so a shape in
which the data has energy E holds about E - 1 of signal, and the filter keeps
the fraction (E - 1) / E of it (0 where E <= 1). Shapes with far more
energy than the noise's pass untouched, so the filter changes little where
the shaking is strong. No shape is assumed: they are the data's own.

Off by default (``drift.height_filter`` in :mod:`pipeline.config`); its measured effect
on the assessment bench is in bench/results/height_filter/. The filter cannot remove
errors that a floor's phones share: the floor's time base (step 2) and its phones' mean
scale error. Both scale with the floor's whole motion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline import integrate
from pipeline.noise_draws import noise_disp_draws

NOISE_ENERGY = 1.0
"""Expected mean-square energy of the noise in any shape, in noise units (by construction)."""

MIN_FLOORS = 4
"""Fewer measured floors than this are left alone: with 2 or 3 floors one shape is most of
a story's drift, and the filter would trade that drift for noise."""


@dataclass(frozen=True)
class HeightFilter:
    """``x @ matrix`` filters an (n, k) record of k floors over height (module docstring).

    ``energies`` are the data's energies per shape in noise units (mean square over
    time, descending) and ``weights`` the fraction of each shape kept.
    """

    matrix: np.ndarray
    energies: np.ndarray
    weights: np.ndarray
    floors: tuple[int, ...] = ()
    """The caller's labels of the k columns (the chain's floor numbers)."""

    def apply(self, x: np.ndarray) -> np.ndarray:
        """``x`` (..., k) filtered: every instant (and draw) alike."""
        return np.asarray(x, dtype=float) @ self.matrix

    def provenance(self) -> dict:
        return {
            "floors": list(self.floors),
            "shape_energies": [round(float(e), 3) for e in self.energies],
            "shape_weights": [round(float(w), 3) for w in self.weights],
        }


def fit_height_filter(
    disp_m: np.ndarray, noise_disp_m: np.ndarray, *, floors: tuple[int, ...] = ()
) -> HeightFilter:
    """The filter for ``disp_m`` (n, k) given noise-only draws ``noise_disp_m`` (d, m, k).

    Both are displacements of the same k floors integrated alike (the draws may
    be at another rate and length: energies are mean squares per sample). With
    s_j the noise sd of floor j over every draw and instant, S = diag(s) and
    W = disp S^-1, the shapes V are the eigenvectors of W^T W / n with energies
    E (its eigenvalues); the filter is S^-1 V diag(w) V^T S with
    w = max(0, (E - 1) / E), applied on the right. With fewer than
    ``MIN_FLOORS`` floors, or no shape above the noise, it is the identity.
    """
    disp = np.asarray(disp_m, dtype=float)
    noise = np.asarray(noise_disp_m, dtype=float)
    if disp.ndim != 2 or noise.ndim != 3 or noise.shape[2] != disp.shape[1]:
        raise ValueError(
            f"disp_m (n, k) and noise_disp_m (draws, m, k) must share k, got "
            f"{disp.shape} and {noise.shape}"
        )
    if floors and len(floors) != disp.shape[1]:
        raise ValueError(f"floors {floors} must label the {disp.shape[1]} columns")
    if not np.all(np.isfinite(disp)) or not np.all(np.isfinite(noise)):
        raise ValueError("displacements and noise draws must be finite")
    k = disp.shape[1]
    sd = np.sqrt(np.mean(noise**2, axis=(0, 1)))
    if np.any(sd <= 0):
        raise ValueError("a floor's noise draws are all zero: its noise sd is unknown")
    white = disp / sd
    energies, shapes = np.linalg.eigh(white.T @ white / disp.shape[0])
    order = np.argsort(energies)[::-1]
    energies, shapes = energies[order], shapes[:, order]
    with np.errstate(divide="ignore", invalid="ignore"):
        weights = np.clip(np.nan_to_num((energies - NOISE_ENERGY) / energies), 0.0, 1.0)
    if k < MIN_FLOORS or not np.any(weights):  # nothing to tell the noise from
        weights, matrix = np.ones(k), np.eye(k)
    else:
        matrix = ((shapes * weights) @ shapes.T) * (sd[None, :] / sd[:, None])
    return HeightFilter(matrix=matrix, energies=energies, weights=weights, floors=tuple(floors))


def fit_for_floors(
    floor_acc: np.ndarray,
    still_acc: np.ndarray,
    measured: np.ndarray,
    window: integrate.ShakingWindow,
    fs: float,
    corner_hz: float,
    *,
    seed: int,
) -> HeightFilter | None:
    """The filter of the ``measured`` floors of ``floor_acc`` (n, n_floors) (``still_acc``: the
    same floors in stillness), fitted on their
    step-5 displacements (high-passed at ``corner_hz``, without step 5b) against noise
    draws integrated alike (:func:`pipeline.noise_draws.noise_disp_draws`, seeded by
    ``seed``); None with fewer than ``MIN_FLOORS`` measured floors (it would be the identity).
    """
    cols = np.flatnonzero(measured)
    if cols.size < MIN_FLOORS:
        return None
    disp = integrate.integrate_zupt(floor_acc[:, cols], fs, window, highpass_hz=corner_hz).disp_m
    noise = noise_disp_draws(still_acc, measured, window, fs, (corner_hz,), seed)[:, 0]
    return fit_height_filter(disp, noise, floors=tuple(int(c) for c in cols))
