"""Step 2: every phone's clock offset to the building time base, and the re-anchoring of a
floor on its phones' own clocks where they contradict the cross-floor fit."""

from __future__ import annotations

import math

import numpy as np
from scipy import stats
from scipy.ndimage import binary_dilation

from pipeline.config import ChainConfig
from pipeline.preprocess import PreparedPhone
from pipeline.timebase import clock_offsets
from pipeline.timebase.grid import PhoneClock

REANCHOR_MIN_LIKELIHOOD_RATIO = 20.0
"""How much likelier a floor's own clocks must make another time base before it replaces
the cross-floor one (:func:`reanchor_floors`)."""


def synchronise(
    phones: list[PreparedPhone],
    floors: list[int],
    slip_masks: list[np.ndarray],
    fs: float,
    cfg: ChainConfig,
) -> list[PhoneClock]:
    """Each phone's clock against the building time base, from the denoised x with sliding
    samples and their 50 ms surroundings weighted out: ``sync.method`` "subspace"
    (:func:`pipeline.timebase.clock_offsets.estimate_clock_offsets`) or "mdtw" (seed
    §5.2.2, :func:`pipeline.seedrepro.mdtw_offsets.mdtw_clock_offsets`).

    When the offsets cannot be estimated, every phone keeps its own clock, untrusted, with
    the NTP sd ``sync.ntp_sd_s`` and a note saying why.
    """
    records, weights, starts = [], [], []
    for p, mask in zip(phones, slip_masks, strict=True):
        x = p.denoised_m_s2[:, 0] - p.grid.pre_mean_m_s2[0]
        records.append(np.where(p.own.valid, x, np.nan))
        dilated = binary_dilation(mask, iterations=max(1, round(0.05 * fs)))
        weights.append((~dilated).astype(float))
        starts.append(p.own.t0_s)
    settings = cfg.sync
    top = settings.floor_band_top_hz
    estimate = clock_offsets.estimate_clock_offsets
    if settings.method == "mdtw":  # the seed's step 2, kept off the default path
        from pipeline.seedrepro.mdtw_offsets import mdtw_clock_offsets as estimate
    try:
        offsets = estimate(
            records,
            floors,
            fs,
            weights=weights,
            start_s=starts,
            max_offset_s=settings.max_offset_s,
            clock_sd_s=settings.ntp_sd_s,
            floor_band_hz=(0.1, top),
            coarse_band_hz=(0.1, min(0.5, top / 2)),
        )
    except ValueError as exc:
        note = f"clock offsets not estimated ({exc}); phone clocks used as they are"
        return [PhoneClock(0.0, settings.ntp_sd_s, False, note=note) for _ in phones]
    return [
        PhoneClock(float(o), float(s), bool(t))
        for o, s, t in zip(offsets.offset_s, offsets.sd_s, offsets.clock_trusted, strict=True)
    ]


def reanchor_floors(
    floors: list[int], clocks: list[PhoneClock], cfg: ChainConfig
) -> list[PhoneClock]:
    """Trust a floor's own clocks over a cross-floor lag that they contradict.

    Phones on one floor are tied to each other precisely (same motion); floors
    are tied to each other by a model (modal subspace) that a strongly
    yielding building can break. With the floor's relative offsets fixed, a
    shift s of its whole time base is judged by its phones' own clocks alone:
    L(s) = prod_p [(1 - q) N(o_p - s; 0, sd) + q U], each clock NTP-synced (sd
    ``sync.ntp_sd_s``) or, with probability q = ``clock_offsets.CLOCK_OUTLIER_PROB``, off
    anywhere in +/- ``clock_offsets.CLOCK_OUTLIER_MAX_S`` (the sync's own prior),
    maximised over a grid of shifts. If the best shift is beyond 3 sd, at least
    two phones agree with it within 3 sd, and it is
    ``REANCHOR_MIN_LIKELIHOOD_RATIO`` times likelier than the time base the sync
    gave (s = 0), the floor is re-anchored on it, keeping its relative offsets;
    the part of its phones' sd they share (the least of them: the cross-floor
    link's, now discarded) becomes the NTP error of the agreeing phones' mean. So a
    floor whose phones all agree on a shift moves (the clocks' 0.1 chance each
    of being off, agreeing within milliseconds, is far smaller than that of a
    wrong cross-floor lag), and so does one where two NTP-synced phones agree
    while the sync anchored it on a lone clock.
    """
    ntp_sd = cfg.sync.ntp_sd_s
    q, half = clock_offsets.CLOCK_OUTLIER_PROB, clock_offsets.CLOCK_OUTLIER_MAX_S
    out = list(clocks)
    for f in sorted(set(floors)):
        on = [i for i, fl in enumerate(floors) if fl == f]
        if len(on) < 2:
            continue
        offsets = np.array([clocks[i].offset_s for i in on])
        # the clocks' log-likelihood on a grid of shifts (a tenth of the NTP sd apart) and at 0
        grid = np.append(
            np.arange(offsets.min() - 3 * ntp_sd, offsets.max() + 3 * ntp_sd, ntp_sd / 10), 0.0
        )
        synced = (1 - q) * stats.norm.pdf(offsets[None, :] - grid[:, None], scale=ntp_sd)
        log_l = np.sum(np.log(synced + q / (2 * half)), axis=1)
        shift = float(grid[np.argmax(log_l)])
        gain = float(log_l.max() - log_l[-1])
        agree = np.abs(offsets - shift) <= 3 * ntp_sd
        if (
            abs(shift) <= 3 * ntp_sd
            or agree.sum() < 2
            or gain < math.log(REANCHOR_MIN_LIKELIHOOD_RATIO)
        ):
            continue
        # every phone of the floor shares the floor's time base error; the least sd on the
        # floor is taken as that shared part, replaced by the NTP error of the agreeing clocks
        shared = min(clocks[i].offset_sd_s for i in on)
        anchor_sd = ntp_sd / math.sqrt(agree.sum())
        for i in on:
            c = clocks[i]
            offset = c.offset_s - shift
            out[i] = PhoneClock(
                offset_s=offset,
                offset_sd_s=math.sqrt(anchor_sd**2 + c.offset_sd_s**2 - shared**2),
                trusted=abs(offset) <= 3 * ntp_sd,
                reanchored_s=round(-shift, 5),
                modal_delay_s=c.modal_delay_s,
                note=c.note,
            )
    return out
