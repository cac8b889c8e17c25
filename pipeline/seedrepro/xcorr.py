"""The seed's cross-correlation alignment with duration scaling (seed §5.2.2, Fig. 5-2).

``align_xcorr`` picks the benchmark record (highest mean correlation with the
others), stretches or shrinks every other record uniformly to the benchmark's
shaking duration (``shaking_duration``, ``stretch``) and shifts it by the lag
of the correlation maximum (sub-sample, parabolic interpolation). As the seed
notes, this removes offsets and uniform rate errors, not local misalignment:
that is what :func:`pipeline.seedrepro.dtw.dtw` is for.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.arrays import sample_linear
from pipeline.checks import sampling_rate_hz
from pipeline.timebase.correlation import (
    as_record,
    masked_ncc,
    max_lag_samples,
    peak_lag,
    sample_weights,
)

__all__ = ["XcorrAlignment", "align_xcorr", "shaking_duration", "stretch"]


def stretch(
    record: np.ndarray,
    factor: float,
    *,
    fs: float,
    origin_s: float = 0.0,
    n_out: int | None = None,
) -> np.ndarray:
    """The record stretched uniformly in time by ``factor`` about ``origin_s`` (seed Fig. 5-2b).

    out(t) = record(origin_s + (t - origin_s) / factor): ``factor`` > 1 makes
    the shaking last longer. ``n_out`` samples (default: the stretched length).
    NaN where there is no data.
    """
    fs = sampling_rate_hz(fs)
    x = as_record(record, "record")
    if not (math.isfinite(factor) and factor > 0):
        raise ValueError(f"factor must be finite and > 0, got {factor}.")
    n_out = round(x.size * factor) if n_out is None else int(n_out)
    t = np.arange(n_out) / fs
    return sample_linear(x, (origin_s + (t - origin_s) / factor) * fs)


def shaking_duration(
    acc_m_s2: np.ndarray, *, fs: float, low: float = 0.05, high: float = 0.95
) -> tuple[float, float]:
    """Start and end of the shaking, s from the first sample: the Arias-intensity fractiles.

    The times at which the cumulative integral of a^2 reaches ``low`` and
    ``high`` of its total (the 5-95 % significant duration by default),
    interpolated between samples. Absent samples add nothing.
    """
    fs = sampling_rate_hz(fs)
    x = as_record(acc_m_s2, "acc_m_s2")
    if not 0.0 <= low < high <= 1.0:
        raise ValueError(f"Need 0 <= low < high <= 1, got low={low}, high={high}.")
    energy = np.concatenate(([0.0], np.cumsum(np.nan_to_num(x) ** 2)))
    if energy[-1] <= 0:
        raise ValueError("acc_m_s2 holds no motion (all zero or absent).")
    energy /= energy[-1]
    # energy[k] is the fraction reached by the end of sample k - 1.
    pos = np.interp([low, high], energy, np.arange(energy.size) - 0.5)
    pos = np.clip(pos, 0.0, x.size - 1)
    return float(pos[0] / fs), float(pos[1] / fs)


@dataclass(frozen=True)
class XcorrAlignment:
    """Records aligned to the benchmark by correlation and duration scaling (seed Fig. 5-2).

    ``benchmark``: index of the record with the highest mean correlation;
    ``correlation``: (n, n) peak NCC between the raw records (1 on the diagonal);
    ``scale``: stretch factor applied to each record (benchmark duration over
    its own; 1 for the benchmark); ``lag_s``: lag of each stretched record
    against the benchmark, s; ``aligned``: (n, len(benchmark)) records on the
    benchmark's time axis, NaN where a record has no data.
    """

    benchmark: int
    correlation: np.ndarray
    scale: np.ndarray
    lag_s: np.ndarray
    aligned: np.ndarray


def align_xcorr(
    records: Sequence[np.ndarray],
    *,
    fs: float,
    max_lag_s: float | None = None,
    scale_duration: bool = True,
    weights: Sequence[np.ndarray | None] | None = None,
) -> XcorrAlignment:
    """Align records by cross-correlation with duration scaling (seed §5.2.2, Fig. 5-2).

    1. The benchmark is the record with the highest mean peak correlation with
       all the others.
    2. With ``scale_duration``, each other record is stretched uniformly about
       the start of its shaking so that its 5-95 % Arias duration equals the
       benchmark's (seed: "stretched or shortened uniformly ... compared to a
       benchmark measurement").
    3. Its lag against the benchmark is the correlation maximum of the
       stretched record (sub-sample); the record is resampled once, from the
       original samples, onto the benchmark's time axis.

    As the seed notes (Fig. 5-2b), this removes offsets and uniform rate
    errors but not local misalignment; that is what ``dtw`` is for.
    """
    fs = sampling_rate_hz(fs)
    recs = [as_record(r, f"records[{k}]") for k, r in enumerate(records)]
    n_rec = len(recs)
    if n_rec < 2:
        raise ValueError(f"align_xcorr needs at least 2 records, got {n_rec}.")
    ws = [None] * n_rec if weights is None else list(weights)
    if len(ws) != n_rec:
        raise ValueError(f"weights must have one entry per record ({n_rec}), got {len(ws)}.")
    prepared = []
    for k, (r, w) in enumerate(zip(recs, ws, strict=True)):
        wk = sample_weights(r, w, f"weights[{k}]")
        prepared.append((np.where(wk > 0, np.nan_to_num(r), 0.0), wk))

    corr = np.eye(n_rec)
    for a in range(n_rec):
        for b in range(a + 1, n_rec):
            max_lag = max_lag_samples(max_lag_s, fs, recs[a].size, recs[b].size)
            _, ncc = masked_ncc(*prepared[a], *prepared[b], max_lag, 0.5)
            corr[a, b] = corr[b, a] = float(np.max(ncc)) if np.isfinite(ncc).any() else np.nan
    mean_corr = (np.nansum(corr, axis=1) - 1.0) / (n_rec - 1)
    bench = int(np.argmax(mean_corr))

    ref = recs[bench]
    t5_b, t95_b = shaking_duration(ref, fs=fs)
    scale = np.ones(n_rec)
    lag_s = np.zeros(n_rec)
    aligned = np.empty((n_rec, ref.size))
    aligned[bench] = ref
    for k, r in enumerate(recs):
        if k == bench:
            continue
        t5, t95 = shaking_duration(r, fs=fs)
        s = (t95_b - t5_b) / (t95 - t5) if scale_duration and t95 > t5 else 1.0
        stretched = stretch(r, s, fs=fs, origin_s=t5)
        ys = sample_weights(stretched, None, "stretched")
        max_lag = max_lag_samples(max_lag_s, fs, ref.size, stretched.size)
        est = peak_lag(*prepared[bench], np.where(ys > 0, np.nan_to_num(stretched), 0.0), ys,
                   fs, max_lag, 0.5, 0)  # fmt: skip
        lag = 0.0 if not math.isfinite(est.lag_s) else est.lag_s
        scale[k], lag_s[k] = s, lag
        t = np.arange(ref.size) / fs + lag
        aligned[k] = sample_linear(r, (t5 + (t - t5) / s) * fs)
    return XcorrAlignment(bench, corr, scale, lag_s, aligned)
