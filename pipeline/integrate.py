"""Step 5: from floor acceleration to floor displacement (seed §5.2.6).

The window of shaking is found on the fused records (building-wide, so that
all floors integrate over the same interval). Velocity is the cumulative
trapezoid of acceleration from the start of the window, where the building
is at rest. After the shaking the building is at rest again, so the terminal
velocity is integration error: the zero-velocity update (ZUPT) removes it
uniformly, i.e. subtracts a velocity ramp from 0 at the start to v(end) at
the end (which is a constant acceleration bias, the drift error the seed
targets). Displacement is the second cumulative trapezoid.

The ZUPT removes a constant bias but not the phones' low-frequency noise:
white acceleration noise of density N double-integrates to a displacement
wander of about N T^1.5 / sqrt(12) over a window T (10 cm for a 10 mg phone
over 40 s), far more than a story drifts. So the acceleration is also
high-passed (zero-phase Butterworth, padded per Boore 2005) at a corner
chosen the way strong-motion processing chooses it (e.g. USGS gmprocess):
the lowest frequency above which the record's Fourier amplitude stays at
least ``SNR_THRESHOLD`` times the noise's, with the noise measured in the
pre-event stillness (:func:`snr_corner_hz`). One corner serves the whole
building, so every floor is filtered alike and drift differences stay
consistent. The price is measured, not hidden: a high-pass also removes part
of a yielded building's permanent (residual) drift.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import signal
from scipy.integrate import cumulative_trapezoid
from scipy.ndimage import uniform_filter1d

from pipeline.filters import butter_sos

ENVELOPE_WINDOW_S = 0.5
"""Moving-RMS window for the shaking envelope."""

START_THRESHOLD_SIGMA = 5.0
"""Shaking starts where the envelope exceeds this many pre-event noise sigmas..."""

START_THRESHOLD_PEAK_FRACTION = 0.02
"""...and this fraction of the envelope's peak, whichever is larger."""

END_THRESHOLD_SIGMA = 3.0
"""Shaking ends where the envelope last exceeds this many noise sigmas: the ZUPT
needs the building at rest, and a lightly damped building rings for many
seconds after the ground stops (1 % of its amplitude after ~15 s at T = 1 s,
5 % damping), so the end is judged against the noise alone."""

WINDOW_PAD_S = (2.0, 3.0)
"""Seconds added before the first and after the last threshold crossing, so the
window starts and ends in stillness."""


@dataclass(frozen=True)
class ShakingWindow:
    """Sample indices [start, end) of the shaking on a uniform grid."""

    start: int
    end: int
    fs: float

    @property
    def duration_s(self) -> float:
        return (self.end - self.start) / self.fs


def remove_pre_event_mean(acc_m_s2: np.ndarray, pre_event: slice) -> np.ndarray:
    """Subtract each column's mean over the pre-event window (bias and tilt)."""
    acc = np.asarray(acc_m_s2, dtype=float)
    mean = np.nanmean(acc[pre_event], axis=0)
    if not np.all(np.isfinite(mean)):
        raise ValueError("the pre-event window holds no finite samples")
    return acc - mean


def shaking_window(
    acc_m_s2: np.ndarray, fs: float, *, noise_sigma_m_s2: float | np.ndarray
) -> ShakingWindow:
    """Start and end of shaking from one or more (n,) or (n, k) records.

    The envelope is the moving RMS over ``ENVELOPE_WINDOW_S``, the largest
    over columns. It starts where the envelope first exceeds the larger of
    ``START_THRESHOLD_SIGMA`` noise sigmas and ``START_THRESHOLD_PEAK_FRACTION``
    of its peak, and ends where it last exceeds ``END_THRESHOLD_SIGMA`` noise
    sigmas, each padded by ``WINDOW_PAD_S``.
    """
    acc = np.asarray(acc_m_s2, dtype=float)
    acc = acc[:, None] if acc.ndim == 1 else acc
    width = max(1, round(ENVELOPE_WINDOW_S * fs))
    mean_square = uniform_filter1d(np.nan_to_num(acc) ** 2, size=width, axis=0, mode="nearest")
    rms = np.sqrt(np.maximum(mean_square, 0.0))  # the running sum can dip a hair below 0
    envelope = np.max(rms, axis=1)
    noise = float(np.max(np.atleast_1d(noise_sigma_m_s2)))
    threshold = max(START_THRESHOLD_SIGMA * noise, START_THRESHOLD_PEAK_FRACTION * envelope.max())
    above = np.flatnonzero(envelope > threshold)
    if above.size == 0:
        raise ValueError("no shaking above the noise in these records")
    still_moving = np.flatnonzero(envelope > END_THRESHOLD_SIGMA * noise)
    start = max(0, above[0] - round(WINDOW_PAD_S[0] * fs))
    end = min(envelope.size, max(above[-1], still_moving[-1]) + 1 + round(WINDOW_PAD_S[1] * fs))
    return ShakingWindow(start=int(start), end=int(end), fs=fs)


@dataclass(frozen=True)
class Integrated:
    """Velocity and displacement over the shaking window (arrays (m,) or (m, k)).

    ``terminal_velocity_m_s`` is what the ZUPT removed; its size says how much
    integration error the window carried.
    """

    vel_m_s: np.ndarray
    disp_m: np.ndarray
    terminal_velocity_m_s: np.ndarray


def integrate_zupt(
    acc_m_s2: np.ndarray, fs: float, window: ShakingWindow, *, highpass_hz: float | None = None
) -> Integrated:
    """Double integration with a zero-velocity update over ``window`` (seed §5.2.6).

    Integrates ``acc_m_s2[window.start:window.end]`` (any trailing columns):
    v = cumtrapz(a) from rest, v <- v - v(end) * (t - t0)/(t_end - t0), then
    d = cumtrapz(v). With ``highpass_hz`` the acceleration is first padded
    with zeros (Boore 2005: 1.5 * order / corner seconds on each side, where
    a record that starts and ends in stillness is already near zero),
    high-passed acausally (:func:`highpass_zero_phase`), and integrated
    through the pads, which are cropped only at the end, so the filter's
    transients never reach the window. NaN is not allowed: fill gaps first.
    """
    acc = np.asarray(acc_m_s2, dtype=float)[window.start : window.end]
    if acc.shape[0] < 2:
        raise ValueError(f"the shaking window {window} is too short to integrate")
    if not np.all(np.isfinite(acc)):
        raise ValueError("acceleration has NaN or infinite samples inside the shaking window")
    pad = 0
    if highpass_hz is not None:
        if not 0 < highpass_hz < fs / 2:
            raise ValueError(f"high-pass corner {highpass_hz} Hz must lie in (0, {fs / 2})")
        pad = round(1.5 * HIGHPASS_ORDER / highpass_hz * fs)
        widths = [(pad, pad)] + [(0, 0)] * (acc.ndim - 1)
        acc = highpass_zero_phase(np.pad(acc, widths), fs, highpass_hz)
    dt = 1.0 / fs
    vel = cumulative_trapezoid(acc, dx=dt, axis=0, initial=0.0)
    terminal = vel[-1].copy()
    ramp = np.linspace(0.0, 1.0, acc.shape[0]).reshape((-1,) + (1,) * (acc.ndim - 1))
    vel = vel - ramp * terminal
    disp = cumulative_trapezoid(vel, dx=dt, axis=0, initial=0.0)
    keep = slice(pad, acc.shape[0] - pad)
    return Integrated(
        vel_m_s=vel[keep], disp_m=disp[keep], terminal_velocity_m_s=np.asarray(terminal)
    )


SNR_THRESHOLD = 3.0
"""Signal-to-noise ratio of Fourier amplitudes that a usable band must keep."""

CORNER_BOUNDS_HZ = (0.05, 0.5)
"""The high-pass corner is searched (and clipped) within these bounds."""

CORNER_REFERENCE_HZ = 1.0
"""SNR is scanned downward from here; below the corner the noise wins."""

HIGHPASS_ORDER = 4


def snr_corner_hz(
    acc_m_s2: np.ndarray,
    fs: float,
    window: ShakingWindow,
    noise_psd_m2_s4_hz: np.ndarray | float,
    *,
    threshold: float = SNR_THRESHOLD,
    bounds_hz: tuple[float, float] = CORNER_BOUNDS_HZ,
    reference_hz: float = CORNER_REFERENCE_HZ,
) -> float:
    """High-pass corner from the records' SNR against their noise, Hz.

    For each column, the Fourier amplitude spectrum |A(f)| dt of the shaking
    window is smoothed over a third of an octave and divided by the expected
    amplitude of noise of one-sided density ``noise_psd_m2_s4_hz`` over the
    same window, sqrt(S T / 2). Scanning down from ``reference_hz``, the
    corner is the first frequency where the SNR falls below ``threshold``
    (the lowest bound if it never does), clipped to ``bounds_hz``; the
    building's corner is the largest over columns (the noisiest decides, so
    every floor is filtered alike).
    """
    acc = np.asarray(acc_m_s2, dtype=float)[window.start : window.end]
    acc = acc[:, None] if acc.ndim == 1 else acc
    psd = np.broadcast_to(np.asarray(noise_psd_m2_s4_hz, dtype=float), (acc.shape[1],))
    n = acc.shape[0]
    dt = 1.0 / fs
    n_fft = int(2 ** math.ceil(math.log2(max(n, 2) * 4)))
    freqs = np.fft.rfftfreq(n_fft, dt)
    taper = signal.windows.tukey(n, 0.1)[:, None]
    spectrum = np.abs(np.fft.rfft(acc * taper, n=n_fft, axis=0)) * dt
    noise = np.sqrt(psd * n * dt / 2.0)
    corner = bounds_hz[0]
    scan = np.flatnonzero((freqs >= bounds_hz[0]) & (freqs <= reference_hz))[::-1]
    for col in range(acc.shape[1]):
        smooth = octave_smooth(freqs, spectrum[:, col], 1.0 / 3.0)
        snr = smooth / max(noise[col], 1e-12)
        below = scan[snr[scan] < threshold]
        if below.size:
            corner = max(corner, float(freqs[below[0]]))
    return float(np.clip(corner, *bounds_hz))


def low_band_noise_psd(
    noise_m_s2: np.ndarray, fs: float, band_hz: tuple[float, float] = (0.4, 5.0)
) -> np.ndarray:
    """One-sided noise density (m/s^2)^2/Hz in ``band_hz`` from still records (Welch), per column.

    The displacement error is made by the noise at low frequency, which is
    not the phone's broadband sigma once step 1 has shrunk the high bands;
    Welch's estimate over the pre-event stillness, averaged over a band just
    above the high-pass's range, is taken as white below it.
    """
    x = np.asarray(noise_m_s2, dtype=float)
    x = x[:, None] if x.ndim == 1 else x
    nper = min(x.shape[0], 2 ** int(math.log2(max(8, round(2.5 * fs)))))
    freqs, pxx = signal.welch(x, fs=fs, nperseg=nper, axis=0)
    inside = (freqs >= band_hz[0]) & (freqs <= band_hz[1])
    return np.mean(pxx[inside], axis=0)


def octave_smooth(freqs: np.ndarray, amp: np.ndarray, width_octaves: float) -> np.ndarray:
    """Mean of ``amp`` over [f 2^-w/2, f 2^w/2] at every frequency (cumulative sums)."""
    cum = np.concatenate([[0.0], np.cumsum(amp)])
    half = 2.0 ** (width_octaves / 2)
    lo = np.searchsorted(freqs, freqs / half, side="left")
    hi = np.searchsorted(freqs, freqs * half, side="right")
    return (cum[hi] - cum[lo]) / np.maximum(hi - lo, 1)


def highpass_zero_phase(x: np.ndarray, fs: float, corner_hz: float) -> np.ndarray:
    """Zero-phase (forward-backward) Butterworth high-pass along axis 0."""
    if not 0 < corner_hz < fs / 2:
        raise ValueError(f"high-pass corner {corner_hz} Hz must lie in (0, {fs / 2})")
    sos = butter_sos(HIGHPASS_ORDER, corner_hz, btype="highpass", fs=fs)
    return signal.sosfiltfilt(sos, x, axis=0, padtype=None)


def first_mode_hz(
    bottom_m_s2: np.ndarray,
    top_m_s2: np.ndarray,
    fs: float,
    band_hz: tuple[float, float] = (0.2, 5.0),
) -> float:
    """First-mode frequency from the transfer function |A_top| / |A_bottom|, Hz.

    The classic system identification of an instrumented building: the
    ratio of the smoothed Fourier amplitudes of the top and bottom records
    peaks at the first mode. Accelerations are used because they are far
    above the phones' noise in this band.
    """
    freqs = np.fft.rfftfreq(np.asarray(bottom_m_s2).size, 1.0 / fs)
    low = octave_smooth(freqs, np.abs(np.fft.rfft(bottom_m_s2)), 1.0 / 6.0)
    high = octave_smooth(freqs, np.abs(np.fft.rfft(top_m_s2)), 1.0 / 6.0)
    inside = (freqs >= band_hz[0]) & (freqs <= band_hz[1])
    if not inside.any():
        raise ValueError(f"the records are too short to resolve {band_hz} Hz")
    ratio = high[inside] / np.maximum(low[inside], 1e-12)
    return float(freqs[inside][np.argmax(ratio)])
