"""Array helpers shared by the steps: fractional shifts."""

from __future__ import annotations

import math

import numpy as np


def shift(x: np.ndarray, samples: float) -> np.ndarray:
    """x moved later by ``samples`` (fractional), NaN-propagating linear interpolation,
    edge values held.

    ``out[i] = (1 - f) x[lo] + f x[hi]`` with ``lo = clip(i + m)``, ``hi = clip(lo + 1)``,
    ``m = floor(-samples)`` and ``f = -samples - m`` the same for every sample: built from
    slices (the band's bootstrap shifts a thousand records per building).
    """
    n = x.size
    m = math.floor(-samples)
    frac = -samples - m
    if n < 2 or abs(m) >= n - 1:
        k = np.clip(np.arange(n) + m, 0, n - 1)
        return (1 - frac) * x[k] + frac * x[np.minimum(k + 1, n - 1)]
    lo = np.empty_like(x, dtype=float)
    hi = np.empty_like(lo)
    if m >= 0:
        lo[: n - m], lo[n - m :] = x[m:], x[-1]
        hi[: n - m - 1], hi[n - m - 1 :] = x[m + 1 :], x[-1]
    else:
        lo[:-m], lo[-m:] = x[0], x[: n + m]
        hi[:-m], hi[-m:] = x[1], x[1 : n + m + 1]
    return (1 - frac) * lo + frac * hi


def shift_nearest(mask: np.ndarray, samples: float) -> np.ndarray:
    """``mask`` moved later by ``samples``, each output taking its nearest input (edges held)."""
    k = np.clip(np.rint(np.arange(mask.size) - samples).astype(int), 0, mask.size - 1)
    return mask[k]
