"""Compiled kernels of the banded dynamic time warping in ``pipeline.seedrepro.dtw.dtw``.

The programme is a loop over the cells of a Sakoe-Chiba band (Sakoe & Chiba
1978) with the local costs of seed §5.2.2 (DTW, DDTW, ADTW, MDTW) computed
cell by cell: numpy can express it only with a Python loop per row, so it is
compiled with numba. A module of its own so that importing
``pipeline.seedrepro.dtw`` does not load numba and LLVM (about
0.1 s and 110 MiB); ``dtw`` imports it on its first call.

Method codes: ``DTW, DDTW, ADTW, MDTW`` index ``pipeline.seedrepro.dtw.DTW_METHODS``;
``GIVEN``: the costs are passed in, block by block (a callable cost).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import numba
import numpy as np

DTW, DDTW, ADTW, MDTW = range(4)
GIVEN = -1
NO_BLOCK = np.empty((0, 0))
"""The ``given`` argument of ``fill_band`` for a named method."""

# Back-pointer codes.
_DIAG, _UP, _LEFT = 0, 1, 2

_log = logging.getLogger(__name__)
UNCACHED: list[str] = []
"""Kernels numba could not cache on disk (no writable directory)."""


def compiled(fn: Callable) -> Callable:
    """``fn`` compiled by numba, its machine code cached on disk between processes.

    numba caches next to this file or, where that is read-only, in the user's
    cache directory (``NUMBA_CACHE_DIR`` overrides both). With neither
    writable it cannot cache at all: then each process compiles the kernels on
    their first call (about 2 s, once per process) and one warning says so.
    """
    try:
        return numba.njit(cache=True)(fn)
    except RuntimeError as exc:  # numba: "cannot cache function ...: no locator available"
        if not UNCACHED:
            _log.warning("DTW kernels are compiled in every process, not cached: %s", exc)
        UNCACHED.append(fn.__name__)
        return numba.njit(fn)


@compiled
def _raw_cost(code, x, y, dx, dy, i, j):
    """(E, D) of cell (i, j), the one ``code`` does not use 0; NaN at an absent sample."""
    e = abs(x[i] - y[j]) if code != DDTW else 0.0
    d = (dx[i] - dy[j]) ** 2 if code != DTW else 0.0
    return e, d


@compiled
def _cell_cost(code, x, y, dx, dy, mean_e, mean_d, missing, i, j):
    """Normalised local cost of cell (i, j) for a named method (see ``dtw``)."""
    e, d = _raw_cost(code, x, y, dx, dy, i, j)
    e, d = e / mean_e, d / mean_d
    if code == DTW:
        c = e
    elif code == DDTW:
        c = d
    elif code == ADTW:
        c = e + d
    else:
        c = e * d
    # A pair with an absent sample costs what an average cell does: no free
    # "highway" along a gap, no penalty that would push the path around it.
    return c if math.isfinite(c) else missing


@compiled
def _add(total, err, v):
    """One step of a compensated sum (Neumaier 1974): (total, err) plus v."""
    t = total + v
    if abs(total) >= abs(v):
        err += (total - t) + v
    else:
        err += (v - t) + total
    return t, err


@compiled
def band_sums(code, x, y, dx, dy, lo, hi):
    """Count, sum E, sum D and sum E*D over the band's cells where both are finite.

    Compensated sums: a running sum over millions of cells would lose digits,
    and the means scale the cost of every cell.
    """
    count = sum_e = sum_d = sum_ed = err_e = err_d = err_ed = 0.0
    for i in range(lo.size):
        for j in range(lo[i], hi[i] + 1):
            e, d = _raw_cost(code, x, y, dx, dy, i, j)
            if math.isfinite(e) and math.isfinite(d):
                count += 1.0
                sum_e, err_e = _add(sum_e, err_e, e)
                sum_d, err_d = _add(sum_d, err_d, d)
                sum_ed, err_ed = _add(sum_ed, err_ed, e * d)
    return count, sum_e + err_e, sum_d + err_d, sum_ed + err_ed


@compiled
def fill_band(cost, given, lo, hi, start, stop, acc, pointers):
    """Rows ``start``..``stop``-1 of D and of the back-pointers, in place.

    ``cost``: (code, x, y, dx, dy, mean E, mean D, cost of a cell with an absent
    sample) of a named method (``pipeline.seedrepro.dtw._Cost.args``),
    or code ``GIVEN``: the cell costs are ``given[i - start, j - lo[i]]``.
    ``acc`` (2, width) holds D of row i in ``acc[i % 2]`` (column j at j - lo[i]),
    so row i - 1 is there from the previous call. The additions and the order
    of the comparisons are the textbook recurrence's: ties prefer the diagonal,
    then the vertical step.
    """
    code = cost[0]
    for i in range(start, stop):
        cur = acc[i % 2]
        prev = acc[(i + 1) % 2]
        lo_i = lo[i]
        lo_p = lo[i - 1] if i > 0 else 0
        hi_p = hi[i - 1] if i > 0 else -1
        for k in range(hi[i] - lo_i + 1):
            j = lo_i + k
            c = given[i - start, k] if code == GIVEN else _cell_cost(*cost, i, j)
            if i == 0:  # row 0: only left moves from (0, 0)
                best = cur[k - 1] if k > 0 else 0.0
                step = _LEFT
            else:
                best = prev[j - 1 - lo_p] if lo_p <= j - 1 <= hi_p else np.inf
                step = _DIAG
                if lo_p <= j <= hi_p and prev[j - lo_p] < best:
                    best = prev[j - lo_p]
                    step = _UP
                if k > 0 and cur[k - 1] < best:
                    best = cur[k - 1]
                    step = _LEFT
            cur[k] = c + best
            pointers[i, k] = step


@compiled
def backtrack(pointers, lo, n, m):
    """Sample indices (i, j) of the path the back-pointers give, from (0, 0) to (n-1, m-1)."""
    ii = np.empty(n + m, dtype=np.intp)
    jj = np.empty(n + m, dtype=np.intp)
    i, j, k = n - 1, m - 1, 0
    while True:
        ii[k], jj[k] = i, j
        k += 1
        if i == 0 and j == 0:
            break
        step = pointers[i, j - lo[i]]
        if step == _DIAG:
            i, j = i - 1, j - 1
        elif step == _UP:
            i -= 1
        else:
            j -= 1
    return ii[:k][::-1].copy(), jj[:k][::-1].copy()


@compiled
def path_cost(cost, ii, jj):
    """Sum of a named method's local cost along a path."""
    total = 0.0
    for k in range(ii.size):
        total += _cell_cost(*cost, ii[k], jj[k])
    return total
