"""Step 2 of the chain: put phone records on one time axis (seed §5.2.2).

Three tools, from coarse to fine:

1. **Cross-correlation with duration scaling** (seed §5.2.2, Fig. 5-2):
   ``align_xcorr`` picks the benchmark record (highest mean correlation with
   the others), stretches or shrinks every other record uniformly to the
   benchmark's shaking duration and shifts it by the lag of the correlation
   maximum (sub-sample, parabolic interpolation).
2. **Dynamic time warping** (seed §5.2.2, Eq. 5-1, Figs. 5-4/5-5): ``dtw``
   with the local costs DTW (|x - y|), DDTW (squared difference of the Keogh
   & Pazzani 2001 derivative estimates), ADTW (sum of the two normalised
   costs) and MDTW (their element-wise product), one banded dynamic
   programme in O(n w) memory; ``warp_to`` maps a record onto the reference's
   time axis and ``warping_amount`` is W = K / (n + m).
3. **Clock offsets across a building** (not in the seed, whose phones shared a
   shake table): ``estimate_clock_offsets`` puts every phone on one
   building-wide time base, with an uncertainty the chain carries into the
   drift band.

Conventions
-----------
Records are 1-D arrays sampled uniformly at ``fs`` (Hz). NaN marks a missing
sample (a freeze, a gap left by resampling). Every function here treats NaN
the same way: the sample is *absent*, never zero. Correlations are computed
as masked normalised cross-correlations (Padfield 2012): a NaN is zero-filled
and carries weight 0, and each lag is normalised over the samples both records
actually hold there, so a gap neither adds a fake match nor dilutes the
correlation. An optional per-sample weight in [0, 1] (e.g. 0 where a phone is
suspected of sliding) enters the same way. Resampling (``shift``,
``stretch``, ``warp_to``) returns NaN wherever an output sample would need an
absent input sample.

A *lag* ``lag_s`` of a record against a reference means
``record(t) ~ reference(t - lag_s)``: the record is late by ``lag_s``, and
``shift(record, lag_s, fs=fs)`` puts it back on the reference's axis.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy import fft as sp_fft
from scipy import signal

from pipeline.checks import sampling_rate_hz
from pipeline.filters import butter_sos

__all__ = [
    "DTW_METHODS",
    "ClockOffsets",
    "LagEstimate",
    "WarpingPath",
    "XcorrAlignment",
    "align_xcorr",
    "dtw",
    "estimate_clock_offsets",
    "keogh_derivative",
    "masked_xcorr",
    "sakoe_chiba_band",
    "shaking_duration",
    "shift",
    "stretch",
    "warp_to",
    "warping_amount",
    "xcorr_lag",
]

DTW_METHODS = ("dtw", "ddtw", "adtw", "mdtw")
"""Local costs ``dtw`` accepts by name (seed §5.2.2)."""

# Rows of a callable local cost evaluated at once: big enough to vectorise,
# small enough that the block (rows x band width floats) stays a few MB.
_DTW_BLOCK_ROWS = 256


# --------------------------------------------------------------------------
# NaN-aware helpers
# --------------------------------------------------------------------------


def _as_record(x: object, name: str, *, min_len: int = 2) -> np.ndarray:
    arr = np.asarray(x, dtype=float)
    if arr.ndim != 1 or arr.size < min_len:
        raise ValueError(
            f"{name} must be a 1-D array of at least {min_len} samples, got shape {arr.shape}."
        )
    if np.any(np.isinf(arr)):
        raise ValueError(f"{name} holds infinite samples; mark missing samples with NaN.")
    return arr


def _weights(x: np.ndarray, weight: object | None, name: str) -> np.ndarray:
    """Per-sample weight in [0, 1]: the caller's weight, zero where ``x`` is NaN."""
    if weight is None:
        w = np.ones(x.size)
    else:
        w = np.array(weight, dtype=float)
        if w.shape != x.shape:
            raise ValueError(f"{name} must have the record's shape {x.shape}, got {w.shape}.")
        if not np.all(np.isfinite(w) & (w >= 0.0) & (w <= 1.0)):
            raise ValueError(f"{name} must hold finite values in [0, 1].")
    w[np.isnan(x)] = 0.0
    return w


def _sample_at(x: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``x`` at fractional sample positions ``pos``.

    NaN where a position lies outside the record or next to an absent sample.
    """
    n = x.size
    valid = ~np.isnan(x)
    filled = np.where(valid, x, 0.0)
    p = np.asarray(pos, dtype=float)
    inside = (p >= 0.0) & (p <= n - 1)
    pc = np.clip(p, 0.0, n - 1)
    i0 = np.minimum(np.floor(pc).astype(np.intp), n - 2 if n > 1 else 0)
    frac = pc - i0
    i1 = np.minimum(i0 + 1, n - 1)
    out = (1.0 - frac) * filled[i0] + frac * filled[i1]
    # A neighbour that is absent spoils the sample unless its weight is zero.
    ok = inside & (valid[i0] | (frac >= 1.0)) & (valid[i1] | (frac <= 0.0))
    out[~ok] = np.nan
    return out


def _fill_gaps(x: np.ndarray) -> np.ndarray:
    """``x`` with NaN runs bridged linearly (ends held), for filtering only."""
    valid = ~np.isnan(x)
    if valid.all():
        return x.copy()
    if not valid.any():
        return np.zeros_like(x)
    idx = np.arange(x.size)
    return np.interp(idx, idx[valid], x[valid])


def _bandpass(
    x: np.ndarray, weight: np.ndarray, fs: float, band_hz: tuple[float, float] | None
) -> tuple[np.ndarray, np.ndarray]:
    """Zero-phase band-pass of a NaN-marked record; returns (zero-filled values, weight)."""
    if band_hz is None:
        return np.where(weight > 0, np.nan_to_num(x), 0.0), weight
    lo, hi = band_hz
    nyquist = 0.5 * fs
    if not (0.0 <= lo < hi):
        raise ValueError(f"band_hz must be (low, high) with 0 <= low < high, got {band_hz}.")
    hi = min(hi, 0.95 * nyquist)
    if lo > 0:
        sos = butter_sos(4, (lo, hi), btype="bandpass", fs=fs)
    else:
        sos = butter_sos(4, hi, fs=fs)
    filtered = signal.sosfiltfilt(sos, _fill_gaps(x))
    return np.where(weight > 0, filtered, 0.0), weight


# --------------------------------------------------------------------------
# Masked normalised cross-correlation
# --------------------------------------------------------------------------


def _masked_ncc(
    x: np.ndarray, u: np.ndarray, y: np.ndarray, v: np.ndarray, max_lag: int, min_overlap: float
) -> tuple[np.ndarray, np.ndarray]:
    """NCC at integer lags -max_lag..max_lag; pairs (x[i], y[i + L]) weighted u[i] v[i + L].

    ``x``, ``y`` are zero where their weight is zero. Returns (lags, ncc); ncc is
    -inf where the overlap weight is below ``min_overlap`` of the smaller total.
    """
    n, m = x.size, y.size
    size = sp_fft.next_fast_len(n + m - 1, real=True)
    fa = [sp_fft.rfft(a, size) for a in (u, u * x, u * x * x)]
    fb = [sp_fft.rfft(b, size) for b in (v, v * y, v * y * y)]

    def corr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        # c[L] = sum_i a[i] b[i + L], L from -max_lag to max_lag (negative lags wrap).
        full = sp_fft.irfft(np.conj(a) * b, size)
        return np.concatenate((full[size - max_lag :], full[: max_lag + 1]))

    count = corr(fa[0], fb[0])
    sx = corr(fa[1], fb[0])
    sy = corr(fa[0], fb[1])
    sxx = corr(fa[2], fb[0])
    syy = corr(fa[0], fb[2])
    sxy = corr(fa[1], fb[1])
    lags = np.arange(-max_lag, max_lag + 1)
    need = min_overlap * min(u.sum(), v.sum())
    enough = count > max(need, 2.0)
    safe = np.where(enough, count, 1.0)
    cov = sxy - sx * sy / safe
    var = (sxx - sx * sx / safe) * (syy - sy * sy / safe)
    # FFT round-off can leave a tiny negative variance where a record is flat.
    ok = enough & (var > 1e-12 * np.max(np.abs(var), initial=0.0)) & (var > 0)
    ncc = np.full(lags.size, -np.inf)
    ncc[ok] = cov[ok] / np.sqrt(var[ok])
    return lags, ncc


def _parabolic(c_minus: np.ndarray, c0: np.ndarray, c_plus: np.ndarray) -> np.ndarray:
    """Vertex offset in [-1, 1] samples of the parabola through three equally spaced values."""
    den = c_minus - 2.0 * c0 + c_plus
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.where(den < 0, 0.5 * (c_minus - c_plus) / den, 0.0)
    return np.clip(np.nan_to_num(delta), -1.0, 1.0)


def _segment_ncc(
    x: np.ndarray,
    u: np.ndarray,
    y: np.ndarray,
    v: np.ndarray,
    lag: int,
    n_segments: int,
) -> tuple[np.ndarray, np.ndarray]:
    """NCC at one integer lag from all data and with each segment left out (jackknife)."""
    n, m = x.size, y.size
    i = np.arange(max(0, -lag), min(n, m - lag))
    j = i + lag
    w = u[i] * v[j]
    a, b = x[i], y[j]
    seg = np.minimum((i * n_segments) // n, n_segments - 1)
    parts = np.stack(
        [np.bincount(seg, weights=q, minlength=n_segments) for q in (w, w * a, w * b,
                                                                      w * a * a, w * b * b,
                                                                      w * a * b)]
    )  # fmt: skip
    total = parts.sum(axis=1)
    loo = total[:, None] - parts  # (6, n_segments)

    def ncc(s: np.ndarray) -> np.ndarray:
        cnt = np.maximum(s[0], 1e-300)
        cov = s[5] - s[1] * s[2] / cnt
        var = (s[3] - s[1] ** 2 / cnt) * (s[4] - s[2] ** 2 / cnt)
        with np.errstate(divide="ignore", invalid="ignore"):
            out = np.where(var > 0, cov / np.sqrt(np.abs(var)), -np.inf)
        return out

    return ncc(total[:, None])[0], ncc(loo)


@dataclass(frozen=True)
class LagEstimate:
    """A lag from the correlation maximum.

    ``lag_s``: record late by this much against the reference, s (sub-sample);
    ``correlation``: the normalised cross-correlation at the integer peak;
    ``sd_s``: delete-one-segment jackknife standard deviation of ``lag_s``, s
    (NaN when not asked for); ``at_edge``: the peak sits at the end of the
    searched lag range, so the true lag may lie outside it.
    """

    lag_s: float
    correlation: float
    sd_s: float = math.nan
    at_edge: bool = False


def masked_xcorr(
    reference: np.ndarray,
    record: np.ndarray,
    *,
    fs: float,
    max_lag_s: float | None = None,
    reference_weight: np.ndarray | None = None,
    record_weight: np.ndarray | None = None,
    min_overlap: float = 0.5,
) -> tuple[np.ndarray, np.ndarray]:
    """Masked normalised cross-correlation of two records (seed §5.2.2).

    Returns ``(lags_s, ncc)``: ncc[k] is the weighted Pearson correlation of the
    pairs (reference(t), record(t + lags_s[k])) over the samples both hold,
    with means removed over that overlap (Padfield 2012, "Masked object
    registration in the Fourier domain"). NaN samples and zero weights are left
    out; lags whose overlap weight is below ``min_overlap`` of the smaller
    record's total are -inf. ``max_lag_s`` defaults to the longest lag with
    any overlap.
    """
    fs = sampling_rate_hz(fs)
    x = _as_record(reference, "reference")
    y = _as_record(record, "record")
    u = _weights(x, reference_weight, "reference_weight")
    v = _weights(y, record_weight, "record_weight")
    max_lag = _max_lag_samples(max_lag_s, fs, x.size, y.size)
    lags, ncc = _masked_ncc(np.where(u > 0, np.nan_to_num(x), 0.0), u,
                            np.where(v > 0, np.nan_to_num(y), 0.0), v,
                            max_lag, min_overlap)  # fmt: skip
    return lags / fs, ncc


def _max_lag_samples(max_lag_s: float | None, fs: float, n: int, m: int) -> int:
    longest = max(n, m) - 1
    if max_lag_s is None:
        return longest
    if not (math.isfinite(max_lag_s) and max_lag_s >= 0):
        raise ValueError(f"max_lag_s must be finite and >= 0 s, got {max_lag_s}.")
    return min(round(max_lag_s * fs), longest)


def _lag(
    x: np.ndarray,
    u: np.ndarray,
    y: np.ndarray,
    v: np.ndarray,
    fs: float,
    max_lag: int,
    min_overlap: float,
    n_segments: int,
    center: int = 0,
) -> LagEstimate:
    """Lag of y against x (zero-filled with weights) around integer lag ``center``."""
    if center:
        # Search around a prior lag: pre-shift y so the search stays +/- max_lag.
        y, v = _shift_int(y, center), _shift_int(v, center)
    lags, ncc = _masked_ncc(x, u, y, v, max_lag, min_overlap)
    if not np.any(np.isfinite(ncc)):
        return LagEstimate(math.nan, math.nan, math.nan, False)
    k = int(np.argmax(ncc))
    at_edge = k == 0 or k == ncc.size - 1
    if at_edge or not (np.isfinite(ncc[k - 1]) and np.isfinite(ncc[k + 1])):
        return LagEstimate((lags[k] + center) / fs, float(ncc[k]), math.nan, True)
    delta = float(_parabolic(ncc[k - 1], ncc[k], ncc[k + 1]))
    sd = math.nan
    if n_segments >= 2:
        loo = np.stack([_segment_ncc(x, u, y, v, int(lags[k]) + d, n_segments)[1]
                        for d in (-1, 0, 1)])  # fmt: skip
        d_loo = _parabolic(loo[0], loo[1], loo[2])
        d_loo = d_loo[np.isfinite(loo).all(axis=0)]
        if d_loo.size >= 2:
            kk = d_loo.size
            sd = math.sqrt((kk - 1) / kk * float(np.sum((d_loo - d_loo.mean()) ** 2))) / fs
    return LagEstimate((lags[k] + delta + center) / fs, float(ncc[k]), sd, False)


def _shift_int(a: np.ndarray, k: int) -> np.ndarray:
    """out[i] = a[i + k], zero outside (k > 0 moves the record earlier)."""
    out = np.zeros_like(a)
    if k >= 0:
        out[: a.size - k] = a[k:]
    else:
        out[-k:] = a[: a.size + k]
    return out


def xcorr_lag(
    reference: np.ndarray,
    record: np.ndarray,
    *,
    fs: float,
    max_lag_s: float | None = None,
    band_hz: tuple[float, float] | None = None,
    reference_weight: np.ndarray | None = None,
    record_weight: np.ndarray | None = None,
    min_overlap: float = 0.5,
    n_segments: int = 0,
) -> LagEstimate:
    """Lag of ``record`` against ``reference`` by the correlation maximum (seed §5.2.2).

    The masked NCC (see ``masked_xcorr``) is maximised over integer lags within
    +/- ``max_lag_s``; the peak is refined to a fraction of a sample by the
    parabola through it and its two neighbours. ``band_hz`` = (low, high)
    band-passes both records first (zero-phase Butterworth, order 4; gaps are
    bridged for the filter and stay masked). With ``n_segments`` >= 2 the lag's
    standard deviation is estimated by a delete-one-segment jackknife (each
    segment a contiguous 1/n_segments of the reference).
    """
    fs = sampling_rate_hz(fs)
    x = _as_record(reference, "reference")
    y = _as_record(record, "record")
    u = _weights(x, reference_weight, "reference_weight")
    v = _weights(y, record_weight, "record_weight")
    xf, u = _bandpass(x, u, fs, band_hz)
    yf, v = _bandpass(y, v, fs, band_hz)
    max_lag = _max_lag_samples(max_lag_s, fs, x.size, y.size)
    return _lag(xf, u, yf, v, fs, max_lag, min_overlap, n_segments)


# --------------------------------------------------------------------------
# Resampling: shift and uniform stretch
# --------------------------------------------------------------------------


def shift(record: np.ndarray, lag_s: float, *, fs: float, n_out: int | None = None) -> np.ndarray:
    """The record moved earlier by ``lag_s``: out(t) = record(t + lag_s).

    Undoes a lag from ``xcorr_lag`` (and a clock offset from
    ``estimate_clock_offsets``). Linear interpolation; NaN where the shifted
    record has no data. ``n_out`` samples (default: the record's length).
    """
    fs = sampling_rate_hz(fs)
    x = _as_record(record, "record")
    if not math.isfinite(lag_s):
        raise ValueError(f"lag_s must be finite, got {lag_s}.")
    n_out = x.size if n_out is None else int(n_out)
    return _sample_at(x, np.arange(n_out) + lag_s * fs)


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
    x = _as_record(record, "record")
    if not (math.isfinite(factor) and factor > 0):
        raise ValueError(f"factor must be finite and > 0, got {factor}.")
    n_out = round(x.size * factor) if n_out is None else int(n_out)
    t = np.arange(n_out) / fs
    return _sample_at(x, (origin_s + (t - origin_s) / factor) * fs)


def shaking_duration(
    acc_m_s2: np.ndarray, *, fs: float, low: float = 0.05, high: float = 0.95
) -> tuple[float, float]:
    """Start and end of the shaking, s from the first sample: the Arias-intensity fractiles.

    The times at which the cumulative integral of a^2 reaches ``low`` and
    ``high`` of its total (the 5-95 % significant duration by default),
    interpolated between samples. Absent samples add nothing.
    """
    fs = sampling_rate_hz(fs)
    x = _as_record(acc_m_s2, "acc_m_s2")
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
    recs = [_as_record(r, f"records[{k}]") for k, r in enumerate(records)]
    n_rec = len(recs)
    if n_rec < 2:
        raise ValueError(f"align_xcorr needs at least 2 records, got {n_rec}.")
    ws = [None] * n_rec if weights is None else list(weights)
    if len(ws) != n_rec:
        raise ValueError(f"weights must have one entry per record ({n_rec}), got {len(ws)}.")
    prepared = []
    for k, (r, w) in enumerate(zip(recs, ws, strict=True)):
        wk = _weights(r, w, f"weights[{k}]")
        prepared.append((np.where(wk > 0, np.nan_to_num(r), 0.0), wk))

    corr = np.eye(n_rec)
    for a in range(n_rec):
        for b in range(a + 1, n_rec):
            max_lag = _max_lag_samples(max_lag_s, fs, recs[a].size, recs[b].size)
            _, ncc = _masked_ncc(*prepared[a], *prepared[b], max_lag, 0.5)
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
        ys = _weights(stretched, None, "stretched")
        max_lag = _max_lag_samples(max_lag_s, fs, ref.size, stretched.size)
        est = _lag(*prepared[bench], np.where(ys > 0, np.nan_to_num(stretched), 0.0), ys,
                   fs, max_lag, 0.5, 0)  # fmt: skip
        lag = 0.0 if not math.isfinite(est.lag_s) else est.lag_s
        scale[k], lag_s[k] = s, lag
        t = np.arange(ref.size) / fs + lag
        aligned[k] = _sample_at(r, (t5 + (t - t5) / s) * fs)
    return XcorrAlignment(bench, corr, scale, lag_s, aligned)


# --------------------------------------------------------------------------
# Dynamic time warping
# --------------------------------------------------------------------------


def keogh_derivative(x: np.ndarray) -> np.ndarray:
    """Derivative estimate of Keogh & Pazzani (2001), per sample (seed §5.2.2, DDTW).

    D[i] = ((x[i] - x[i-1]) + (x[i+1] - x[i-1]) / 2) / 2 for 0 < i < n-1: the
    mean of the backward difference and the central difference, which they
    found more robust to outliers than either. The first and last estimates
    copy their neighbours. Units of x per sample; NaN next to absent samples.
    """
    x = _as_record(x, "x", min_len=3)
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
        from pipeline import _dtw_kernels as kernels  # numba, loaded on first use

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

    The programme is compiled (numba, ``pipeline._dtw_kernels``): a loop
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
    from pipeline import _dtw_kernels as kernels  # numba, loaded on first use

    x = np.ascontiguousarray(_as_record(reference, "reference", min_len=3))
    y = np.ascontiguousarray(_as_record(record, "record", min_len=3))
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
    y = _as_record(record, "record")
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


# --------------------------------------------------------------------------
# Clock offsets across a building
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class ClockOffsets:
    """Each phone's clock against one building-wide time base.

    ``offset_s`` (P,): phone clock minus building time, s; a phone's record
    goes on the building's axis with ``shift(record, offset_s[p], fs=fs)``
    (after any ``start_s`` difference). ``sd_s`` (P,): its standard deviation,
    s. ``covariance_s2`` (P, P): the full covariance; the uncertainty of a
    difference between phones (what a drift needs) is
    var_p + var_q - 2 cov_pq, which is smaller than sd_p and sd_q suggest when
    both lean on the same time base. ``clock_trusted`` (P,): the phone's own
    clock agrees with the time base within its NTP error (posterior
    probability > 0.5 of being an NTP-synced phone). ``linked`` (P,): the
    offset rests on correlation with other phones (False: only on the phone's
    own clock). ``floor_lag_s``: {(f, g): lag of floor f's stack against floor
    g's, s}. ``notes``: what was dropped and why.
    """

    offset_s: np.ndarray
    sd_s: np.ndarray
    covariance_s2: np.ndarray
    clock_trusted: np.ndarray
    linked: np.ndarray
    floor_lag_s: dict[tuple[int, int], float]
    notes: tuple[str, ...]


@dataclass(frozen=True)
class _Obs:
    """One linear observation  coef . o = value  with standard deviation sd."""

    coef: dict[int, float]
    value: float
    sd: float


CLOCK_OUTLIER_PROB = 0.1
"""Prior probability that a phone's own clock is not NTP-synced (``estimate_clock_offsets``)."""

CLOCK_OUTLIER_MAX_S = 1.0
"""Such a clock is off by anything within +/- this, s (uniform)."""


def estimate_clock_offsets(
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
    """Clock offset of every phone against a building-wide time base, with uncertainty.

    Not in the seed (its phones shared one shake table and one clock); needed
    because a clock offset dt moves a floor's displacement by about v dt.

    Parameters
    ----------
    records : P horizontal accelerations, m/s^2, each sampled at ``fs`` on its
        phone's own clock, sample k at phone time ``start_s[p] + k / fs``; NaN
        where absent. One common axis (the chain rotates phones first).
    floors : floor of each record (any integers).
    fs : sampling rate, Hz.
    weights : optional per-sample weights in [0, 1] per record (0 where a phone
        is suspected of sliding or the data is bad).
    start_s : phone-clock time of each record's first sample, s (default 0).
    max_offset_s : largest offset difference searched between two phones, s.
    within_band_hz : band of the within-floor correlation, Hz.
    floor_band_hz : band of the fine across-floor step, Hz: it should hold the
        ground motion and the first mode(s) (default up to 1.5 Hz, for a first
        period near 1 s; scale the top with 1 / T1).
    coarse_band_hz : band of the coarse across-floor step, Hz: at and below
        about half the first-mode frequency floors move nearly in phase.
    floor_rank : signals mixed into the floor motions in ``floor_band_hz``
        (2: the ground motion and the first mode).
    clock_sd_s, clock_outlier_prob, clock_outlier_max_s : the prior on a
        phone's own clock: N(0, clock_sd_s) for an NTP-synced phone, with
        probability ``clock_outlier_prob`` uniform in +/- clock_outlier_max_s.
    cross_floor_sd_s : least systematic error granted to a floor's time base, s.
    min_correlation : pairs whose correlation peak is lower are not used.
    n_segments : segments of the jackknife that gives each lag's sd.

    Method
    ------
    1. Within a floor every phone on a desk feels the same motion: each pair
       is cross-correlated in ``within_band_hz`` (sub-sample peak, jackknife
       sd) and the pairwise lags are solved for the phones' relative offsets
       by iteratively reweighted least squares (Huber), which rejects a phone
       that disagrees with its floor mates (sliding, a bump).
    2. Each floor's phones, shifted by those relative offsets, are averaged
       into a floor stack whose time base is the mean offset of its phones.
       Coarse: every pair of stacks, low-passed to ``coarse_band_hz``, is
       cross-correlated within +/- ``max_offset_s`` (this catches a floor
       whose phones are all far off). Fine (with at least ``floor_rank`` + 1
       floors): a linear, classically damped building moves every floor as an
       instantaneous mix of a few common signals (ground motion, modal
       accelerations), so each stack, moved by its time base, is fitted by
       the rank-``floor_rank`` principal subspace of the other stacks in
       ``floor_band_hz`` and the time base maximising the explained energy is
       kept (``_subspace_delays``); no in-phase assumption is needed. Each
       floor's sd adds, in quadrature to the delete-one-segment jackknife, a
       systematic term: the larger of ``cross_floor_sd_s`` and the change of
       the result when the band's top moves by -25 % and +25 % (the model is
       only approximate: higher modes, yielding). With fewer floors the
       coarse lags are used, with the same kind of sd.
    3. The lags fix every offset relative to the others; the phones' own clocks
       anchor the whole: each phone's clock is an observation "offset = 0"
       weighted by the posterior probability that it is NTP-synced (a
       two-component mixture, refitted until it settles). So the time base is
       in effect the consensus of the NTP-synced clocks, and a phone off by
       0.8 s is recognised as an outlier and corrected by correlation rather
       than dragging the others. The offsets are the weighted least-squares
       solution, their covariance its inverse normal matrix.

    The anti-alias filter of a phone delays its record by about one output
    sample; phones of different models therefore show that delay difference
    in their offsets, which is what aligning their records needs.
    A phone's clock rate error (tens of ppm) is neglected: a few ms per minute.
    """
    fs = sampling_rate_hz(fs)
    recs = [_as_record(r, f"records[{k}]") for k, r in enumerate(records)]
    n_ph = len(recs)
    if n_ph == 0:
        raise ValueError("estimate_clock_offsets needs at least one record.")
    fl = [int(f) for f in floors]
    if len(fl) != n_ph:
        raise ValueError(f"floors must give one floor per record ({n_ph}), got {len(fl)}.")
    starts = np.zeros(n_ph) if start_s is None else np.asarray(start_s, dtype=float)
    if starts.shape != (n_ph,) or not np.all(np.isfinite(starts)):
        raise ValueError(f"start_s must hold {n_ph} finite times, got {start_s!r}.")
    ws = [None] * n_ph if weights is None else list(weights)
    if len(ws) != n_ph:
        raise ValueError(f"weights must have one entry per record ({n_ph}), got {len(ws)}.")
    for name, value in (("clock_sd_s", clock_sd_s), ("clock_outlier_max_s", clock_outlier_max_s),
                        ("max_offset_s", max_offset_s)):  # fmt: skip
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be finite and > 0 s, got {value}.")
    if not 0.0 <= clock_outlier_prob < 1.0:
        raise ValueError(f"clock_outlier_prob must be in [0, 1), got {clock_outlier_prob}.")

    notes: list[str] = []
    raw_w = [_weights(r, w, f"weights[{k}]") for k, (r, w) in enumerate(zip(recs, ws, strict=True))]
    usable = [float(w.sum()) >= 4.0 * fs for w in raw_w]  # at least ~4 s of data
    for p in range(n_ph):
        if not usable[p]:
            notes.append(f"phone {p}: under 4 s of usable samples; offset from its clock only.")
    band = [_bandpass(r, w, fs, within_band_hz) for r, w in zip(recs, raw_w, strict=True)]
    max_lag = max(1, round(max_offset_s * fs))
    # Pairs share phones, so their errors are not independent; inflating each
    # pair's sd by sqrt(k/2) keeps k phones from counting as k(k-1)/2 pairs.
    obs: list[_Obs] = []
    relative = np.zeros(n_ph)  # offset relative to the floor's stack
    in_stack = np.zeros(n_ph, dtype=bool)
    floor_ids = sorted(set(fl))
    for f in floor_ids:
        members = [p for p in range(n_ph) if fl[p] == f and usable[p]]
        pair_obs = []
        for ai, p in enumerate(members):
            for q in members[ai + 1 :]:
                est = _lag(*band[q], *band[p], fs, max_lag, 0.5, n_segments)
                if not (math.isfinite(est.lag_s) and math.isfinite(est.sd_s)) or est.at_edge:
                    notes.append(f"floor {f}: phones {p} and {q} found no correlation peak.")
                    continue
                if est.correlation < min_correlation:
                    notes.append(
                        f"floor {f}: phones {p} and {q} correlate at {est.correlation:.2f} only;"
                        " pair not used."
                    )
                    continue
                # lag of p against q (arrays) -> o_p - o_q, see the module docstring.
                value = est.lag_s + starts[p] - starts[q]
                sd = math.hypot(est.sd_s, 0.02 / fs) * math.sqrt(max(1.0, len(members) / 2.0))
                pair_obs.append(_Obs({p: 1.0, q: -1.0}, value, sd))
        kept, rel, pair_weight = _robust_floor(members, pair_obs)
        for p in members:
            if p not in kept:
                notes.append(
                    f"floor {f}: phone {p} is not consistently linked to its floor mates "
                    "(sliding? no correlation?); not stacked."
                )
        # Down-weighted pairs stay in, with the sd the robust fit gave them.
        obs.extend(
            _Obs(o.coef, o.value, o.sd / math.sqrt(wt))
            for o, wt in zip(pair_obs, pair_weight, strict=True)
            if wt > 0
        )
        for p in kept:
            relative[p] = rel[p]
            in_stack[p] = True

    # Floor stacks: phones moved onto their floor's mean time base and averaged.
    stacks: dict[int, tuple[np.ndarray, np.ndarray, list[int]]] = {}
    for f in floor_ids:
        members = [p for p in range(n_ph) if fl[p] == f and in_stack[p]]
        if not members:
            continue
        length = max(recs[p].size for p in members)
        total = np.zeros(length)
        weight = np.zeros(length)
        for p in members:
            # Phone p's axis is the floor's axis shifted by relative[p] - (start shift).
            moved = _sample_at(recs[p], np.arange(length) + (relative[p] - starts[p]) * fs)
            wp = _sample_at(raw_w[p], np.arange(length) + (relative[p] - starts[p]) * fs)
            ok = np.isfinite(moved) & np.isfinite(wp) & (wp > 0)
            total[ok] += wp[ok] * moved[ok]
            weight[ok] += wp[ok]
        stack = np.where(weight > 0, total / np.maximum(weight, 1e-300), np.nan)
        stacks[f] = (stack, np.minimum(weight, 1.0), members)

    floor_lag: dict[tuple[int, int], float] = {}
    stacked = sorted(stacks)
    n_fl = len(stacked)
    # Stack f's time base m_f is the mean offset of its phones (relative offsets
    # average to zero), so m_f = sum_p o_p / k_f: a linear observation in o.
    mean_coef = {f: {p: 1.0 / len(stacks[f][2]) for p in stacks[f][2]} for f in stacked}

    # Coarse: every pair of floor stacks in the low band, searched widely; it
    # catches a whole floor off by up to max_offset_s.
    coarse: list[tuple[int, int, float, float]] = []
    for a, f in enumerate(stacked):
        for g in stacked[a + 1 :]:
            bf = _bandpass(stacks[f][0], stacks[f][1], fs, coarse_band_hz)
            bg = _bandpass(stacks[g][0], stacks[g][1], fs, coarse_band_hz)
            est = _lag(*bg, *bf, fs, max_lag, 0.5, n_segments)
            if not (math.isfinite(est.lag_s) and math.isfinite(est.sd_s)) or est.at_edge:
                notes.append(f"floors {f} and {g}: no correlation peak in {coarse_band_hz} Hz.")
            elif est.correlation < min_correlation:
                notes.append(
                    f"floors {f} and {g}: correlate at {est.correlation:.2f} only; not linked."
                )
            else:
                floor_lag[(f, g)] = est.lag_s
                # Floors are in phase only as the frequency goes to zero: the change
                # of the lag when the band's top is halved shows how far off it is.
                half = (coarse_band_hz[0], max(1.5 * coarse_band_hz[0], coarse_band_hz[1] / 2))
                hf = _bandpass(stacks[f][0], stacks[f][1], fs, half)
                hg = _bandpass(stacks[g][0], stacks[g][1], fs, half)
                low = _lag(*hg, *hf, fs, max(2, round(0.25 * fs)), 0.5, 0,
                           center=round(est.lag_s * fs))  # fmt: skip
                spread = abs(low.lag_s - est.lag_s) if math.isfinite(low.lag_s) else 0.0
                systematic = max(cross_floor_sd_s, spread)
                sd = math.hypot(est.sd_s, systematic) * math.sqrt(max(1.0, n_fl / 2.0))
                coarse.append((stacked.index(f), stacked.index(g), est.lag_s, sd))

    cross: list[_Obs] = []  # floor-to-floor observations, checked against the clocks below
    fine = None
    if n_fl - 1 >= floor_rank and coarse:
        init = _relative_floor_times(n_fl, coarse)
        fine = _subspace_delays(
            [stacks[f][0] for f in stacked],
            [stacks[f][1] for f in stacked],
            fs,
            floor_band_hz,
            floor_rank,
            init,
            n_segments,
        )
    if fine is not None:
        # Fine: each floor against the rank-r subspace of the others (floor
        # motions are mixtures of a few common signals: the ground motion and
        # the modal responses), which holds with no phase assumption.
        delta, jk_sd = fine
        variants = []
        for factor in (0.75, 1.25):
            alt_band = (floor_band_hz[0], floor_band_hz[1] * factor)
            alt = _subspace_delays(
                [stacks[f][0] for f in stacked],
                [stacks[f][1] for f in stacked],
                fs,
                alt_band,
                floor_rank,
                delta,
                0,
            )
            if alt is not None:
                variants.append(alt[0])
        spread = np.max(np.abs(np.array(variants) - delta), axis=0) if variants else 0.0
        systematic = np.maximum(cross_floor_sd_s, spread)
        for k, f in enumerate(stacked):
            coef = {p: c * 1.0 for p, c in mean_coef[f].items()}
            for g in stacked:
                for q, c in mean_coef[g].items():
                    coef[q] = coef.get(q, 0.0) - c / n_fl
            sd = math.hypot(jk_sd[k], systematic[k])
            cross.append(_Obs(coef, float(delta[k]), sd))
    else:
        if n_fl > 1 and coarse:
            notes.append(
                f"{n_fl} floors only: floor-to-floor offsets from the {coarse_band_hz} Hz band "
                "assume floors move in phase there."
            )
        for a, g, lag_s, sd in coarse:
            f_a, f_g = stacked[a], stacked[g]
            coef = dict(mean_coef[f_a])
            for q, c in mean_coef[f_g].items():
                coef[q] = coef.get(q, 0.0) - c
            cross.append(_Obs(coef, lag_s, sd))

    obs.extend(
        _checked_against_clocks(
            n_ph,
            obs,
            cross,
            clock_sd_s,
            clock_outlier_prob,
            clock_outlier_max_s,
            notes,
            relative_to_mean=fine is not None,
        )
    )
    offset, cov, trusted = _solve_with_clock_prior(
        n_ph, obs, clock_sd_s, clock_outlier_prob, clock_outlier_max_s
    )
    linked = np.zeros(n_ph, dtype=bool)
    for o in obs:
        for p in o.coef:
            linked[p] = True
    for p in np.flatnonzero(~trusted):
        notes.append(f"phone {p}: own clock is off by {offset[p]:+.3f} s; corrected.")
    return ClockOffsets(
        offset_s=offset,
        sd_s=np.sqrt(np.diag(cov)),
        covariance_s2=cov,
        clock_trusted=trusted,
        linked=linked,
        floor_lag_s=floor_lag,
        notes=tuple(notes),
    )


def _relative_floor_times(n_fl: int, pairs: list[tuple[int, int, float, float]]) -> np.ndarray:
    """Floor time bases (mean zero) from pairwise lags m_f - m_g, least squares."""
    a = np.zeros((len(pairs) + 1, n_fl))
    b = np.zeros(len(pairs) + 1)
    for r, (f, g, lag_s, sd) in enumerate(pairs):
        a[r, f], a[r, g], b[r] = 1.0 / sd, -1.0 / sd, lag_s / sd
    a[-1, :] = 1.0 / min(p[3] for p in pairs)
    return np.linalg.lstsq(a, b, rcond=None)[0]


def _subspace_delays(
    stacks: list[np.ndarray],
    weights: list[np.ndarray],
    fs: float,
    band_hz: tuple[float, float],
    rank: int,
    init_s: np.ndarray,
    n_segments: int,
    search_s: float = 0.1,
    n_iter: int = 8,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Time base of each floor stack (mean zero), s, and its jackknife sd, s.

    Floor f's stack, moved earlier by m_f, is predicted from the rank-``rank``
    principal subspace of the other floors (each moved by its current m); m_f
    maximises the fraction of its energy that subspace explains, searched
    within +/- ``search_s`` of the current value and refined by a parabola.
    Sweeps over the floors repeat ``n_iter`` times. For a linear, classically
    damped building every floor's absolute acceleration is an instantaneous
    mix of the ground motion and the modal accelerations, so in a band that
    holds the ground motion and the first mode(s) the aligned stacks have
    rank about 1 + modes, with no in-phase assumption. None if unusable.
    """
    n_fl = len(stacks)
    length = min(s.size for s in stacks)
    vals = []
    for s, w in zip(stacks, weights, strict=True):
        v, wt = _bandpass(s[:length], w[:length], fs, band_hz)
        vals.append(v * wt)
    x = np.array(vals)
    if not np.all(np.sum(x * x, axis=1) > 0):
        return None
    grid = np.arange(length, dtype=float)
    m = np.asarray(init_s, dtype=float) * fs
    search = max(2, round(search_s * fs))

    def moved(f: int, d: float) -> np.ndarray:
        return np.interp(grid + d, grid, x[f], left=0.0, right=0.0)

    def basis(f: int) -> np.ndarray:
        others = np.array([moved(g, m[g]) for g in range(n_fl) if g != f])
        # right singular vectors via the small Gram matrix (floors x floors):
        # the same subspace as an SVD of the long matrix, at a fraction of the cost
        eigval, eigvec = np.linalg.eigh(others @ others.T)
        top = np.argsort(eigval)[::-1][:rank]
        return (eigvec[:, top].T @ others) / np.sqrt(np.maximum(eigval[top], 1e-300))[:, None]

    n_seg = n_segments if n_segments >= 2 else 1
    # first sample of each of the n_seg contiguous segments (each holds length // n_seg or more)
    seg_starts = -(-np.arange(n_seg) * length // n_seg)

    def explained(z: np.ndarray, f: int, lags: np.ndarray) -> np.ndarray:
        """(lags, segments, 2): per segment, the energy of x[f] moved by each lag that the
        subspace ``z`` explains, and its whole energy (all lags at once)."""
        pad = int(np.max(np.abs(lags)))
        windows = sliding_window_view(np.pad(x[f], pad), length)
        s = windows[pad + lags.astype(int)]  # row k: x[f][i + lags[k]], zero outside
        proj = (s @ z.T) @ z  # each row's projection onto the subspace
        out = np.empty((lags.size, n_seg, 2))
        out[:, :, 0] = np.add.reduceat(s * proj, seg_starts, axis=1)
        out[:, :, 1] = np.add.reduceat(s * s, seg_starts, axis=1)
        return out

    for _ in range(n_iter):
        new = m.copy()
        for f in range(n_fl):
            z = basis(f)
            centre = round(m[f])
            lags = np.arange(centre - search, centre + search + 1)
            parts = explained(z, f, lags)
            r2 = parts[:, :, 0].sum(axis=1) / parts[:, :, 1].sum(axis=1)
            k = int(np.argmax(r2))
            if 0 < k < lags.size - 1:
                new[f] = lags[k] + float(_parabolic(r2[k - 1], r2[k], r2[k + 1]))
            else:
                new[f] = lags[k]
        new -= new.mean()
        converged = np.max(np.abs(new - m)) < 1e-3
        m = new
        if converged:
            break

    sd = np.full(n_fl, np.nan)
    if n_segments >= 2:
        for f in range(n_fl):
            z = basis(f)
            k0 = round(m[f])
            parts = explained(z, f, np.array([k0 - 1, k0, k0 + 1]))
            loo = parts.sum(axis=1, keepdims=True) - parts
            r2 = loo[:, :, 0] / loo[:, :, 1]
            d = _parabolic(r2[0], r2[1], r2[2])
            kk = d.size
            sd[f] = math.sqrt((kk - 1) / kk * float(np.sum((d - d.mean()) ** 2))) / fs
    return m / fs, sd


def _robust_floor(
    members: list[int], pair_obs: list[_Obs]
) -> tuple[set[int], dict[int, float], list[float]]:
    """Relative offsets (mean zero) of a floor's phones from pair lags; Huber IRLS.

    Returns the phones kept (linked, and not only through outlying pairs),
    their offsets relative to the kept phones' mean, and each pair's final
    Huber weight (0 for a pair outside the linked group).
    """
    if not members:
        return set(), {}, []
    if not pair_obs:
        # No usable pair: only the first phone can define the floor's stack.
        return {members[0]}, {members[0]: 0.0}, []
    # Phones reachable through pairs from the best-connected phone.
    counts = {p: sum(p in o.coef for o in pair_obs) for p in members}
    root = max(members, key=lambda p: counts[p])
    comp = {root}
    grew = True
    while grew:
        grew = False
        for o in pair_obs:
            keys = set(o.coef)
            if keys & comp and not keys <= comp:
                comp |= keys
                grew = True
    idx = {p: k for k, p in enumerate(sorted(comp))}
    rows = [o for o in pair_obs if set(o.coef) <= comp]
    a = np.zeros((len(rows) + 1, len(idx)))
    b = np.zeros(len(rows) + 1)
    sd = np.ones(len(rows) + 1)
    for r, o in enumerate(rows):
        for p, c in o.coef.items():
            a[r, idx[p]] = c
        b[r], sd[r] = o.value, o.sd
    a[-1, :] = 1.0  # gauge: mean zero
    huber = np.ones(len(rows) + 1)
    x = np.zeros(len(idx))
    for _ in range(20):
        w = huber / sd
        x = np.linalg.lstsq(a * w[:, None], b * w, rcond=None)[0]
        z = np.abs(a @ x - b) / sd
        new = np.where(z <= 2.5, 1.0, 2.5 / np.maximum(z, 1e-300))
        new[-1] = 1.0
        if np.allclose(new, huber):
            break
        huber = new
    # A phone all of whose pairs are down-weighted below 1/4 disagrees with the floor.
    kept = set()
    for p in comp:
        pw = [huber[r] for r, o in enumerate(rows) if p in o.coef]
        if len(comp) <= 2 or max(pw) > 0.25:
            kept.add(p)
    offs = {p: float(x[idx[p]]) for p in kept}
    mean = float(np.mean(list(offs.values())))
    row_of = {id(o): r for r, o in enumerate(rows)}
    weights = [float(huber[row_of[id(o)]]) if id(o) in row_of else 0.0 for o in pair_obs]
    return kept, {p: v - mean for p, v in offs.items()}, weights


CROSS_FLOOR_OUTLIER_Z = 3.0
"""A floor-to-floor observation this many sd away from what the clocks say is dropped."""


def _checked_against_clocks(
    n_ph: int,
    within: list[_Obs],
    cross: list[_Obs],
    clock_sd_s: float,
    outlier_prob: float,
    outlier_max_s: float,
    notes: list[str],
    *,
    relative_to_mean: bool,
) -> list[_Obs]:
    """The floor-to-floor observations, screened by the phones' own clocks.

    The floors' time bases are known twice, independently: from the
    floor-to-floor correlation (a model of the building's motion, which
    yielding, higher modes and sliding break) and from the NTP clocks of the
    floor's phones (about ``clock_sd_s / sqrt(k)`` for k synced phones). On
    10 bench buildings the model's floor errors had a median rms of 31 ms, up
    to a few hundred ms where a strongly yielding building broke it, while its
    own sd (jackknife, band changes) claimed a few ms; the clocks alone gave
    10 ms. Each observation's residual against the clocks-only solution is
    r = value - coef.x0, of variance sd^2 + coef' C0 coef. The spread of the
    residuals (robust: 1.4826 MAD about their median) beyond that variance is
    the model's systematic error; an observation more than
    ``CROSS_FLOOR_OUTLIER_Z`` sd (that error included) from the clocks is
    dropped (median rms 31 -> 8 ms). The kept ones keep their own sd: adding
    the spread to it as well, so that the clocks pull every floor, made the
    drifts of the 27 bench buildings worse (median error 11.1 -> 11.8 %).

    Only floors with at least two synced phones are screened and enter the
    spread (a lone phone's clock may be the one that is off). With fewer than
    three such observations the spread cannot be estimated and only the screen
    applies. ``relative_to_mean``: the observations are each floor against the
    mean of all floors (the fine step), so a floor far off shifts all the
    others by its share of the mean; their median residual is that shift and
    is taken out of the kept values.
    """
    if not cross:
        return []
    x0, cov0, synced = _solve_with_clock_prior(
        n_ph, within, clock_sd_s, outlier_prob, outlier_max_s
    )
    resid, var_pred, supported = [], [], []
    for o in cross:
        c = np.zeros(n_ph)
        for p, v in o.coef.items():
            c[p] = v
        resid.append(o.value - float(c @ x0))
        var_pred.append(float(c @ cov0 @ c))
        # The clocks can overrule the lag only where each floor it ties has two or
        # more synced phones that agree: one phone's clock may itself be off by a second,
        # and a whole floor of agreeing clocks all off together is what is improbable.
        sides = [c > 0] if relative_to_mean else [c > 0, c < 0]
        supported.append(all(int(np.sum(synced & side)) >= 2 for side in sides))
    r = np.array(resid)
    v = np.array(var_pred)
    sd = np.array([o.sd for o in cross])
    ok = np.array(supported)
    centre = float(np.median(r[ok])) if relative_to_mean and ok.sum() >= 3 else 0.0
    systematic2 = 0.0
    if ok.sum() >= 3:
        spread = 1.4826 * float(np.median(np.abs(r[ok] - np.median(r[ok]))))
        systematic2 = max(0.0, spread**2 - float(np.median(sd[ok] ** 2 + v[ok])))
    kept = []
    for o, ri, vi, si, sup in zip(cross, r, v, sd, ok, strict=True):
        inflated = math.sqrt(si**2 + systematic2)
        z = abs(ri - centre) / math.sqrt(inflated**2 + vi)
        if sup and z > CROSS_FLOOR_OUTLIER_Z:
            notes.append(
                f"a floor-to-floor lag {ri * 1e3:+.0f} ms from the phones' clocks "
                f"({z:.1f} sd) was dropped."
            )
            continue
        kept.append(_Obs(o.coef, o.value - centre, si))
    if systematic2 > 0:
        notes.append(
            f"floor-to-floor lags scatter {math.sqrt(systematic2) * 1e3:.1f} ms beyond their "
            "own sd against the clocks; the screen allowed for it."
        )
    return kept


def _solve_with_clock_prior(
    n_ph: int, obs: list[_Obs], clock_sd_s: float, outlier_prob: float, outlier_max_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted least squares of the lag observations plus each phone's clock prior.

    The prior "o_p = 0" has precision r_p / clock_sd^2 + (1 - r_p) / var_uniform,
    r_p the posterior probability that phone p's clock is NTP-synced; r_p and
    the solution are refitted in turn. Returns (offsets, covariance, trusted).
    """
    a = np.zeros((len(obs), n_ph))
    b = np.zeros(len(obs))
    w_obs = np.zeros(len(obs))
    for r, o in enumerate(obs):
        for p, c in o.coef.items():
            a[r, p] += c
        b[r], w_obs[r] = o.value, 1.0 / o.sd**2
    normal_obs = a.T @ (a * w_obs[:, None])
    rhs_obs = a.T @ (b * w_obs)
    var_uniform = outlier_max_s**2 / 3.0
    density_out = outlier_prob / (2.0 * outlier_max_s)

    # Start: the lags alone (gauge left free), then each connected group of phones
    # moved so that its median clock reads zero: robust to a minority of outliers.
    x = np.linalg.lstsq(normal_obs + 1e-12 * np.eye(n_ph) * max(1.0, np.trace(normal_obs)),
                        rhs_obs, rcond=None)[0]  # fmt: skip
    for group in _groups(n_ph, obs):
        x[group] -= np.median(x[group])

    resp = np.ones(n_ph)
    cov = np.eye(n_ph) * clock_sd_s**2
    for _ in range(50):
        dens_in = (
            (1.0 - outlier_prob)
            * np.exp(-0.5 * (x / clock_sd_s) ** 2)
            / (math.sqrt(2.0 * math.pi) * clock_sd_s)
        )
        inside = np.abs(x) <= outlier_max_s
        new = dens_in / (dens_in + np.where(inside, density_out, 0.0) + 1e-300)
        precision = new / clock_sd_s**2 + (1.0 - new) / var_uniform
        normal = normal_obs + np.diag(precision)
        cov = np.linalg.inv(normal)
        x_new = cov @ rhs_obs
        done = np.allclose(new, resp, atol=1e-6) and np.allclose(x_new, x, atol=1e-9)
        x, resp = x_new, new
        if done:
            break
    return x, 0.5 * (cov + cov.T), resp > 0.5


def _groups(n_ph: int, obs: list[_Obs]) -> list[np.ndarray]:
    """Connected groups of phones, linked by sharing an observation."""
    parent = list(range(n_ph))

    def find(p: int) -> int:
        while parent[p] != p:
            parent[p] = parent[parent[p]]
            p = parent[p]
        return p

    for o in obs:
        keys = list(o.coef)
        for q in keys[1:]:
            parent[find(q)] = find(keys[0])
    roots: dict[int, list[int]] = {}
    for p in range(n_ph):
        roots.setdefault(find(p), []).append(p)
    return [np.array(g) for g in roots.values()]
