"""ReliefF feature weights for a two-class target (seed §4.3.5, Robnik-Šikonja and Kononenko 2003).

The seed ranks its 16 window features with ReliefF, k = 10 (seed §4.3.5, Fig. 4-6). This is
ReliefF as given in Robnik-Šikonja and Kononenko (2003, Fig. 3), for two classes:

- every feature is scaled to [0, 1] by its range over the data (``diff(A, I1, I2) =
  |I1[A] - I2[A]| / (max A - min A)``; a constant feature has diff 0 and weight 0);
- m instances R_i are drawn without replacement (all of them when m >= n), by a numpy
  ``Generator`` seeded with ``seed``, so the weights are deterministic for a seed;
- for each R_i, its k nearest hits H_j (same class, R_i itself excluded) and k nearest misses
  M_j (the other class) under the Manhattan distance of the scaled features (the distance the
  paper uses); ties are broken by instance index (stable sort);
- ``W[A] += sum_j (diff(A, R_i, M_j) - diff(A, R_i, H_j)) / (m k)``. With two classes the
  paper's prior factor P(C) / (1 - P(class(R_i))) is 1. Fewer than k hits or misses: all of
  them are used, averaged over their count.

Weights lie in [-1, 1]; a feature that separates the classes gets a large positive weight,
pure noise a weight near 0.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import distance

__all__ = ["DEFAULT_K", "relieff", "relieff_ranking"]

DEFAULT_K = 10
"""k nearest hits and misses (seed §4.3.5: "set heuristically to 10")."""

_CHUNK = 256


def relieff(
    x: np.ndarray,
    y: np.ndarray,
    *,
    k: int = DEFAULT_K,
    n_samples: int | None = None,
    seed: int = 0,
) -> np.ndarray:
    """ReliefF weight of every column of ``x`` (n, d) for the boolean target ``y`` (n,), (d,).

    ``n_samples`` is m, the number of instances drawn (None: all); ``seed`` seeds the draw.
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y)
    if x.ndim != 2 or x.shape[0] < 2:
        raise ValueError(f"x must be an (n, d) array with n >= 2, got shape {x.shape}.")
    if not np.all(np.isfinite(x)):
        raise ValueError("x must be finite for ReliefF.")
    if y.shape != (x.shape[0],):
        raise ValueError(f"y has shape {y.shape}; it needs one label per row of x {x.shape}.")
    classes = np.unique(y)
    if classes.size != 2:
        raise ValueError(f"ReliefF here needs exactly two classes, got {classes.tolist()}.")
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be a positive integer, got {k!r}.")
    n, d = x.shape
    m = n if n_samples is None else int(n_samples)
    if m < 1:
        raise ValueError(f"n_samples must be >= 1, got {n_samples!r}.")
    m = min(m, n)
    target = y == classes[1]

    span = x.max(axis=0) - x.min(axis=0)
    scale = np.where(span > 0, 1.0 / np.where(span > 0, span, 1.0), 0.0)
    z = (x - x.min(axis=0)) * scale

    rng = np.random.default_rng(seed)
    chosen = np.sort(rng.choice(n, size=m, replace=False)) if m < n else np.arange(n)
    weights = np.zeros(d)
    for lo in range(0, m, _CHUNK):
        rows = chosen[lo : lo + _CHUNK]
        zr = z[rows]
        dist = distance.cdist(zr, z, metric="cityblock")  # (c, n) Manhattan
        dist[np.arange(rows.size), rows] = np.inf  # never its own neighbour
        for r, row in enumerate(rows):
            same = target == target[row]
            for neighbours, sign in ((same, -1.0), (~same, 1.0)):
                pool = np.flatnonzero(neighbours)
                if neighbours[row]:
                    pool = pool[pool != row]
                if pool.size == 0:
                    continue
                kk = min(k, pool.size)
                order = np.argsort(dist[r, pool], kind="stable")[:kk]
                diffs = np.abs(z[pool[order]] - zr[r]).mean(axis=0)
                weights += sign * diffs / m
    return weights


def relieff_ranking(weights: np.ndarray) -> np.ndarray:
    """Feature indices from the largest to the smallest weight (ties: lower index first)."""
    w = np.asarray(weights, dtype=float)
    return np.argsort(-w, kind="stable")
