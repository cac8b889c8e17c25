"""Step 5: from floor acceleration to floor displacement (seed §5.2.6).

The window of shaking is found on the fused records (building-wide, so that
all floors integrate over the same interval). Velocity is the cumulative
trapezoid of acceleration from the start of the window, where the building
is at rest. After the shaking the building is at rest again, so the terminal
velocity is integration error: the zero-velocity update (ZUPT) removes it
uniformly, i.e. subtracts a velocity ramp from 0 at the start to v(end) at
the end (which is a constant acceleration bias, the drift error the seed
targets). Displacement is the second cumulative trapezoid.

No other filter is applied by default. A high-pass would also remove the
residual (permanent) drift of a building that yielded, which is exactly what
an engineer needs to see; the bias it would catch is removed by the pre-event
mean (:func:`remove_pre_event_mean`) and the ZUPT.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import cumulative_trapezoid
from scipy.ndimage import uniform_filter1d

ENVELOPE_WINDOW_S = 0.5
"""Moving-RMS window for the shaking envelope."""

START_THRESHOLD_SIGMA = 5.0
"""Shaking starts where the envelope exceeds this many pre-event noise sigmas..."""

START_THRESHOLD_PEAK_FRACTION = 0.02
"""...and this fraction of the envelope's peak, whichever is larger."""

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
    over columns; the threshold is the larger of ``START_THRESHOLD_SIGMA``
    noise sigmas and ``START_THRESHOLD_PEAK_FRACTION`` of the envelope peak.
    """
    acc = np.asarray(acc_m_s2, dtype=float)
    acc = acc[:, None] if acc.ndim == 1 else acc
    width = max(1, round(ENVELOPE_WINDOW_S * fs))
    rms = np.sqrt(uniform_filter1d(np.nan_to_num(acc) ** 2, size=width, axis=0, mode="nearest"))
    envelope = np.max(rms, axis=1)
    noise = float(np.max(np.atleast_1d(noise_sigma_m_s2)))
    threshold = max(START_THRESHOLD_SIGMA * noise, START_THRESHOLD_PEAK_FRACTION * envelope.max())
    above = np.flatnonzero(envelope > threshold)
    if above.size == 0:
        raise ValueError("no shaking above the noise in these records")
    start = max(0, above[0] - round(WINDOW_PAD_S[0] * fs))
    end = min(envelope.size, above[-1] + 1 + round(WINDOW_PAD_S[1] * fs))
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


def integrate_zupt(acc_m_s2: np.ndarray, fs: float, window: ShakingWindow) -> Integrated:
    """Double integration with a zero-velocity update over ``window`` (seed §5.2.6).

    Integrates ``acc_m_s2[window.start:window.end]`` (any trailing columns):
    v = cumtrapz(a) from rest, v <- v - v(end) * (t - t0)/(t_end - t0), then
    d = cumtrapz(v). NaN is not allowed: fill gaps before integrating.
    """
    acc = np.asarray(acc_m_s2, dtype=float)[window.start : window.end]
    if acc.shape[0] < 2:
        raise ValueError(f"the shaking window {window} is too short to integrate")
    if not np.all(np.isfinite(acc)):
        raise ValueError("acceleration has NaN or infinite samples inside the shaking window")
    dt = 1.0 / fs
    vel = cumulative_trapezoid(acc, dx=dt, axis=0, initial=0.0)
    terminal = vel[-1].copy()
    ramp = np.linspace(0.0, 1.0, acc.shape[0]).reshape((-1,) + (1,) * (acc.ndim - 1))
    vel = vel - ramp * terminal
    disp = cumulative_trapezoid(vel, dx=dt, axis=0, initial=0.0)
    return Integrated(vel_m_s=vel, disp_m=disp, terminal_velocity_m_s=np.asarray(terminal))
