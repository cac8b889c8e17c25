"""Dynamic time warping of two records (seed §5.2.2, Eq. 5-1, Figs. 5-4/5-5).

``dtw`` with the local costs DTW (|x - y|), DDTW (squared difference of the
Keogh & Pazzani 2001 derivative estimates), ADTW (sum of the two normalised
costs) and MDTW (their element-wise product), one banded dynamic programme in
O(n w) memory; ``warp_to`` maps a record onto the reference's time axis and
``warping_amount`` is W = K / (n + m). NaN marks an absent sample.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pipeline.timebase.correlation import as_record

__all__ = [
    "DTW_METHODS",
    "LocalCost",
    "WarpingPath",
    "dtw",
    "keogh_derivative",
    "sakoe_chiba_band",
    "warp_to",
    "warping_amount",
]

DTW_METHODS = ("dtw", "ddtw", "adtw", "mdtw")
"""Local costs ``dtw`` accepts by name (seed §5.2.2)."""

# Rows of a callable local cost evaluated at once: big enough to vectorise,
# small enough that the block (rows x band width floats) stays a few MB.
_DTW_BLOCK_ROWS = 256


def keogh_derivative(x: np.ndarray) -> np.ndarray:
    """Derivative estimate of Keogh & Pazzani (2001), per sample (seed §5.2.2, DDTW).

    D[i] = ((x[i] - x[i-1]) + (x[i+1] - x[i-1]) / 2) / 2 for 0 < i < n-1: the
    mean of the backward difference and the central difference, which they
    found more robust to outliers than either. The first and last estimates
    copy their neighbours. Units of x per sample; NaN next to absent samples.
    """
    x = as_record(x, "x", min_len=3)
    d = np.empty_like(x)
    d[1:-1] = ((x[1:-1] - x[:-2]) + 0.5 * (x[2:] - x[:-2])) / 2.0
    d[0], d[-1] = d[1], d[-2]
    return d


def sakoe_chiba_band(n: int, m: int, window_samples: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Columns lo[i]..hi[i] (inclusive) of row i inside a Sakoe-Chiba band (Sakoe & Chiba 1978).

    The band holds the cells within ``window_samples`` columns of the straight
    line from (0, 0) to (n-1, m-1); for n = m that is |i - j| <= w. ``None``
    means no band (every cell). Raises ValueError when the band is too narrow
    for a path to get from corner to corner.
    """
    if n < 2 or m < 2:
        raise ValueError(f"DTW needs at least 2 samples in each record, got n={n}, m={m}.")
    if window_samples is None:
        return np.zeros(n, dtype=np.intp), np.full(n, m - 1, dtype=np.intp)
    w = int(window_samples)
    if w != window_samples or w < 0:
        raise ValueError(f"window_samples must be a whole number >= 0, got {window_samples!r}.")
    centre = np.arange(n) * ((m - 1) / (n - 1))
    # A hair of slack keeps exact band edges (e.g. |i - j| = w) inside despite rounding.
    lo = np.maximum(0, np.ceil(centre - w - 1e-9)).astype(np.intp)
    hi = np.minimum(m - 1, np.floor(centre + w + 1e-9)).astype(np.intp)
    if np.any(lo[1:] > hi[:-1] + 1):
        need = math.ceil(((m - 1) / (n - 1) - 1) / 2)
        raise ValueError(
            f"window_samples={w} is too narrow for records of {n} and {m} samples: "
            f"no warping path fits; use at least {need}."
        )
    return lo, hi


@dataclass(frozen=True)
class WarpingPath:
    """An optimal warping path (seed §5.2.2).

    ``i``, ``j`` (K,): matched sample indices of the reference and the record,
    from (0, 0) to (n-1, m-1), each step (+1, +1), (+1, 0) or (0, +1);
    ``cost``: sum of the local cost along the path (DTW/DDTW/ADTW/MDTW costs
    are dimensionless, see ``dtw``); ``n``, ``m``: the two lengths.
    """

    i: np.ndarray
    j: np.ndarray
    cost: float
    n: int
    m: int

    @property
    def warping_amount(self) -> float:
        """W = K / (n + m), seed Eq. 5-1 (0.5 for the diagonal of equal lengths)."""
        return self.i.size / (self.n + self.m)


def warping_amount(path: WarpingPath) -> float:
    """Warping amount W = K / (n + m) of a path, seed Eq. 5-1."""
    return path.warping_amount


LocalCost = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""A local cost: given broadcastable index arrays (i, j), returns cost >= 0 per cell."""


class _Cost:
    """Local cost of a named method, normalised over the band (see ``dtw``).

    ``args`` is what the kernels take: (code, x, y, dx, dy, mean E, mean D,
    cost of a cell with an absent sample).
    """

    def __init__(self, x: np.ndarray, y: np.ndarray, method: str, lo: np.ndarray, hi: np.ndarray):
        from pipeline.seedrepro import dtw_kernels as kernels  # numba, loaded on first use

        code = DTW_METHODS.index(method)
        dx, dy = keogh_derivative(x), keogh_derivative(y)
        count, sum_e, sum_d, sum_ed = kernels.band_sums(code, x, y, dx, dy, lo, hi)
        if count == 0:
            raise ValueError("The two records share no valid samples inside the band.")
        # Mean over the band: the cells a path can visit. A mean, not a max, so a
        # single spike (a knock, a catch-up burst) cannot shrink every other cell.
        mean_e, mean_d, mean_ed = sum_e / count, sum_d / count, sum_ed / count
        tiny = np.finfo(float).tiny
        norm_e, norm_d = max(mean_e, tiny), max(mean_d, tiny)
        missing = {
            "dtw": 1.0 if mean_e > 0 else 0.0,
            "ddtw": 1.0 if mean_d > 0 else 0.0,
            "adtw": float(mean_e > 0) + float(mean_d > 0),
            "mdtw": mean_ed / norm_e / norm_d,
        }[method]
        self.args = (code, x, y, dx, dy, norm_e, norm_d, missing)


def _band_blocks(lo: np.ndarray, hi: np.ndarray, m: int):
    """Yield (i (r,1), j (r,W), inside (r,W)) for blocks of rows of the band."""
    n = lo.size
    width = int(np.max(hi - lo)) + 1
    cols = np.arange(width)
    for i0 in range(0, n, _DTW_BLOCK_ROWS):
        i1 = min(n, i0 + _DTW_BLOCK_ROWS)
        rows = np.arange(i0, i1)[:, None]
        j = lo[i0:i1, None] + cols
        inside = j <= hi[i0:i1, None]
        yield rows, np.minimum(j, m - 1), inside


def dtw(
    reference: np.ndarray,
    record: np.ndarray,
    *,
    method: str | LocalCost = "mdtw",
    window_samples: int | None = None,
) -> WarpingPath:
    """Optimal warping path between two records (seed §5.2.2; Sakoe & Chiba 1978).

    The dynamic programme D[i, j] = c[i, j] + min(D[i-1, j-1], D[i-1, j],
    D[i, j-1]) runs inside a Sakoe-Chiba band of half-width ``window_samples``
    (``sakoe_chiba_band``; None: no band) and only ever holds two rows of D and
    the band of int8 back-pointers: memory O(n w), never an n x m array.

    Local costs (``method``):

    - ``"dtw"``: E = |x_i - y_j| (Euclidean in 1-D);
    - ``"ddtw"``: D = (x'_i - y'_j)^2 with the Keogh & Pazzani derivative
      (``keogh_derivative``);
    - ``"adtw"``: E/mean(E) + D/mean(D) (seed: "add ... two normalized
      distance matrices");
    - ``"mdtw"``: (E/mean(E)) * (D/mean(D)), element-wise (seed: "element-wise
      multiply"), the seed's choice;
    - a callable ``cost(i, j)`` returning the cost of cells (i, j) for
      broadcastable index arrays.

    "Normalised" means divided by the mean over the valid cells of the band:
    each matrix then averages 1 where a path can go, so in ADTW neither term
    outweighs the other because of its units (m/s^2 against (m/s^2)^2 per
    sample^2), and a single spike cannot squash the rest as a max would. The
    scaling does not move a DTW, DDTW or MDTW path (a positive factor on every
    cell), it only makes their costs comparable. A cell with an absent (NaN)
    sample costs the band mean of the method's cost.

    The programme is compiled (numba, ``pipeline.seedrepro.dtw_kernels``): a loop
    over the band's cells that numpy can only express with a Python loop per
    row. The first call in a process loads numba and the kernels from its
    on-disk cache (compiles them if there is none). A named method's cost
    is computed cell by cell from the records inside that loop, so no cost
    matrix is ever stored; a callable is evaluated on blocks of
    ``_DTW_BLOCK_ROWS`` rows. D is summed in the recurrence's own order (no
    rearranged prefix sums), so given the same cell costs it is the textbook
    full-matrix programme's to the last bit and exact ties are broken as
    there: the diagonal first, then the vertical step.
    """
    from pipeline.seedrepro import dtw_kernels as kernels  # numba, loaded on first use

    x = np.ascontiguousarray(as_record(reference, "reference", min_len=3))
    y = np.ascontiguousarray(as_record(record, "record", min_len=3))
    n, m = x.size, y.size
    lo, hi = sakoe_chiba_band(n, m, window_samples)
    width_max = int(np.max(hi - lo)) + 1
    pointers = np.empty((n, width_max), dtype=np.int8)
    acc = np.empty((2, width_max))
    if callable(method):
        given_args = (kernels.GIVEN, x, y, x, y, 1.0, 1.0, 0.0)
        for rows, j, inside in _band_blocks(lo, hi, m):
            block = np.ascontiguousarray(method(rows, j), dtype=float)
            if block.shape != j.shape or not np.all(
                np.isfinite(block[inside]) & (block[inside] >= 0)
            ):
                raise ValueError("The local cost must return finite values >= 0 for every cell.")
            kernels.fill_band(given_args, block, lo, hi, int(rows[0, 0]), int(rows[-1, 0]) + 1, acc,
                       pointers)  # fmt: skip
        ii, jj = kernels.backtrack(pointers, lo, n, m)
        return WarpingPath(ii, jj, float(np.sum(method(ii, jj))), n, m)
    if method not in DTW_METHODS:
        raise ValueError(f"method must be one of {DTW_METHODS} or a callable, got {method!r}.")
    cost = _Cost(x, y, method, lo, hi)
    kernels.fill_band(cost.args, kernels.NO_BLOCK, lo, hi, 0, n, acc, pointers)
    ii, jj = kernels.backtrack(pointers, lo, n, m)
    return WarpingPath(ii, jj, float(kernels.path_cost(cost.args, ii, jj)), n, m)


def warp_to(reference: np.ndarray, record: np.ndarray, path: WarpingPath) -> np.ndarray:
    """The record mapped onto the reference's time axis along a warping path.

    out[i] is the mean of the record's samples matched to reference sample i
    (absent samples left out; NaN if all of them are absent). ``reference`` only
    gives the output length and is checked against the path.
    """
    x = np.asarray(reference)
    y = as_record(record, "record")
    if x.ndim != 1 or x.size != path.n or y.size != path.m:
        raise ValueError(
            f"The path matches {path.n} to {path.m} samples, but the reference has "
            f"{x.size} and the record {y.size}."
        )
    vals = y[path.j]
    ok = ~np.isnan(vals)
    total = np.bincount(path.i[ok], weights=vals[ok], minlength=path.n)
    count = np.bincount(path.i[ok], minlength=path.n)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)
