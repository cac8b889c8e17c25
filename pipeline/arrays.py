"""Array helpers shared by the steps: gap filling, fractional shifts, runs of a mask.

Records are 1-D arrays on a uniform grid, indexed by sample. NaN marks an
absent sample. Each function returns a new array and leaves its input alone.

- :func:`fill_gaps`: absent samples bridged linearly, for steps that cannot
  take NaN (filters, wavelet transforms, integrals); the caller re-marks them.
- :func:`sample_linear`: a record read at fractional sample positions, NaN
  where it has no data (shifts, stretches, moving a phone onto another axis).
- :func:`delay` / :func:`delay_mask`: a record or mask moved later by a
  fractional number of samples, constant beyond the ends; built from slices because the
  drift band's bootstrap shifts about a thousand records per building.
- :func:`runs`: the ``[start, end)`` ranges where a mask is True.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["delay", "delay_mask", "fill_gaps", "runs", "sample_linear"]

EDGES = ("hold", "zero")
"""What :func:`fill_gaps` puts before the first and after the last finite sample."""


def fill_gaps(x: np.ndarray, *, edges: str = "hold") -> np.ndarray:
    """``x`` with every non-finite sample replaced by linear interpolation, a new array.

    A sample between two finite ones lies on the straight line through them.
    Before the first and after the last finite sample ``edges`` decides:
    ``"hold"`` repeats that sample (no jump for a filter to ring on),
    ``"zero"`` puts 0 (a record that is zero where it was not measured, as a
    strong-motion analyst pads it). Raises ValueError when ``x`` holds no
    finite sample and ``edges`` is ``"hold"`` (nothing to hold); with
    ``"zero"`` the result is then all zeros.
    """
    if edges not in EDGES:
        raise ValueError(f"edges must be one of {EDGES}, got {edges!r}.")
    out = np.array(x, dtype=float)
    ok = np.isfinite(out)
    if ok.all():
        return out
    if not ok.any():
        if edges == "hold":
            raise ValueError("x holds no finite sample; there is nothing to fill its gaps from.")
        return np.zeros_like(out)
    idx = np.arange(out.size)
    bad = ~ok
    out[bad] = np.interp(idx[bad], idx[ok], out[ok])
    if edges == "zero":
        out[: np.argmax(ok)] = 0.0
        out[out.size - np.argmax(ok[::-1]) :] = 0.0
    return out


def sample_linear(x: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """``x`` linearly interpolated at fractional sample ``positions`` (0 is the first sample).

    NaN where a position lies outside [0, n - 1] or where an absent (NaN)
    sample would get a non-zero interpolation weight: a position exactly on a
    present sample is that sample, whatever its neighbours hold.
    """
    n = x.size
    valid = ~np.isnan(x)
    filled = np.where(valid, x, 0.0)
    p = np.asarray(positions, dtype=float)
    inside = (p >= 0.0) & (p <= n - 1)
    pc = np.clip(p, 0.0, n - 1)
    i0 = np.minimum(np.floor(pc).astype(np.intp), n - 2 if n > 1 else 0)
    frac = pc - i0
    i1 = np.minimum(i0 + 1, n - 1)
    out = (1.0 - frac) * filled[i0] + frac * filled[i1]
    ok = inside & (valid[i0] | (frac >= 1.0)) & (valid[i1] | (frac <= 0.0))
    out[~ok] = np.nan
    return out


def delay(x: np.ndarray, samples: float) -> np.ndarray:
    """``x`` moved later by ``samples`` (fractional): out[i] = x(i - samples), linear.

    ``out[i] = (1 - f) x[lo] + f x[hi]`` with ``lo = clip(i + m)``,
    ``hi = clip(lo + 1)``, both clipped to [0, n - 1], ``m = floor(-samples)``
    and ``f = -samples - m``, the same for every sample. So beyond the record
    the output is constant: ``x[-1]`` after it, ``(1 - f) x[0] + f x[1]``
    before it. A NaN spreads to both output samples it touches, even with
    f = 0 (0 * NaN is NaN): check the result with ``np.isfinite``. Built from
    slices, not gathered indices.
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


def delay_mask(mask: np.ndarray, samples: float) -> np.ndarray:
    """A mask moved later by ``samples``: out[i] = mask[clip(rint(i - samples))], ends held."""
    k = np.clip(np.rint(np.arange(mask.size) - samples).astype(int), 0, mask.size - 1)
    return mask[k]


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """The maximal runs ``[start, end)`` where ``mask`` is True, in order."""
    padded = np.concatenate([[False], np.asarray(mask, dtype=bool), [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))
