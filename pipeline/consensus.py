"""Floor consensus: a phone that disagrees with its floor mates is not measuring the floor.

Phones on one floor that stick to their desks read the same acceleration
(after synchronisation) up to their noise, scale errors and small timing
residuals. A sliding phone reads its friction plateau instead, and a phone
on a table that slides reads the table's. Phones with different friction
slide at different instants, so at most instants most of a floor's phones
stick, and the odd one out is visible without any model of friction. This
catches what a per-phone slip detector misses (a plateau mixed with sticking
peaks, a table sliding under a sticking phone).

At each instant, among the floor's usable phones: take the inverse-variance
mean; if the phone furthest from it (in units of its tolerance) is beyond
tolerance, drop it and repeat while at least three phones remain. With two
phones left that disagree, neither can be trusted: both are dropped (the
floor is then bridged, :mod:`pipeline.bridge`). The tolerance is
``k_sigma`` combined noise sigmas plus ``relative`` of the consensus value
(scale errors, timing residuals) plus ``floor_m_s2``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import binary_dilation

K_SIGMA = 4.0
RELATIVE = 0.08
FLOOR_M_S2 = 0.25
DILATION_S = 0.015


@dataclass(frozen=True)
class ConsensusParams:
    """Tolerance of the floor consensus (see module docstring)."""

    k_sigma: float = K_SIGMA
    relative: float = RELATIVE
    floor_m_s2: float = FLOOR_M_S2
    dilation_s: float = DILATION_S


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
    for _ in range(m - 1):
        weights = np.where(live, w, 0.0)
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
    dilation = round(params.dilation_s * fs)
    if dilation > 0:
        out = binary_dilation(out, structure=np.ones((3, 1), bool), iterations=dilation)
    return out
