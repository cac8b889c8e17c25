"""Segmentation and the 16 window features of the stick/slip classifiers (seed §4.3.3-4.3.4).

A phone's record is cut into windows, each window is described by 16 numbers, a classifier
labels each window sliding or sticking, and every sample takes its window's label
(:func:`windows_to_mask`). This module does the cutting and the describing.

Signal (what the features see)
------------------------------
The seed's shake table moved along one axis with the phone aligned to it. A phone in a
building lies at any angle on its desk, and the contract only promises x along the building
axis nominally, so the signal is the horizontal acceleration projected on its *principal
horizontal axis* (:func:`principal_acceleration`): the unit eigenvector of the largest
eigenvalue of the 2 x 2 covariance of (x, y) over the valid samples. The covariance is
dominated by the strong shaking, so this is the direction the floor (and a sliding phone)
moved most; for a phone lying square it is x. The eigenvector's sign is fixed so that its
x-component is >= 0 (then a phone lying square gets +x, and the result does not depend on the
eigen-solver's sign). Missing samples (NaN) stay NaN there; for the features they are filled
by linear interpolation (constant beyond the ends, :func:`pipeline.arrays.fill_gaps`) and the
classifiers' masks are False at them anyway.

Velocity (seed §4.3.4: "integrated once")
-----------------------------------------
:func:`velocity` integrates the acceleration by the trapezoidal rule and removes the drift
with a zero-phase 4th-order Butterworth high-pass at ``VELOCITY_HIGHPASS_HZ`` = 0.1 Hz
(``scipy.signal.sosfiltfilt``) over the whole record. Any residual bias b (the pre-event mean is
removed, but a phone that slid may have turned) integrates to a ramp b t that would otherwise
dominate every velocity feature late in the record. A per-window mean removal would also
remove drift, but it would make the velocity *mean* feature identically zero; the high-pass
keeps it. 0.1 Hz passes the floor motion (building periods up to ~3 s) and a sliding phone's
velocity ramp (tenths of a second) nearly unchanged.

Windows (seed §4.3.3)
---------------------
- Zero crossing (:func:`zero_crossing_windows`): segments bounded by the sign changes of the
  acceleration, the seed's "transitions associated with sliding reversals". On a building
  record most of the time is pre- and post-event noise, whose sign flips every sample or two;
  a window boundary is therefore placed only where the acceleration crosses from beyond
  -h to beyond +h (or back), a Schmitt trigger with ``hysteresis_m_s2`` = h
  (``ZC_HYSTERESIS_M_S2`` = 0.1 m/s^2, the order of the denoised noise of seed Table 4-1's
  phones). The boundary sits at the last actual sign change before the level is passed, so
  during shaking the windows are exactly the seed's half-cycles; h = 0 gives every sign change.
- Fixed windows (:func:`fixed_windows`): consecutive, non-overlapping windows of
  ``window_s`` (0.25, 0.5, 0.75, 1, 2, 3 s; ``round(window_s * fs)`` samples); the last,
  shorter remainder is a window of its own so that every sample gets a label.

Majority labels cap what any window classifier can reach: sliding runs in buildings are
short against most windows, so a window's majority label misses the sliding samples of the
runs it holds, the more the longer the window (figures: docs/design-notes.md).

Windows always tile the record: ``bounds`` is a (k, 2) int array of ``[start, stop)`` with
``bounds[0, 0] = 0``, ``bounds[i, 1] = bounds[i + 1, 0]`` and ``bounds[-1, 1] = n``.

Features (seed §4.3.4), the same 8 on acceleration (m/s^2) and on velocity (m/s)
--------------------------------------------------------------------------------
For a window x_1..x_L sampled at fs:

1. ``mean``: (1/L) sum x_i;
2. ``std``: population standard deviation (ddof = 0, so a 1-sample window has 0);
3. ``range``: max - min;
4. ``skewness``: the biased moment estimator m_3 / m_2^(3/2) (MATLAB's ``skewness``
   default and ``scipy.stats.skew(bias=True)``); 0 for a constant window;
5. ``sq_sum_p25``: "the squared sum of the magnitude of data below 25 cumulative percentage",
   read as: P = the 25th percentile of the magnitudes |x_i| within the window (numpy's linear
   interpolation), then sum of x_i^2 over the samples with |x_i| <= P, times 1/fs;
6. ``sq_sum_p75``: the same with the 75th percentile.
   The 1/fs makes both sums time integrals (units^2 s), so that a 100 Hz and a 200 Hz phone give
   the same value for the same motion; for a 1 Hz signal they are the plain sums.
7. ``wavelet_energy``: energy of the detail coefficients of a discrete wavelet decomposition
   (``pywt.wavedec``, Haar 'db1', mode 'periodization', which is orthogonal so that energies
   add up): sum over levels 1..J of sum d_j^2, times 1/fs. J = ``wavelet_level(fs)``: the
   level whose approximation band is 0-12.5 Hz (``WAVELET_BAND_HZ``; J = 2 at 100 Hz, 3 at 200
   Hz), so the feature is the energy above 12.5 Hz at both rates (a friction plateau is flat,
   the edges of a stick/slip transition are sharp). Haar is the shortest wavelet, so the
   shortest zero-crossing windows can still be decomposed; J is lowered to floor(log2 L)
   for windows shorter than 2^J samples, and a 1-sample window has energy 0.
8. ``packet_entropy``: Shannon entropy of the wavelet-packet energy distribution
   (``pywt.WaveletPacket``, 'db1', 'periodization', level J as above): e_k = sum of the
   squared coefficients of node k of level J (2^J nodes), p_k = e_k / sum e, H = -sum p_k ln
   p_k (nats, 0 ln 0 = 0; 0 for a window without energy). A window whose energy is spread
   evenly over the nodes has H = ln 2^J (Coifman and Wickerhauser 1992).

``FEATURE_NAMES`` lists the 16 columns: ``acc_<name>`` then ``vel_<name>``.

Labels: a window is sliding when more than half of its valid samples slide
(:func:`window_labels`, ties and windows without a valid sample are sticking).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pywt
from scipy import integrate, signal

from pipeline.arrays import fill_gaps
from pipeline.checks import finite_number, sampling_rate_hz

__all__ = [
    "BASE_FEATURES",
    "FEATURE_NAMES",
    "VELOCITY_HIGHPASS_HZ",
    "WAVELET",
    "WAVELET_BAND_HZ",
    "WINDOWS",
    "ZC_HYSTERESIS_M_S2",
    "ZERO_CROSSING",
    "PhoneWindows",
    "feature_matrix",
    "fixed_windows",
    "phone_windows",
    "principal_acceleration",
    "segment",
    "velocity",
    "wavelet_level",
    "window_labels",
    "window_name",
    "windows_to_mask",
    "zero_crossing_windows",
]

ZERO_CROSSING = "zero-crossing"
"""Name of the zero-crossing segmentation (seed §4.3.3)."""

WINDOWS: tuple[str | float, ...] = (ZERO_CROSSING, 0.25, 0.5, 0.75, 1.0, 2.0, 3.0)
"""The seed's segmentations: zero crossing and fixed windows in seconds (seed §4.3.3)."""

ZC_HYSTERESIS_M_S2 = 0.1
"""Level the acceleration must pass on the other side of zero to end a zero-crossing window."""

VELOCITY_HIGHPASS_HZ = 0.1
"""Corner of the zero-phase high-pass that removes the velocity's integration drift, Hz."""

WAVELET = "db1"
"""Wavelet of both wavelet features (Haar)."""

WAVELET_BAND_HZ = 12.5
"""Upper edge of the approximation band of the wavelet features' level J, Hz."""

BASE_FEATURES = (
    "mean",
    "std",
    "range",
    "skewness",
    "sq_sum_p25",
    "sq_sum_p75",
    "wavelet_energy",
    "packet_entropy",
)
"""The 8 features of seed §4.3.4, in the order listed there."""

FEATURE_NAMES = tuple(f"acc_{n}" for n in BASE_FEATURES) + tuple(f"vel_{n}" for n in BASE_FEATURES)
"""The 16 feature columns: the 8 on acceleration, then the same 8 on velocity."""


def window_name(window: str | float) -> str:
    """'zero-crossing' or e.g. '0.25 s' (labels of tables and JSON keys)."""
    return ZERO_CROSSING if window == ZERO_CROSSING else f"{float(window):g} s"


# --------------------------------------------------------------------------------------------
# Signal


def principal_acceleration(horizontal_m_s2: np.ndarray) -> np.ndarray:
    """Horizontal acceleration on its principal axis, (n,) m/s^2, NaN where x or y is NaN.

    ``horizontal_m_s2`` (n, 2): bias-free x, y (:func:`pipeline.slip.horizontal_acceleration`).
    The axis is the leading eigenvector of the covariance of the valid rows, signed so that its
    x-component is >= 0 (module notes). Fewer than 2 valid rows: x itself.
    """
    h = np.asarray(horizontal_m_s2, dtype=float)
    if h.ndim != 2 or h.shape[1] != 2:
        raise ValueError(f"horizontal_m_s2 must have shape (n, 2), got {h.shape}.")
    if np.any(np.isinf(h)):
        raise ValueError("horizontal_m_s2 contains infinite values; only NaN marks a gap.")
    valid = np.isfinite(h).all(axis=1)
    out = np.full(h.shape[0], np.nan)
    if valid.sum() < 2:
        out[valid] = h[valid, 0]
        return out
    centred = h[valid] - h[valid].mean(axis=0)
    _, vectors = np.linalg.eigh(centred.T @ centred)
    axis = vectors[:, -1]
    if axis[0] < 0 or (axis[0] == 0 and axis[1] < 0):
        axis = -axis
    out[valid] = h[valid] @ axis
    return out


def velocity(
    acc_m_s2: np.ndarray, fs: float, *, highpass_hz: float = VELOCITY_HIGHPASS_HZ
) -> np.ndarray:
    """Once-integrated acceleration with its drift high-passed away, (n,) m/s (module notes).

    Trapezoidal integration (v_0 = 0), then a zero-phase 4th-order Butterworth high-pass at
    ``highpass_hz`` (0: no filter). NaN in ``acc_m_s2`` are filled linearly for the
    integration and are NaN again in the result.
    """
    fs = sampling_rate_hz(fs)
    hp = finite_number(highpass_hz, "highpass_hz", minimum=0.0, strict=False)
    if hp >= fs / 2:
        raise ValueError(f"highpass_hz must be below Nyquist ({fs / 2:g} Hz), got {hp}.")
    acc = np.asarray(acc_m_s2, dtype=float)
    if acc.ndim != 1:
        raise ValueError(f"acc_m_s2 must be a 1-D array, got shape {acc.shape}.")
    gaps = np.isnan(acc)
    vel = integrate.cumulative_trapezoid(fill_gaps(acc), dx=1.0 / fs, initial=0.0)
    if hp > 0 and vel.size > 27:  # shorter than sosfiltfilt's edge padding: integral only
        sos = signal.butter(4, hp, btype="highpass", fs=fs, output="sos")
        vel = signal.sosfiltfilt(sos, vel)
    vel[gaps] = np.nan
    return vel


# --------------------------------------------------------------------------------------------
# Windows


def _bounds_from_starts(starts: np.ndarray, n: int) -> np.ndarray:
    starts = np.asarray(starts, dtype=np.intp)
    return np.column_stack([starts, np.append(starts[1:], n)]).astype(np.intp)


def zero_crossing_windows(
    acc_m_s2: np.ndarray, *, hysteresis_m_s2: float = ZC_HYSTERESIS_M_S2
) -> np.ndarray:
    """Segments bounded by the acceleration's zero crossings, (k, 2) [start, stop) (seed §4.3.3).

    ``acc_m_s2`` (n,), finite. A new window starts at a sample whose sign (x >= 0 counts as
    positive) differs from its predecessor's, but only at the last such change before the
    signal passes ``hysteresis_m_s2`` on the new side (module notes); 0 splits at every sign
    change.
    """
    x = np.asarray(acc_m_s2, dtype=float)
    if x.ndim != 1 or x.size == 0:
        raise ValueError(f"acc_m_s2 must be a non-empty 1-D array, got shape {x.shape}.")
    if not np.all(np.isfinite(x)):
        raise ValueError("acc_m_s2 must be finite for windowing; fill its gaps first.")
    h = finite_number(hysteresis_m_s2, "hysteresis_m_s2", minimum=0.0, strict=False)
    positive = x >= 0
    # Raw sign changes: sample i starts a new sign run.
    changes = np.flatnonzero(positive[1:] != positive[:-1]) + 1
    if h == 0:
        return _bounds_from_starts(np.r_[0, changes], x.size)
    armed = np.where(x > h, 1, np.where(x < -h, -1, 0))
    idx = np.flatnonzero(armed)
    if idx.size == 0:
        return _bounds_from_starts(np.array([0]), x.size)
    side = armed[idx]
    flips = idx[1:][side[1:] != side[:-1]]  # first sample beyond the level on the new side
    # The boundary is the last raw sign change at or before each flip (there is one: the
    # signal had the opposite sign at the previous armed sample).
    starts = changes[np.searchsorted(changes, flips, side="right") - 1]
    return _bounds_from_starts(np.r_[0, starts], x.size)


def fixed_windows(n: int, fs: float, window_s: float) -> np.ndarray:
    """Consecutive non-overlapping windows of ``window_s``, (k, 2) ``[start, stop)`` (seed §4.3.3).

    ``round(window_s * fs)`` samples each (at least 1); the shorter remainder is the last window.
    """
    fs = sampling_rate_hz(fs)
    window_s = finite_number(window_s, "window_s", minimum=0.0)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n (number of samples) must be a positive integer, got {n!r}.")
    width = max(1, round(window_s * fs))
    return _bounds_from_starts(np.arange(0, int(n), width), int(n))


def segment(
    acc_m_s2: np.ndarray,
    fs: float,
    window: str | float,
    *,
    hysteresis_m_s2: float = ZC_HYSTERESIS_M_S2,
) -> np.ndarray:
    """Window bounds of one record: ``window`` is ``ZERO_CROSSING`` or a length in s."""
    acc = np.asarray(acc_m_s2, dtype=float)
    if window == ZERO_CROSSING:
        return zero_crossing_windows(acc, hysteresis_m_s2=hysteresis_m_s2)
    if isinstance(window, str):
        raise ValueError(f"window must be {ZERO_CROSSING!r} or a length in s, got {window!r}.")
    return fixed_windows(acc.size, fs, window)


def _check_bounds(bounds: np.ndarray, n: int) -> np.ndarray:
    b = np.asarray(bounds)
    ok = (
        b.ndim == 2
        and b.shape[1] == 2
        and b.shape[0] > 0
        and np.issubdtype(b.dtype, np.integer)
        and b[0, 0] == 0
        and b[-1, 1] == n
        and np.all(b[:, 1] > b[:, 0])
        and np.all(b[1:, 0] == b[:-1, 1])
    )
    if not ok:
        raise ValueError(
            f"bounds must be a (k, 2) integer array of [start, stop) windows tiling 0..{n}, "
            f"got shape {b.shape}."
        )
    return b


def window_labels(
    sliding: np.ndarray, bounds: np.ndarray, valid: np.ndarray | None = None
) -> np.ndarray:
    """Majority label of every window, (k,) bool: more than half its valid samples slide."""
    s = np.asarray(sliding, dtype=bool)
    b = _check_bounds(bounds, s.size)
    v = np.ones(s.size, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    if v.shape != s.shape:
        raise ValueError(f"valid has shape {v.shape}, sliding {s.shape}; they must match.")
    n_slide = np.add.reduceat((s & v).astype(np.int64), b[:, 0])
    n_valid = np.add.reduceat(v.astype(np.int64), b[:, 0])
    return 2 * n_slide > n_valid


def windows_to_mask(window_pred: np.ndarray, bounds: np.ndarray, n: int) -> np.ndarray:
    """Per-sample mask, (n,) bool: every sample takes its window's prediction."""
    pred = np.asarray(window_pred, dtype=bool)
    b = _check_bounds(bounds, n)
    if pred.shape != (b.shape[0],):
        raise ValueError(f"{pred.shape} predictions for {b.shape[0]} windows.")
    return np.repeat(pred, b[:, 1] - b[:, 0])


# --------------------------------------------------------------------------------------------
# Features


def wavelet_level(fs: float) -> int:
    """J of the wavelet features: the level whose approximation band ends at WAVELET_BAND_HZ."""
    fs = sampling_rate_hz(fs)
    return max(1, round(math.log2(fs / (2.0 * WAVELET_BAND_HZ))))


def _skewness(x: np.ndarray, mean: np.ndarray) -> np.ndarray:
    d = x - mean[:, None]
    m2 = np.mean(d**2, axis=1)
    m3 = np.mean(d**3, axis=1)
    # scipy.stats.skew's test for a constant input: round-off variance only.
    flat = m2 <= (np.finfo(float).eps * np.abs(mean)) ** 2
    out = np.zeros_like(m2)
    ok = ~flat & (m2 > 0)
    out[ok] = m3[ok] / m2[ok] ** 1.5
    return out


def _base_features(x: np.ndarray, fs: float, level: int) -> np.ndarray:
    """The 8 features of every row of x (m, L) (module notes), (m, 8)."""
    m, length = x.shape
    out = np.empty((m, len(BASE_FEATURES)))
    mean = x.mean(axis=1)
    out[:, 0] = mean
    out[:, 1] = x.std(axis=1)
    out[:, 2] = x.max(axis=1) - x.min(axis=1)
    out[:, 3] = _skewness(x, mean)
    mag = np.abs(x)
    sq = x**2
    for col, q in ((4, 25.0), (5, 75.0)):
        p = np.percentile(mag, q, axis=1, keepdims=True)
        out[:, col] = np.sum(sq * (mag <= p), axis=1) / fs
    level = min(level, math.floor(math.log2(length))) if length > 1 else 0
    if level == 0:
        out[:, 6] = 0.0
        out[:, 7] = 0.0
        return out
    coeffs = pywt.wavedec(x, WAVELET, mode="periodization", level=level, axis=1)
    out[:, 6] = sum(np.sum(d**2, axis=1) for d in coeffs[1:]) / fs
    packet = pywt.WaveletPacket(x, WAVELET, mode="periodization", maxlevel=level, axis=1)
    energy = np.stack([np.sum(node.data**2, axis=1) for node in packet.get_level(level, "freq")], 1)
    total = energy.sum(axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = np.where(total > 0, energy / total, 0.0)
        plogp = np.where(p > 0, p * np.log(p), 0.0)
    out[:, 7] = -plogp.sum(axis=1)
    return out


def feature_matrix(
    acc_m_s2: np.ndarray, vel_m_s: np.ndarray, bounds: np.ndarray, fs: float
) -> np.ndarray:
    """The 16 features (``FEATURE_NAMES``) of every window, (k, 16).

    ``acc_m_s2`` and ``vel_m_s`` are (n,) and finite (fill gaps first); ``bounds`` tiles 0..n.
    Windows of equal length are computed together.
    """
    fs = sampling_rate_hz(fs)
    acc = np.asarray(acc_m_s2, dtype=float)
    vel = np.asarray(vel_m_s, dtype=float)
    if acc.ndim != 1 or vel.shape != acc.shape:
        raise ValueError(f"acc_m_s2 {acc.shape} and vel_m_s {vel.shape} must be equal 1-D shapes.")
    if not (np.all(np.isfinite(acc)) and np.all(np.isfinite(vel))):
        raise ValueError("acc_m_s2 and vel_m_s must be finite; fill their gaps first.")
    b = _check_bounds(bounds, acc.size)
    level = wavelet_level(fs)
    lengths = b[:, 1] - b[:, 0]
    out = np.empty((b.shape[0], len(FEATURE_NAMES)))
    half = len(BASE_FEATURES)
    for length in np.unique(lengths):
        rows = np.flatnonzero(lengths == length)
        idx = b[rows, 0][:, None] + np.arange(length)
        out[rows, :half] = _base_features(acc[idx], fs, level)
        out[rows, half:] = _base_features(vel[idx], fs, level)
    return out


@dataclass(frozen=True)
class PhoneWindows:
    """One phone cut into windows: ``bounds`` (k, 2) tiling 0..n and ``features`` (k, 16)."""

    window: str | float
    fs: float
    bounds: np.ndarray
    features: np.ndarray

    @property
    def n_samples(self) -> int:
        return int(self.bounds[-1, 1])

    def to_mask(self, window_pred: np.ndarray) -> np.ndarray:
        """(n,) bool mask from one prediction per window (:func:`windows_to_mask`)."""
        return windows_to_mask(window_pred, self.bounds, self.n_samples)


def phone_windows(
    horizontal_m_s2: np.ndarray,
    fs: float,
    window: str | float,
    *,
    hysteresis_m_s2: float = ZC_HYSTERESIS_M_S2,
    highpass_hz: float = VELOCITY_HIGHPASS_HZ,
) -> PhoneWindows:
    """Windows and features of one phone from its bias-free (n, 2) x, y (module notes).

    Principal-axis acceleration, gaps filled, velocity by :func:`velocity`, windows by
    :func:`segment`, features by :func:`feature_matrix`. Raises ValueError when no sample of
    x and y is finite.
    """
    fs = sampling_rate_hz(fs)
    acc = fill_gaps(principal_acceleration(horizontal_m_s2))
    vel = velocity(acc, fs, highpass_hz=highpass_hz)
    bounds = segment(acc, fs, window, hysteresis_m_s2=hysteresis_m_s2)
    return PhoneWindows(window, fs, bounds, feature_matrix(acc, vel, bounds, fs))
