"""The seed's MDTW alignment as a building's clock-offset estimator (seed Ch. 5, step 2).

The seed aligns the records of one floor by multiplicative dynamic time warping
before fusing them (§5.2.2: "MDTW is then used to align the records and KF is
used to fuse the data"). :func:`mdtw_clock_offsets` turns that into offsets of
the same form as :func:`pipeline.timebase.clock_offsets.estimate_clock_offsets`
returns, so the chain can run the seed's step instead of the production one:

1. within each floor the benchmark is the phone with the most usable record;
   every other phone's record, put on the benchmark's sample axis by the
   ``start_s`` difference, is warped onto it by MDTW in a Sakoe-Chiba band of
   +/- ``max_offset_s``; the phone's lag is the median of (j - i) / fs over the
   path's cells inside the benchmark's shaking (its 5-95 % Arias duration)
   where both samples are held, its sd a delete-one-segment jackknife of that
   median;
2. a pair whose matched samples correlate below ``min_correlation`` is not used;
3. the floors are tied to each other by the phones' own clocks only (the seed's
   phones shared one shake table and had no cross-floor step): the lags and each
   clock's prior are solved together as in the production estimator
   (:func:`pipeline.timebase.observations.solve_with_clock_prior`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from pipeline.arrays import sample_linear
from pipeline.seedrepro.dtw import dtw
from pipeline.seedrepro.xcorr import shaking_duration
from pipeline.timebase.clock_offsets import (
    CLOCK_OUTLIER_MAX_S,
    CLOCK_OUTLIER_PROB,
    ClockOffsets,
    ClockPrior,
    check_phone_records,
    offsets_from_observations,
)
from pipeline.timebase.correlation import bandpass
from pipeline.timebase.observations import LinearObservation

__all__ = ["mdtw_clock_offsets"]


def mdtw_clock_offsets(
    records: Sequence[np.ndarray],
    floors: Sequence[int],
    fs: float,
    *,
    weights: Sequence[np.ndarray | None] | None = None,
    start_s: Sequence[float] | None = None,
    max_offset_s: float = 2.0,
    within_band_hz: tuple[float, float] = (0.5, 20.0),
    floor_band_hz: tuple[float, float] = (0.1, 1.5),
    coarse_band_hz: tuple[float, float] = (0.1, 0.5),
    floor_rank: int = 2,
    clock_sd_s: float = 0.020,
    clock_outlier_prob: float = CLOCK_OUTLIER_PROB,
    clock_outlier_max_s: float = CLOCK_OUTLIER_MAX_S,
    cross_floor_sd_s: float = 0.002,
    min_correlation: float = 0.5,
    n_segments: int = 12,
) -> ClockOffsets:
    """Clock offset of every phone from MDTW within its floor and the phones' clocks.

    The signature is :func:`~pipeline.timebase.clock_offsets.estimate_clock_offsets`'s,
    so either can be the chain's sync method; ``records``, ``floors``, ``fs``,
    ``weights`` (a zero-weight sample counts as absent), ``start_s``,
    ``within_band_hz`` (the records are band-passed there before warping), the
    clock prior, ``min_correlation`` and ``n_segments`` mean what they mean
    there, and ``max_offset_s`` is the half-width of the warping band. The
    across-floor settings (``floor_band_hz``, ``coarse_band_hz``,
    ``floor_rank``, ``cross_floor_sd_s``) are accepted and unused: floors are
    tied only by the clocks (module notes). ``floor_lag_s`` is empty.

    Cost: one banded MDTW per phone, O(n w) with w = ``max_offset_s * fs``.
    """
    prior = ClockPrior(clock_sd_s, clock_outlier_prob, clock_outlier_max_s)
    phones = check_phone_records(records, floors, fs, weights, start_s, prior, max_offset_s,
                                 caller="mdtw_clock_offsets")  # fmt: skip
    fs = phones.fs
    window = max(1, round(max_offset_s * fs))
    notes: list[str] = []
    filtered = []
    for r, w in zip(phones.records, phones.weights, strict=True):
        values, held = bandpass(r, w, fs, within_band_hz)
        filtered.append(np.where(held > 0, values, np.nan))
    obs: list[LinearObservation] = []
    for f in sorted(set(phones.floors)):
        members = [p for p in range(phones.n_phones) if phones.floors[p] == f]
        usable = [p for p in members if phones.usable(p)]
        for p in members:
            if p not in usable:
                notes.append(f"phone {p}: under 4 s of usable samples; offset from its clock only.")
        if len(usable) < 2:
            continue
        bench = max(usable, key=lambda p: float(phones.weights[p].sum()))
        for p in usable:
            if p == bench:
                continue
            lag = _mdtw_lag(filtered[bench], filtered[p],
                            (phones.start_s[bench] - phones.start_s[p]) * fs, fs, window,
                            n_segments)  # fmt: skip
            if lag is None:
                notes.append(f"floor {f}: phone {p} shares no shaking with phone {bench}.")
                continue
            lag_s, sd_s, corr = lag
            if corr < min_correlation:
                notes.append(
                    f"floor {f}: phones {p} and {bench} correlate at {corr:.2f} only after "
                    "warping; pair not used."
                )
                continue
            obs.append(LinearObservation({p: 1.0, bench: -1.0}, lag_s, sd_s))
    return offsets_from_observations(phones.n_phones, obs, prior, {}, notes)


def _mdtw_lag(
    reference: np.ndarray,
    record: np.ndarray,
    start_shift: float,
    fs: float,
    window: int,
    n_segments: int,
) -> tuple[float, float, float] | None:
    """(o_record - o_reference, its sd, s; correlation of the matched samples), or None.

    ``start_shift``: the reference's first sample on the record's axis, samples.
    """
    # y[i]: the record at its phone time start_ref + i / fs, NaN where it has none.
    y = sample_linear(record, np.arange(reference.size) + start_shift)
    if np.count_nonzero(np.isfinite(y)) < 3 or not np.any(np.nan_to_num(reference) ** 2 > 0):
        return None
    try:
        path = dtw(reference, y, method="mdtw", window_samples=window)
    except ValueError:  # no cell of the band holds both records
        return None
    t5, t95 = shaking_duration(reference, fs=fs)
    i, j = path.i, path.j
    keep = (i >= t5 * fs) & (i <= t95 * fs) & np.isfinite(reference[i]) & np.isfinite(y[j])
    if np.count_nonzero(keep) < 3:
        return None
    i, j = i[keep], j[keep]
    lags = (j - i) / fs
    lag_s = float(np.median(lags))
    corr = float(np.corrcoef(reference[i], y[j])[0, 1])
    n_seg = max(2, n_segments)
    seg = np.minimum(((i - i[0]) * n_seg) // max(1, i[-1] - i[0] + 1), n_seg - 1)
    loo = np.array([np.median(lags[seg != s]) for s in range(n_seg) if np.any(seg != s)])
    jk_sd = math.sqrt((loo.size - 1) / loo.size * float(np.sum((loo - loo.mean()) ** 2)))
    # A path moves in whole samples: its median lag resolves half a sample at best.
    return lag_s, math.hypot(jk_sd, 0.5 / fs), corr
