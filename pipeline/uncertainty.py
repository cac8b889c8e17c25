"""The 90 % band around each story's peak drift, and the noise's lift of a peak.

What the estimate's own data can show (:func:`bootstrap_band`: phones drawn again and
their clocks jittered; :func:`widen_for_corner`: the high-pass's choice), what it
cannot (:func:`with_model_error`, :func:`with_restoration_error`: calibrated fractions
in quadrature) and the bias the phones' noise gives a peak (:func:`noise_peak_bias`).
Bands are offsets from the point estimate, (stories,) each.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from scipy import stats

from pipeline import arrays, bridge, drift, integrate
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
    columns: Sequence[Columns],
    outvoted_share: np.ndarray,
    measured: np.ndarray,
    plans: Sequence[Integration],
    cfg: ChainConfig,
) -> Band | None:
    """Per-story band of the peak drift over phone resamples and clock jitter.

    ``columns`` and ``plans`` hold one entry per building axis (the phones' records along
    it and how they are integrated); a replicate draws the phones and their jitter once
    and uses the same draw on every axis, so the band is that of the drift vector's peak
    length. Each replicate draws every measured floor's phones with replacement (those
    the consensus outvoted on over ``drift.max_outvoted_fraction`` of the window,
    ``outvoted_share`` (k,), are left out unless that leaves none: a few fakes must
    not widen the band to another tag), jitters every phone's clock by its
    offset sd, fuses by the inverse-variance mean (seed Eq. 5-7; the Kalman
    filter's weighting without its smoothing, cheap enough to repeat), bridges
    (without the neighbours' shape), drops a floor the draw left short of the
    estimate's coverage rule (:func:`pipeline.floors.covered`) along any axis, and
    integrates as the estimate does (``plans``; a draw that lost a floor is integrated
    without the height filter, the wider way). The band is the replicate quantiles
    re-centred on the replicates' median, so the fusion difference does not shift it.
    None with fewer than 2 replicates or 2 measured floors.
    """
    params = cfg.drift
    n_rep = int(params.band_replicates)
    first = columns[0]
    heights, fs, window = plans[0].heights_m, plans[0].fs, plans[0].window
    usable = first.usable
    if n_rep < 2 or measured.sum() < 2:
        return None
    rng = np.random.default_rng(params.band_seed)
    sd = first.offset_sd_s
    w = slice(window.start, window.end)
    kept = {}
    for f in np.flatnonzero(measured):
        members = np.flatnonzero(first.floors == f)
        leaned_on = members[outvoted_share[members] <= params.max_outvoted_fraction]
        kept[f] = leaned_on if leaned_on.size else members
    quiet = first.quiet_edges(heights.size + 1)
    peaks = np.full((n_rep, heights.size), np.nan)
    n = first.acc_m_s2.shape[0]
    for b in range(n_rep):
        floor_acc = [np.zeros((n, heights.size + 1)) for _ in columns]
        drawn = measured.copy()  # the floors this draw still measures
        for f in np.flatnonzero(measured):
            members = kept[f]
            pick = rng.choice(members, size=members.size, replace=True)
            shift_samples = rng.standard_normal(pick.size) * sd[pick] * fs
            u_shifted = np.column_stack(
                [
                    arrays.delay_mask(usable[:, i], s)
                    for i, s in zip(pick, shift_samples, strict=True)
                ]
            )
            for axis, cols in enumerate(columns):
                a = np.column_stack(
                    [
                        arrays.delay(cols.acc_m_s2[:, i], s)
                        for i, s in zip(pick, shift_samples, strict=True)
                    ]
                )
                u = u_shifted & np.isfinite(a)  # a shift next to a gap interpolates into it
                floor_acc[axis][:, f], observed, report = _inverse_variance_floor(
                    a, u, cols.noise_var[pick], quiet[f], fs, cfg
                )
                # a draw that left the floor too little (say, one sliding phone three
                # times) is a floor without data, as it would be for the estimate
                if not covered(
                    float(observed[w].mean()), unbridged_in_window(report, window), params
                ):
                    drawn[f] = False
        if drawn.sum() < 2:
            continue
        peaks[b] = peak_story_drift(floor_acc, drawn, plans)
    level = params.band_level
    lo_q, hi_q = (1 - level) / 2, 1 - (1 - level) / 2
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: unknown stories
        med = np.nanmedian(peaks, axis=0)
        low = np.nanquantile(peaks, lo_q, axis=0) - med
        high = np.nanquantile(peaks, hi_q, axis=0) - med
    return Band(low, high)


def _inverse_variance_floor(
    a: np.ndarray, u: np.ndarray, noise_var: np.ndarray, quiet: bool, fs: float, cfg: ChainConfig
) -> tuple[np.ndarray, np.ndarray, bridge.BridgeReport]:
    """One floor of one bootstrap draw: the drawn phones' inverse-variance mean where any
    is usable, bridged; its observed samples and the bridge's report."""
    wts = np.where(u, 1.0 / noise_var, 0.0)
    total = wts.sum(axis=1)
    observed = total > 0
    mean = np.where(observed, (wts * np.nan_to_num(a)).sum(axis=1) / np.maximum(total, 1e-300), 0.0)
    if quiet:
        mean, observed = quiet_outside(mean, observed)
    acc, report = bridge.bridge_floor(
        mean, observed, a, u, fs, max_bridge_s=cfg.bridge.max_bridge_s
    )
    return acc, observed, report


def widen_for_corner(
    band: Band | None,
    peak: np.ndarray,
    floor_acc: Sequence[np.ndarray],
    measured: np.ndarray,
    plans: Sequence[Integration],
    cfg: ChainConfig,
) -> Band | None:
    """Add the high-pass's own uncertainty to the band (one ``floor_acc`` and plan per
    building axis, ``peak`` the drift vector's peak length).

    The corner trades noise against low-frequency drift (a yielded story's
    residual drift sits there). The peaks recomputed with a lower corner
    (``integrate.band_corner_fraction`` of each axis's) bound how much the filter may
    be hiding, and the band reaches out to them where the rise is more than the phones'
    noise alone gives (:func:`noise_only_rise`): the extra band's noise grows as
    f^-4 in displacement, and on its own it would double the bands of a tall green
    building's stories.
    """
    if band is None or measured.sum() < 2 or any(p.corner_hz is None for p in plans):
        return band
    softer_plans = [p.with_corner(_softer_corner(p.corner_hz, cfg)) for p in plans]
    softer = peak_story_drift(floor_acc, measured, softer_plans) - peak
    noise = noise_only_rise(measured, plans, cfg)
    softer = np.where(softer > noise, softer, 0.0)
    low, high = band
    with np.errstate(invalid="ignore"):
        return Band(np.fmin(low, softer), np.fmax(high, softer))


def _softer_corner(corner_hz: float, cfg: ChainConfig) -> float:
    return max(cfg.integrate.band_corner_fraction * corner_hz, integrate.CORNER_BOUNDS_HZ[0])


def noise_drift_draws(
    measured: np.ndarray, plan: Integration, corners: tuple[float, ...], axis: int = 0
) -> np.ndarray:
    """(draws, corners, samples, stories): drift ratios of the phones' noise alone.

    :func:`noise_disp_draws` through the estimate's height filter (``plan.height``, when
    given), floors without data filled over height. Each building ``axis`` draws its own
    noise (the phones' axes are independent).
    """
    seed = plan.settings.band_seed if axis == 0 else [plan.settings.band_seed, axis]
    draws = noise_disp_draws(plan.still_acc_m_s2, measured, plan.window, plan.fs, corners, seed)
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


def _length(components: list[np.ndarray]) -> np.ndarray:
    """The length of a vector given by its components (one: its absolute value)."""
    if len(components) == 1:
        return np.abs(components[0])
    return np.sqrt(sum(c**2 for c in components))


def noise_only_rise(
    measured: np.ndarray, plans: Sequence[Integration], cfg: ChainConfig
) -> np.ndarray:
    """Per story, the ``NOISE_RISE_QUANTILE`` over noise draws (:func:`noise_drift_draws`,
    one per building axis) of how much each axis's softer corner raises the peak length of
    the drift of noise alone."""
    draws = [
        noise_drift_draws(measured, p, (p.corner_hz, _softer_corner(p.corner_hz, cfg)), axis)
        for axis, p in enumerate(plans)
    ]
    peaks = np.max(_length(draws), axis=2)
    return np.quantile(peaks[:, 1] - peaks[:, 0], NOISE_RISE_QUANTILE, axis=0)


def noise_peak_bias(
    idr: Sequence[np.ndarray], measured: np.ndarray, plans: Sequence[Integration]
) -> np.ndarray:
    """Per story, how far the phones' noise lifts the peak length of the drift (>= 0).

    A peak of |signal + noise| sits above the signal's peak on average, by a share
    that matters where the drift noise is a sizeable part of a story's peak (a tall
    green building; docs/design-notes.md). The bias is estimated
    the bootstrap's way, with the estimate ``idr`` (one (samples, stories) per building
    axis) standing in for the truth: the mean over noise draws (:func:`noise_drift_draws`,
    at each axis's corner) of peak(estimate + noise) less peak(estimate), both at the
    draws' rate. Zero where ``drift.noise_bias_correction`` is off or there is no corner.
    """
    first = plans[0]
    heights, fs = first.heights_m, first.fs
    if (
        any(p.corner_hz is None for p in plans)
        or not first.settings.noise_bias_correction
        or measured.sum() < 2
    ):
        return np.zeros(heights.size)
    lifted, estimates = [], []
    for axis, (component, plan) in enumerate(zip(idr, plans, strict=True)):
        draws = noise_drift_draws(measured, plan, (plan.corner_hz,), axis)[:, 0]
        at = np.minimum(
            np.rint(np.arange(draws.shape[1]) * fs / NOISE_DRAWS_FS_HZ), len(component) - 1
        )
        estimate = component[at.astype(int)]
        estimates.append(estimate)
        lifted.append(estimate[None] + draws)
    lift = np.max(_length(lifted), axis=1).mean(axis=0)
    with np.errstate(invalid="ignore"):
        return np.maximum(lift - drift.peak_length(estimates), 0.0)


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
    applied: np.ndarray | None,
    yellow_limit: float,
    settings: DriftSettings,
) -> Band | None:
    """Add step 5b's own error to the bands of the stories it restored (``applied``
    (stories,), along any axis; None: none restored), once the building
    has been shaken past damage onset (its largest estimated story drift at or over the
    structure type's yellow limit).

    ``drift.restore_error_quantiles`` are 5 % / 95 % quantiles q of step 5b's relative
    error on perfect floor records past the yellow limit (bench/restore_error.py, on
    records and buildings bench/assess.py never uses). They bound the truth at
    peak / (1 + q): the band's high edge reaches out by peak (1 / (1 + q05) - 1) and its
    low edge by peak (1 - 1 / (1 + q95)), each in quadrature with what the band holds.
    """
    q05, q95 = settings.restore_error_quantiles
    if band is None or applied is None or not np.any(np.isfinite(peak)):
        return band
    if np.nanmax(peak) < yellow_limit:
        return band
    up = np.where(applied, (1.0 / (1.0 + q05) - 1.0) * peak, 0.0)
    down = np.where(applied, (1.0 - 1.0 / (1.0 + q95)) * peak, 0.0)
    low, high = band
    return Band(-np.hypot(low, down), np.hypot(high, up))
