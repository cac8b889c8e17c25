"""The building's grid: one sample clock for every phone, after its clock offset."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import binary_dilation

from pipeline.config import ChainConfig
from pipeline.preprocess import PreparedPhone


@dataclass(frozen=True)
class PhoneClock:
    """One phone's clock against the building time base: building time = own time -
    ``offset_s``, with its sd (s); ``trusted`` when the phone's own clock agreed with it.

    ``reanchored_s`` / ``modal_delay_s``: the shifts that re-anchoring and step 4b applied
    (None when they did not touch this phone); ``note``: why the sync did not run."""

    offset_s: float = 0.0
    offset_sd_s: float = 0.0
    trusted: bool = True
    reanchored_s: float | None = None
    modal_delay_s: float | None = None
    note: str | None = None


@dataclass(frozen=True)
class GridColumn:
    """One phone on the building grid: ``acc_m_s2`` (n,) its denoised x less the pre-event
    mean, NaN where it holds no data; ``valid`` (n,); ``sliding`` (n,) its slip mask widened
    by ``slip.fusion_dilation_s``; ``noise_var`` its x noise variance, (m/s^2)^2."""

    acc_m_s2: np.ndarray
    valid: np.ndarray
    sliding: np.ndarray
    noise_var: float


def building_grid(phones: list[tuple[PreparedPhone, PhoneClock]], fs: float) -> tuple[float, int]:
    """Grid start (s after the epoch) and length covering every phone on building time."""
    starts = [p.own.t0_s - c.offset_s for p, c in phones]
    ends = [p.own.time_s[-1] - c.offset_s for p, c in phones]
    t0 = math.floor(min(starts) * fs) / fs
    return t0, math.floor((max(ends) - t0) * fs) + 1


def to_building_grid(
    phone: PreparedPhone,
    clock: PhoneClock,
    slip_mask: np.ndarray,
    t0: float,
    n: int,
    fs: float,
    cfg: ChainConfig,
) -> GridColumn:
    """Move the phone's denoised x and slip mask onto the building grid (linear interpolation
    of its own-clock record; a sample is valid where both neighbours are)."""
    own = phone.own
    own_t = own.time_s
    target = t0 + np.arange(n) / fs + clock.offset_s  # building grid in the phone's clock
    x = phone.denoised_m_s2[:, 0] - phone.grid.pre_mean_m_s2[0]
    inside = (target >= own_t[0]) & (target <= own_t[-1])
    pos = np.clip((target - own_t[0]) * fs, 0, own_t.size - 1)
    lo = np.floor(pos).astype(int)
    hi = np.minimum(lo + 1, own_t.size - 1)
    frac = pos - lo
    valid = inside & own.valid[lo] & own.valid[hi]
    acc = np.where(valid, (1 - frac) * np.nan_to_num(x[lo]) + frac * np.nan_to_num(x[hi]), np.nan)
    dilation = max(0, round(cfg.slip.fusion_dilation_s * fs))
    mask = slip_mask if dilation == 0 else binary_dilation(slip_mask, iterations=dilation)
    sliding = mask[np.rint(pos).astype(int)] & inside
    still_x = phone.still_denoised_m_s2[:, 0] - phone.grid.pre_mean_m_s2[0]
    return GridColumn(acc, valid, sliding, float(np.nanvar(still_x)))
