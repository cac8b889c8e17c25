"""Floor consensus: a phone that disagrees with its floor mates is not measuring the floor.

Phones on one floor that stick to their desks read the same acceleration
(after synchronisation) up to their noise, scale errors and small timing
residuals. A sliding phone reads its friction plateau instead, and a phone
on a table that slides reads the table's. Phones with different friction
slide at different instants, so at most instants most of a floor's phones
stick, and the odd one out is visible without any model of friction. This
catches what a per-phone slip detector misses (a plateau mixed with sticking
peaks, a table sliding under a sticking phone).

At each instant, among the floor's usable phones: take their mean; if the
phone furthest from it (in units of its tolerance) is beyond tolerance, drop
it and repeat while at least three phones remain. With two phones left that
disagree, neither can be trusted: both are dropped (the floor is then
bridged, :mod:`pipeline.bridge`). The tolerance is ``k_sigma`` combined noise
sigmas plus ``relative`` of the consensus value (scale errors, timing
residuals) plus ``floor_m_s2``.

Corroboration (RELIABILITY_TESTS E5, bench/sybil.py):

- The mean weighs every phone the same (``weight_cap_quantile`` 0). The
  noise variances are what the phones themselves supply; with
  inverse-variance weights two phones that report (or fake) quiet sensors
  can outweigh three honest floor mates, which are then dropped as the
  outliers (docs/design-notes.md). With equal weights the floor's honest
  phones keep the consensus unless the phones that agree with each other
  outnumber them.
- A phone that disagrees on more than ``window_fraction`` of a ``window_s``
  window is dropped for that whole window: its samples that happen to fall
  inside the tolerance (a fake sine near its zero crossings) would otherwise
  feed the fusion, biased the fake's way, sample after sample.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import binary_dilation, maximum_filter1d, uniform_filter1d

K_SIGMA = 4.0
RELATIVE = 0.08
FLOOR_M_S2 = 0.25
DILATION_S = 0.015
WEIGHT_CAP_QUANTILE = 0.0
WINDOW_S = 1.0
WINDOW_FRACTION = 0.25


@dataclass(frozen=True)
class ConsensusParams:
    """Tolerance of the floor consensus (see module docstring)."""

    k_sigma: float = K_SIGMA
    relative: float = RELATIVE
    floor_m_s2: float = FLOOR_M_S2
    dilation_s: float = DILATION_S
    weight_cap_quantile: float | None = WEIGHT_CAP_QUANTILE
    """A phone's weight is capped at this (lower) quantile of its live floor mates' weights
    at each instant: 0 (default) weighs every phone the same, 1 or None leaves plain
    inverse-variance weights."""
    window_s: float = WINDOW_S
    window_fraction: float = WINDOW_FRACTION
    """A phone that disagrees on more than ``window_fraction`` of a ``window_s`` window is
    dropped for that whole window (:func:`_persistent`); a fraction >= 1 turns it off."""


def disagreeing(
    acc_m_s2: np.ndarray,
    usable: np.ndarray,
    noise_sigma_m_s2: np.ndarray,
    fs: float,
    params: ConsensusParams = ConsensusParams(),
) -> np.ndarray:
    """(n, m) True where a phone disagrees with its floor mates (one floor's phones).

    ``acc_m_s2`` (n, m) the floor's phones on a common grid; ``usable`` (n, m)
    samples eligible at all; ``noise_sigma_m_s2`` (m,) each phone's noise.
    """
    acc = np.asarray(acc_m_s2, dtype=float)
    live = np.asarray(usable, dtype=bool) & np.isfinite(acc)
    sigma = np.asarray(noise_sigma_m_s2, dtype=float)
    n, m = acc.shape
    out = np.zeros((n, m), dtype=bool)
    if m < 2:
        return out
    x = np.nan_to_num(acc)
    w = 1.0 / sigma**2
    cap_q = params.weight_cap_quantile
    if cap_q is not None and not 0.0 <= cap_q <= 1.0:
        raise ValueError(f"weight_cap_quantile must be in [0, 1] or None, got {cap_q}")
    for _ in range(m - 1):
        weights = np.where(live, w, 0.0)
        if cap_q is not None:
            weights = np.minimum(weights, _weight_cap(w, live, cap_q)[:, None])
        total = weights.sum(axis=1)
        count = live.sum(axis=1)
        mean = (weights * x).sum(axis=1) / np.maximum(total, 1e-300)
        tol = params.k_sigma * np.sqrt(sigma**2 + 1.0 / np.maximum(total, 1e-300)[:, None])
        tol = tol + params.relative * np.abs(mean)[:, None] + params.floor_m_s2
        score = np.where(live, np.abs(x - mean[:, None]) / tol, 0.0)
        worst = np.argmax(score, axis=1)
        bad = score[np.arange(n), worst] > 1.0
        if not bad.any():
            break
        many = bad & (count >= 3)
        out[np.flatnonzero(many), worst[many]] = True
        live[np.flatnonzero(many), worst[many]] = False
        pair = bad & (count == 2)
        out[pair] |= live[pair]
        live[pair] = False
    out = _persistent(out, np.asarray(usable, dtype=bool) & np.isfinite(acc), fs, params)
    dilation = round(params.dilation_s * fs)
    if dilation > 0:
        out = binary_dilation(out, structure=np.ones((3, 1), bool), iterations=dilation)
    return out


def _weight_cap(w: np.ndarray, live: np.ndarray, q: float) -> np.ndarray:
    """(n,) per instant, the live phones' weight of rank ``floor(q (count - 1))`` in
    increasing order (the lower ``q``-quantile: ``q = 0`` is the smallest weight, so every
    phone weighs the same); ``inf`` where no phone is live."""
    ranked = np.sort(np.where(live, w[None, :], np.inf), axis=1)
    count = live.sum(axis=1)
    rank = np.floor(q * np.maximum(count - 1, 0)).astype(int)
    return ranked[np.arange(ranked.shape[0]), rank]


def _persistent(out: np.ndarray, eligible: np.ndarray, fs: float, p: ConsensusParams) -> np.ndarray:
    """``out`` plus every window of ``window_s`` in which a phone disagreed on more than
    ``window_fraction`` of its eligible samples: there it is not measuring the floor at all,
    and its samples that happen to fall inside the tolerance (a fake sine near its zero
    crossings) must not leak into the fusion."""
    width = round(p.window_s * fs)
    if width < 2 or p.window_fraction >= 1.0:
        return out
    bad = uniform_filter1d(out.astype(float), width, axis=0, mode="constant")
    seen = uniform_filter1d(eligible.astype(float), width, axis=0, mode="constant")
    hot = bad > p.window_fraction * np.maximum(seen, 1e-12)
    # every sample of a window centred on a hot sample
    return out | (maximum_filter1d(hot.astype(np.uint8), width, axis=0, mode="constant") > 0)


def dissenters(
    floors: Sequence[int], outvoted_share: Sequence[float], max_share: float
) -> list[int]:
    """Indices of the phones to reject for being outvoted by their floor mates.

    A phone its floor mates outvoted on more than ``max_share`` of the shaking is not
    measuring the floor: a slide the detector missed, a table sliding under it, or a
    fake. The consensus already drops its disagreeing samples, but the rest are suspect
    too: a fake sine sits inside the tolerance near its zero crossings and would bias
    the fusion its way, sample after sample (bench/sybil.py). It is rejected only where
    at least two of its floor mates stay within the share, so a floor is never emptied
    by its own disagreement (that floor is *contested* instead,
    :func:`pipeline.tagging.contested_floors`).
    """
    out = []
    for f in sorted(set(floors)):
        members = [i for i, fl in enumerate(floors) if fl == f]
        bad = [i for i in members if outvoted_share[i] > max_share]
        if bad and len(members) - len(bad) >= 2:
            out.extend(bad)
    return sorted(out)
