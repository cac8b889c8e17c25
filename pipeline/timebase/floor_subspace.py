"""Floors' time bases from the principal subspace of their motions (step 2, fine stage).

A linear, classically damped building moves every floor, in absolute
acceleration, as an instantaneous mix of the ground motion and its modal
accelerations. In a band holding the ground motion and the first mode(s), the
floor records moved onto their true time bases span a subspace of rank about
1 + modes; a floor off its time base leaves that subspace. No in-phase
assumption is needed (used by :func:`pipeline.timebase.clock_offsets.estimate_clock_offsets`).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from pipeline.timebase.correlation import bandpass, parabolic_vertex

__all__ = ["subspace_delays"]


def subspace_delays(
    stacks: list[np.ndarray],
    weights: list[np.ndarray],
    fs: float,
    band_hz: tuple[float, float],
    rank: int,
    init_s: np.ndarray,
    n_segments: int,
    search_s: float = 0.1,
    n_iter: int = 8,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Time base of each floor stack (mean zero), s, and its jackknife sd, s.

    Floor f's stack, moved earlier by m_f, is predicted from the rank-``rank``
    principal subspace of the other floors (each moved by its current m); m_f
    maximises the fraction of its energy that subspace explains, searched
    within +/- ``search_s`` of the current value and refined by a parabola.
    Sweeps over the floors repeat ``n_iter`` times. For a linear, classically
    damped building every floor's absolute acceleration is an instantaneous
    mix of the ground motion and the modal accelerations, so in a band that
    holds the ground motion and the first mode(s) the aligned stacks have
    rank about 1 + modes, with no in-phase assumption. None if unusable.
    """
    n_fl = len(stacks)
    length = min(s.size for s in stacks)
    vals = []
    for s, w in zip(stacks, weights, strict=True):
        v, wt = bandpass(s[:length], w[:length], fs, band_hz)
        vals.append(v * wt)
    x = np.array(vals)
    if not np.all(np.sum(x * x, axis=1) > 0):
        return None
    grid = np.arange(length, dtype=float)
    m = np.asarray(init_s, dtype=float) * fs
    search = max(2, round(search_s * fs))

    def moved(f: int, d: float) -> np.ndarray:
        return np.interp(grid + d, grid, x[f], left=0.0, right=0.0)

    def basis(f: int) -> np.ndarray:
        others = np.array([moved(g, m[g]) for g in range(n_fl) if g != f])
        # right singular vectors via the small Gram matrix (floors x floors):
        # the same subspace as an SVD of the long matrix, at a fraction of the cost
        eigval, eigvec = np.linalg.eigh(others @ others.T)
        top = np.argsort(eigval)[::-1][:rank]
        return (eigvec[:, top].T @ others) / np.sqrt(np.maximum(eigval[top], 1e-300))[:, None]

    n_seg = n_segments if n_segments >= 2 else 1
    # first sample of each of the n_seg contiguous segments (each holds length // n_seg or more)
    seg_starts = -(-np.arange(n_seg) * length // n_seg)

    def explained(z: np.ndarray, f: int, lags: np.ndarray) -> np.ndarray:
        """(lags, segments, 2): per segment, the energy of x[f] moved by each lag that the
        subspace ``z`` explains, and its whole energy (all lags at once)."""
        pad = int(np.max(np.abs(lags)))
        windows = sliding_window_view(np.pad(x[f], pad), length)
        s = windows[pad + lags.astype(int)]  # row k: x[f][i + lags[k]], zero outside
        proj = (s @ z.T) @ z  # each row's projection onto the subspace
        out = np.empty((lags.size, n_seg, 2))
        out[:, :, 0] = np.add.reduceat(s * proj, seg_starts, axis=1)
        out[:, :, 1] = np.add.reduceat(s * s, seg_starts, axis=1)
        return out

    for _ in range(n_iter):
        new = m.copy()
        for f in range(n_fl):
            z = basis(f)
            centre = round(m[f])
            lags = np.arange(centre - search, centre + search + 1)
            parts = explained(z, f, lags)
            r2 = parts[:, :, 0].sum(axis=1) / parts[:, :, 1].sum(axis=1)
            k = int(np.argmax(r2))
            if 0 < k < lags.size - 1:
                new[f] = lags[k] + float(parabolic_vertex(r2[k - 1], r2[k], r2[k + 1]))
            else:
                new[f] = lags[k]
        new -= new.mean()
        converged = np.max(np.abs(new - m)) < 1e-3
        m = new
        if converged:
            break

    sd = np.full(n_fl, np.nan)
    if n_segments >= 2:
        for f in range(n_fl):
            z = basis(f)
            k0 = round(m[f])
            parts = explained(z, f, np.array([k0 - 1, k0, k0 + 1]))
            loo = parts.sum(axis=1, keepdims=True) - parts
            r2 = loo[:, :, 0] / loo[:, :, 1]
            d = parabolic_vertex(r2[0], r2[1], r2[2])
            kk = d.size
            sd[f] = math.sqrt((kk - 1) / kk * float(np.sum((d - d.mean()) ** 2))) / fs
    return m / fs, sd
