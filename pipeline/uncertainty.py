"""The 90 % band around each story's peak drift, and the noise's lift of a peak.

What the estimate's own data can show (:func:`bootstrap_band`: phones drawn again and
their clocks jittered; :func:`widen_for_corner`: the high-pass's choice), what it
cannot (:func:`with_model_error`, :func:`with_restoration_error`: calibrated fractions
in quadrature) and the bias the phones' noise gives a peak (:func:`noise_peak_bias`).
Bands are offsets from the point estimate, (stories,) each.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np
from scipy import stats

from pipeline import arrays, bridge, drift, integrate, shear
from pipeline.config import ChainConfig, DriftSettings
from pipeline.displacement import Integration, peak_story_drift
from pipeline.floors import Columns, covered, quiet_outside, unbridged_in_window
from pipeline.noise_draws import NOISE_DRAWS_FS_HZ, noise_disp_draws

NOISE_RISE_QUANTILE = 0.95
"""The quantile of the noise-only rise that a softer corner must beat (:func:`widen_for_corner`)."""


class Band(NamedTuple):
    """Offsets of the band's edges from the point estimate: ``low`` <= 0 <= ``high``."""

    low: np.ndarray
    high: np.ndarray


def bootstrap_band(
    columns: Columns,
    outvoted_share: np.ndarray,
    measured: np.ndarray,
    plan: Integration,
    cfg: ChainConfig,
) -> Band | None:
    """Per-story band of the peak drift over phone resamples and clock jitter.

    Each replicate draws every measured floor's phones with replacement (those
    the consensus outvoted on over ``drift.max_outvoted_fraction`` of the window,
    ``outvoted_share`` (k,), are left out unless that leaves none: a few fakes must
    not widen the band to another tag), jitters every phone's clock by its
    offset sd, fuses by the inverse-variance mean (seed Eq. 5-7; the Kalman
    filter's weighting without its smoothing, cheap enough to repeat), bridges
    (without the neighbours' shape), drops a floor the draw left short of the
    estimate's coverage rule (:func:`pipeline.floors.covered`), and integrates as the
    estimate does (``plan``; a draw that lost a floor is integrated without the height
    filter, the wider way). The band is the replicate quantiles re-centred on the
    replicates' median, so the fusion difference does not shift it. None with fewer
    than 2 replicates or 2 measured floors.
    """
    params = cfg.drift
    n_rep = int(params.band_replicates)
    heights, fs, window = plan.heights_m, plan.fs, plan.window
    acc, usable, noise_var = columns.acc_m_s2, columns.usable, columns.noise_var
    if n_rep < 2 or measured.sum() < 2:
        return None
    rng = np.random.default_rng(params.band_seed)
    sd = columns.offset_sd_s
    w = slice(window.start, window.end)
    kept = {}
    for f in np.flatnonzero(measured):
        members = np.flatnonzero(columns.floors == f)
        leaned_on = members[outvoted_share[members] <= params.max_outvoted_fraction]
        kept[f] = leaned_on if leaned_on.size else members
    quiet = columns.quiet_edges(heights.size + 1)
    peaks = np.full((n_rep, heights.size), np.nan)
    for b in range(n_rep):
        floor_acc = np.zeros((acc.shape[0], heights.size + 1))
        drawn = measured.copy()  # the floors this draw still measures
        for f in np.flatnonzero(measured):
            members = kept[f]
            pick = rng.choice(members, size=members.size, replace=True)
            shift_samples = rng.standard_normal(pick.size) * sd[pick] * fs
            a = np.column_stack(
                [arrays.delay(acc[:, i], s) for i, s in zip(pick, shift_samples, strict=True)]
            )
            u = np.column_stack(
                [
                    arrays.delay_mask(usable[:, i], s)
                    for i, s in zip(pick, shift_samples, strict=True)
                ]
            )
            u &= np.isfinite(a)  # a shift next to a gap interpolates into it
            wts = np.where(u, 1.0 / noise_var[pick], 0.0)
            total = wts.sum(axis=1)
            observed = total > 0
            mean = np.where(
                observed, (wts * np.nan_to_num(a)).sum(axis=1) / np.maximum(total, 1e-300), 0.0
            )
            if quiet[f]:
                mean, observed = quiet_outside(mean, observed)
            floor_acc[:, f], report = bridge.bridge_floor(
                mean, observed, a, u, fs, max_bridge_s=cfg.bridge.max_bridge_s
            )
            # a draw that left the floor too little (say, one sliding phone three
            # times) is a floor without data, as it would be for the estimate
            if not covered(float(observed[w].mean()), unbridged_in_window(report, window), params):
                drawn[f] = False
        if drawn.sum() < 2:
            continue
        peaks[b] = peak_story_drift(floor_acc, drawn, plan)
    level = params.band_level
    lo_q, hi_q = (1 - level) / 2, 1 - (1 - level) / 2
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: unknown stories
        med = np.nanmedian(peaks, axis=0)
        low = np.nanquantile(peaks, lo_q, axis=0) - med
        high = np.nanquantile(peaks, hi_q, axis=0) - med
    return Band(low, high)


def widen_for_corner(
    band: Band | None,
    peak: np.ndarray,
    floor_acc: np.ndarray,
    measured: np.ndarray,
    plan: Integration,
    cfg: ChainConfig,
) -> Band | None:
    """Add the high-pass's own uncertainty to the band.

    The corner trades noise against low-frequency drift (a yielded story's
    residual drift sits there). The peaks recomputed with a lower corner
    (``integrate.band_corner_fraction`` of it) bound how much the filter may be
    hiding, and the band reaches out to them where the rise is more than the phones'
    noise alone gives (:func:`noise_only_rise`): the extra band's noise grows as
    f^-4 in displacement, and on its own it would double the bands of a tall green
    building's stories.
    """
    corner = plan.corner_hz
    if corner is None or band is None or measured.sum() < 2:
        return band
    softer_corner = max(cfg.integrate.band_corner_fraction * corner, integrate.CORNER_BOUNDS_HZ[0])
    softer = peak_story_drift(floor_acc, measured, plan.with_corner(softer_corner)) - peak
    noise = noise_only_rise(measured, plan, softer_corner, cfg)
    softer = np.where(softer > noise, softer, 0.0)
    low, high = band
    with np.errstate(invalid="ignore"):
        return Band(np.fmin(low, softer), np.fmax(high, softer))


def noise_drift_draws(
    measured: np.ndarray, plan: Integration, corners: tuple[float, ...]
) -> np.ndarray:
    """(draws, corners, samples, stories): drift ratios of the phones' noise alone.

    :func:`noise_disp_draws` through the estimate's height filter (``plan.height``, when
    given), floors without data filled over height.
    """
    draws = noise_disp_draws(
        plan.still_acc_m_s2, measured, plan.window, plan.fs, corners, plan.settings.band_seed
    )
    if plan.height is not None:
        draws = plan.height.apply(draws)
    heights = plan.heights_m
    disp = np.full((*draws.shape[:3], measured.size), np.nan)
    disp[..., np.flatnonzero(measured)] = draws
    out = np.empty((*draws.shape[:3], heights.size))
    for b in range(draws.shape[0]):
        for c in range(draws.shape[1]):
            filled = drift.fill_missing_floors(disp[b, c], measured, heights)
            out[b, c] = drift.story_drift_ratios(filled.disp_m, heights)
    return out


def noise_only_rise(
    measured: np.ndarray,
    plan: Integration,
    softer_corner: float,
    cfg: ChainConfig,
) -> np.ndarray:
    """Per story, the ``NOISE_RISE_QUANTILE`` over noise draws (:func:`noise_drift_draws`)
    of how much the softer corner raises the peak drift ratio of noise alone."""
    draws = noise_drift_draws(measured, plan, (plan.corner_hz, softer_corner))
    peaks = np.max(np.abs(draws), axis=2)
    return np.quantile(peaks[:, 1] - peaks[:, 0], NOISE_RISE_QUANTILE, axis=0)


def noise_peak_bias(idr: np.ndarray, measured: np.ndarray, plan: Integration) -> np.ndarray:
    """Per story, how far the phones' noise lifts the peak drift ratio (>= 0).

    A peak of |signal + noise| sits above the signal's peak on average, by a share
    that matters where the drift noise is a sizeable part of a story's peak (a tall
    green building; docs/design-notes.md). The bias is estimated
    the bootstrap's way, with the estimate ``idr`` (samples, stories) standing in for
    the truth: the mean over noise draws (:func:`noise_drift_draws`, at the estimate's
    corner) of peak(estimate + noise) less peak(estimate), both at the draws' rate.
    Zero where ``drift.noise_bias_correction`` is off or there is no corner.
    """
    heights, fs = plan.heights_m, plan.fs
    if plan.corner_hz is None or not plan.settings.noise_bias_correction or measured.sum() < 2:
        return np.zeros(heights.size)
    draws = noise_drift_draws(measured, plan, (plan.corner_hz,))[:, 0]
    at = np.minimum(np.rint(np.arange(draws.shape[1]) * fs / NOISE_DRAWS_FS_HZ), len(idr) - 1)
    estimate = idr[at.astype(int)]
    lifted = np.max(np.abs(estimate[None] + draws), axis=1).mean(axis=0)
    with np.errstate(invalid="ignore"):
        return np.maximum(lifted - drift.peak_abs(estimate), 0.0)


def with_model_error(band: Band | None, peak: np.ndarray, settings: DriftSettings) -> Band | None:
    """Add, in quadrature, the error that resampling the phones cannot see.

    The bootstrap draws phones and clocks; it cannot see what every phone of a floor
    shares, nor the model's own error: the floor's time base against the others
    (the cross-floor sync is a model fit), the floor average of the phones' scale
    errors (0.8-2.2 % each, seed Eq. 3-11), the equal floor masses of step 5b, the
    shapes the bridges guess. ``drift.model_error_fraction`` is that error's
    relative sd (its calibration: bench/results/assess.md).
    """
    fraction = settings.model_error_fraction
    if band is None or not fraction:
        return band
    z = float(stats.norm.ppf(0.5 + settings.band_level / 2))
    extra = z * fraction * peak
    low, high = band
    return Band(-np.hypot(low, extra), np.hypot(high, extra))


def with_restoration_error(
    band: Band | None,
    peak: np.ndarray,
    restored: shear.Restored | None,
    yellow_limit: float,
    settings: DriftSettings,
) -> Band | None:
    """Add step 5b's own error to the bands of the stories it restored, once the building
    has been shaken past damage onset (its largest estimated story drift at or over the
    structure type's yellow limit).

    ``drift.restore_error_quantiles`` are 5 % / 95 % quantiles q of step 5b's relative
    error on perfect floor records past the yellow limit (bench/restore_error.py, on
    records and buildings bench/assess.py never uses). They bound the truth at
    peak / (1 + q): the band's high edge reaches out by peak (1 / (1 + q05) - 1) and its
    low edge by peak (1 - 1 / (1 + q95)), each in quadrature with what the band holds.
    """
    q05, q95 = settings.restore_error_quantiles
    if band is None or restored is None or not np.any(np.isfinite(peak)):
        return band
    if np.nanmax(peak) < yellow_limit:
        return band
    up = np.where(restored.applied, (1.0 / (1.0 + q05) - 1.0) * peak, 0.0)
    down = np.where(restored.applied, (1.0 - 1.0 / (1.0 + q95)) * peak, 0.0)
    low, high = band
    return Band(-np.hypot(low, down), np.hypot(high, up))
