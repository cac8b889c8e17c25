"""NaN-aware correlation of phone records: lags between two records (seed §5.2.2).

Records are 1-D arrays sampled uniformly at ``fs`` (Hz). NaN marks a missing
sample (a freeze, a gap left by resampling): the sample is *absent*, never
zero. Correlations are masked normalised cross-correlations (Padfield 2012):
a NaN is zero-filled and carries weight 0, and each lag is normalised over the
samples both records actually hold there, so a gap neither adds a fake match
nor dilutes the correlation. An optional per-sample weight in [0, 1] (e.g. 0
where a phone is suspected of sliding) enters the same way.

A *lag* ``lag_s`` of a record against a reference means
``record(t) ~ reference(t - lag_s)``: the record is late by ``lag_s``, and
``shift(record, lag_s, fs=fs)`` puts it back on the reference's axis.

The public primitives (:func:`masked_xcorr`, :func:`xcorr_lag`,
:func:`shift`) check their input; the building blocks below them
(:func:`masked_ncc`, :func:`peak_lag`, :func:`bandpass`, ...) take
prepared arrays and are shared by :mod:`pipeline.timebase.clock_offsets` and
the seed's reproductions (:mod:`pipeline.seedrepro`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import fft as sp_fft
from scipy import signal

from pipeline.arrays import fill_gaps, sample_linear
from pipeline.checks import sampling_rate_hz
from pipeline.filters import butter_sos

__all__ = ["LagEstimate", "masked_xcorr", "shift", "xcorr_lag"]


def as_record(x: object, name: str, *, min_len: int = 2) -> np.ndarray:
    """``x`` as a 1-D float record of at least ``min_len`` samples; ValueError naming it if not."""
    arr = np.asarray(x, dtype=float)
    if arr.ndim != 1 or arr.size < min_len:
        raise ValueError(
            f"{name} must be a 1-D array of at least {min_len} samples, got shape {arr.shape}."
        )
    if np.any(np.isinf(arr)):
        raise ValueError(f"{name} holds infinite samples; mark missing samples with NaN.")
    return arr


def sample_weights(x: np.ndarray, weight: object | None, name: str) -> np.ndarray:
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


def bandpass(
    x: np.ndarray, weight: np.ndarray, fs: float, band_hz: tuple[float, float] | None
) -> tuple[np.ndarray, np.ndarray]:
    """Zero-phase band-pass of a NaN-marked record; returns (zero-filled values, weight).

    Butterworth of order 4, forward and backward; ``band_hz`` = (0, high) is a
    low-pass, None no filter. Gaps are bridged for the filter
    (:func:`pipeline.arrays.fill_gaps`) and stay masked by the weight.
    """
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
    if not np.any(weight > 0):  # nothing held: nothing to filter
        return np.zeros_like(x), weight
    filtered = signal.sosfiltfilt(sos, fill_gaps(x))
    return np.where(weight > 0, filtered, 0.0), weight


def masked_ncc(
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


def parabolic_vertex(c_minus: np.ndarray, c0: np.ndarray, c_plus: np.ndarray) -> np.ndarray:
    """Vertex offset in [-1, 1] samples of the parabola through three equally spaced values."""
    den = c_minus - 2.0 * c0 + c_plus
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.where(den < 0, 0.5 * (c_minus - c_plus) / den, 0.0)
    return np.clip(np.nan_to_num(delta), -1.0, 1.0)


def segment_ncc(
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
    x = as_record(reference, "reference")
    y = as_record(record, "record")
    u = sample_weights(x, reference_weight, "reference_weight")
    v = sample_weights(y, record_weight, "record_weight")
    max_lag = max_lag_samples(max_lag_s, fs, x.size, y.size)
    lags, ncc = masked_ncc(np.where(u > 0, np.nan_to_num(x), 0.0), u,
                            np.where(v > 0, np.nan_to_num(y), 0.0), v,
                            max_lag, min_overlap)  # fmt: skip
    return lags / fs, ncc


def max_lag_samples(max_lag_s: float | None, fs: float, n: int, m: int) -> int:
    longest = max(n, m) - 1
    if max_lag_s is None:
        return longest
    if not (math.isfinite(max_lag_s) and max_lag_s >= 0):
        raise ValueError(f"max_lag_s must be finite and >= 0 s, got {max_lag_s}.")
    return min(round(max_lag_s * fs), longest)


def peak_lag(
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
    lags, ncc = masked_ncc(x, u, y, v, max_lag, min_overlap)
    if not np.any(np.isfinite(ncc)):
        return LagEstimate(math.nan, math.nan, math.nan, False)
    k = int(np.argmax(ncc))
    at_edge = k == 0 or k == ncc.size - 1
    if at_edge or not (np.isfinite(ncc[k - 1]) and np.isfinite(ncc[k + 1])):
        return LagEstimate((lags[k] + center) / fs, float(ncc[k]), math.nan, True)
    delta = float(parabolic_vertex(ncc[k - 1], ncc[k], ncc[k + 1]))
    sd = math.nan
    if n_segments >= 2:
        loo = np.stack([segment_ncc(x, u, y, v, int(lags[k]) + d, n_segments)[1]
                        for d in (-1, 0, 1)])  # fmt: skip
        d_loo = parabolic_vertex(loo[0], loo[1], loo[2])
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
    x = as_record(reference, "reference")
    y = as_record(record, "record")
    u = sample_weights(x, reference_weight, "reference_weight")
    v = sample_weights(y, record_weight, "record_weight")
    xf, u = bandpass(x, u, fs, band_hz)
    yf, v = bandpass(y, v, fs, band_hz)
    max_lag = max_lag_samples(max_lag_s, fs, x.size, y.size)
    return peak_lag(xf, u, yf, v, fs, max_lag, min_overlap, n_segments)


def shift(record: np.ndarray, lag_s: float, *, fs: float, n_out: int | None = None) -> np.ndarray:
    """The record moved earlier by ``lag_s``: out(t) = record(t + lag_s).

    Undoes a lag from ``xcorr_lag`` (and a clock offset from
    ``estimate_clock_offsets``). Linear interpolation; NaN where the shifted
    record has no data. ``n_out`` samples (default: the record's length).
    """
    fs = sampling_rate_hz(fs)
    x = as_record(record, "record")
    if not math.isfinite(lag_s):
        raise ValueError(f"lag_s must be finite, got {lag_s}.")
    n_out = x.size if n_out is None else int(n_out)
    return sample_linear(x, np.arange(n_out) + lag_s * fs)
