"""Step 1 of the assessment chain: remove phone noise, keep the floor motion (seed §5.2.1).

:func:`denoise_modwpt` is the seed's method (MODWPT shrinkage, seed §3.6.2 and §5.2.1);
:func:`denoise_modwt` and :func:`lowpass_butterworth` are the two methods it is compared with
(seed Fig. 3-7). The seed fixes neither a threshold rule nor its parameters; the ones here are
documented below and the defaults were chosen with ``python -m bench.denoise`` (its figures:
docs/design-notes.md, "pipeline/denoise.py").

Thresholding rule (both wavelet methods)
----------------------------------------
The phone's noise is white with standard deviation ``sigma`` (seed Eq. 3-2, Table 4-1). For
the MODWT-scaled filters, white noise of variance ``sigma^2`` has variance ``sigma^2 / 2^j`` in
every level-j MODWPT node and in the level-j MODWT wavelet coefficients (the equivalent filter
has squared norm ``2^-j``), so ``sigma_j = sigma / 2^(j/2)``. Each band is shrunk with the
level-dependent threshold

    delta_j = k * sigma_j,   k = ``threshold_sigmas`` (default 2.5),

or, with ``threshold_sigmas=None``, the universal threshold ``k = sqrt(2 ln n)`` (n samples;
Percival & Walden 2000, §10.5), by hard, soft or non-negative-garrote shrinkage
(``pywt.threshold``); then the series is rebuilt with the inverse transform. Bands lying
entirely below ``keep_below_hz`` (default 12.5 Hz, the structural band: storey motion lives well
under 10 Hz) are never touched, so floor motion is not shrunk; the MODWT scaling coefficients
are always kept.

``sigma`` is ``noise_sigma_m_s2`` when given (the chain measures it on the phone's pre-event
stillness); otherwise it is estimated robustly from the coefficients least touched by motion:
``sigma = 2^(J/2) * MAD / 0.6745`` of the highest-frequency level-J MODWPT node (MODWPT), or
``sqrt(2) * MAD / 0.6745`` of the level-1 MODWT wavelet coefficients (MODWT, Percival & Walden's
estimator).

Why the defaults (db4, level 4, hard, k = 2.5): a phone's own record carries much genuine
content above 12.5 Hz (stick-slip jumps, the stuck contact's ringing), and the universal
threshold (k of about 4.3 for 50 s at 200 Hz) removes much of it; a lower k with hard shrinkage
keeps more of it. Soft shrinkage biases every kept coefficient; hard shrinkage leaves large
coefficients, hence jump heights, unbiased. The wavelet and level matter little.

Boundaries and gaps
-------------------
Records are extended by half-sample reflection (to a fast FFT length,
:func:`pipeline.wavelets.reflect`) before the circular transforms and cropped
back, so the start and end of a record are not mixed by the wrap-around (a
record whose ends are still moving gets a few samples of error there, where the
reflection folds the
slope; contract records start and end in stillness). NaN samples
(gaps left by gap-aware resampling) are filled by linear interpolation (constant beyond the
ends) for the transform only, and are NaN again in the output. An all-NaN input raises
``ValueError``. Inputs are never modified.
"""

from __future__ import annotations

import math
import numbers

import numpy as np
import pywt
from scipy import signal

from pipeline import wavelets
from pipeline.arrays import fill_gaps
from pipeline.checks import sampling_rate_hz
from pipeline.filters import butter_sos

__all__ = [
    "DEFAULT_KEEP_BELOW_HZ",
    "DEFAULT_LEVEL",
    "DEFAULT_RULE",
    "DEFAULT_THRESHOLD_SIGMAS",
    "DEFAULT_WAVELET",
    "RULES",
    "band_threshold",
    "denoise_modwpt",
    "denoise_modwt",
    "estimate_noise_sigma",
    "lowpass_butterworth",
]

RULES = ("hard", "soft", "garrote")
"""Shrinkage functions (``pywt.threshold`` modes)."""

DEFAULT_WAVELET = "db4"
DEFAULT_LEVEL = 4
DEFAULT_RULE = "hard"
DEFAULT_THRESHOLD_SIGMAS = 2.5
"""Threshold in units of a band's noise sigma (module notes: chosen by bench.denoise)."""

DEFAULT_KEEP_BELOW_HZ = 12.5
"""Structural band kept untouched, Hz (nodes 0-1 of level 4 at 200 Hz)."""

_MAD_TO_SIGMA = 1.0 / 0.6744897501960817
"""1 / Phi^-1(3/4): converts a median absolute deviation of Gaussian data to its sigma."""


def _check_signal(acc_m_s2: object) -> tuple[np.ndarray, np.ndarray]:
    """(filled copy, NaN mask) of a 1-D acceleration series."""
    x = np.asarray(acc_m_s2, dtype=float)
    if x.ndim != 1 or x.size < 4:
        raise ValueError(
            f"acc_m_s2 must be a 1-D array of at least 4 samples, got shape {x.shape}."
        )
    if np.any(np.isinf(x)):
        raise ValueError("acc_m_s2 contains infinite values; only NaN marks a missing sample.")
    bad = np.isnan(x)
    if bad.all():
        raise ValueError("acc_m_s2 is NaN everywhere; there is nothing to denoise.")
    return fill_gaps(x), bad


def _check_number(value: object, name: str, *, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    if (
        isinstance(value, bool)
        or not isinstance(value, numbers.Real)
        or not (math.isfinite(value) and value >= 0)
    ):
        extra = " or None" if allow_none else ""
        raise ValueError(f"{name} must be a finite number >= 0{extra}, got {value!r}.")


def _check_common(
    rule: str,
    threshold_sigmas: float | None,
    keep_below_hz: float,
    noise_sigma_m_s2: float | None,
) -> None:
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}.")
    _check_number(threshold_sigmas, "threshold_sigmas", allow_none=True)
    _check_number(keep_below_hz, "keep_below_hz (Hz)")
    _check_number(noise_sigma_m_s2, "noise_sigma_m_s2 (m/s^2)", allow_none=True)


def _mad_sigma(coeffs: np.ndarray) -> float:
    return float(np.median(np.abs(coeffs)) * _MAD_TO_SIGMA)


def band_threshold(
    noise_sigma_m_s2: float, level: int, n: int, threshold_sigmas: float | None
) -> float:
    """Threshold ``k * sigma / 2^(j/2)`` of a level-j band, m/s^2 (module notes).

    ``k = threshold_sigmas``, or ``sqrt(2 ln n)`` (the universal threshold) when it is None.
    """
    k = math.sqrt(2.0 * math.log(max(n, 2))) if threshold_sigmas is None else threshold_sigmas
    return k * noise_sigma_m_s2 / 2.0 ** (level / 2.0)


def estimate_noise_sigma(
    acc_m_s2: np.ndarray, *, wavelet: str = DEFAULT_WAVELET, level: int = DEFAULT_LEVEL
) -> float:
    """White-noise sigma (m/s^2) from the MAD of the highest-frequency level-J MODWPT node.

    ``sigma = 2^(J/2) * median(|w|) / 0.6745``; the top node (``[1 - 2^-(J+1), 1] * fs/2``) holds
    little motion, so the estimate is robust even during shaking. NaN filled as in the module
    notes.
    """
    x, _ = _check_signal(acc_m_s2)
    top = wavelets.modwpt_node(wavelets.reflect(x), wavelet, level, 2**level - 1)
    return 2.0 ** (level / 2.0) * _mad_sigma(top[: x.size])


def _finish(y: np.ndarray, bad: np.ndarray) -> np.ndarray:
    if bad.any():
        y[bad] = np.nan
    return y


def denoise_modwpt(
    acc_m_s2: np.ndarray,
    fs: float,
    *,
    wavelet: str = DEFAULT_WAVELET,
    level: int = DEFAULT_LEVEL,
    noise_sigma_m_s2: float | None = None,
    rule: str = DEFAULT_RULE,
    threshold_sigmas: float | None = DEFAULT_THRESHOLD_SIGMAS,
    keep_below_hz: float = DEFAULT_KEEP_BELOW_HZ,
) -> np.ndarray:
    """Denoise a phone acceleration record by MODWPT shrinkage (seed §3.6.2, §5.2.1, step 1).

    Parameters
    ----------
    acc_m_s2 : (n,) one axis of acceleration, m/s^2, evenly sampled; NaN marks missing samples.
    fs : sampling rate, Hz.
    wavelet : orthogonal pywt wavelet (default 'db4').
    level : packet-tree depth J; node width is ``fs / 2^(J+1)`` (6.25 Hz at 200 Hz, J = 4).
    noise_sigma_m_s2 : white-noise standard deviation of the phone, m/s^2 (from its pre-event
        stillness); None estimates it (:func:`estimate_noise_sigma`).
    rule : 'hard' (default), 'soft' or 'garrote'.
    threshold_sigmas : threshold in units of the node's noise sigma (default 2.5); None for the
        universal threshold ``sqrt(2 ln n)``.
    keep_below_hz : nodes whose band lies entirely below this are kept untouched.

    Returns
    -------
    (n,) denoised acceleration, m/s^2, NaN where the input was NaN.
    """
    fs = sampling_rate_hz(fs)
    _check_common(rule, threshold_sigmas, keep_below_hz, noise_sigma_m_s2)
    x, bad = _check_signal(acc_m_s2)
    n = x.size
    nodes = wavelets.modwpt(wavelets.reflect(x), wavelet, level)
    sigma = (
        2.0 ** (level / 2.0) * _mad_sigma(nodes[-1, :n])
        if noise_sigma_m_s2 is None
        else float(noise_sigma_m_s2)
    )
    delta = band_threshold(sigma, level, n, threshold_sigmas)
    shrink = wavelets.modwpt_bands_hz(level, fs)[:, 1] > keep_below_hz * (1.0 + 1e-9)
    if delta > 0 and shrink.any():
        nodes[shrink] = pywt.threshold(nodes[shrink], delta, mode=rule)
    return _finish(wavelets.imodwpt(nodes, wavelet)[:n], bad)


def denoise_modwt(
    acc_m_s2: np.ndarray,
    fs: float,
    *,
    wavelet: str = DEFAULT_WAVELET,
    level: int = DEFAULT_LEVEL,
    noise_sigma_m_s2: float | None = None,
    rule: str = DEFAULT_RULE,
    threshold_sigmas: float | None = DEFAULT_THRESHOLD_SIGMAS,
    keep_below_hz: float = DEFAULT_KEEP_BELOW_HZ,
) -> np.ndarray:
    """Denoise by shrinking MODWT wavelet coefficients (the seed's comparison, seed Fig. 3-7).

    Same rule as :func:`denoise_modwpt` on the level-j wavelet coefficients ``W_j`` (band
    ``[fs/2^(j+1), fs/2^j]``), j = 1..``level``; ``W_j`` lying below ``keep_below_hz`` and the
    scaling coefficients ``V_J`` are kept. ``sigma`` defaults to Percival & Walden's
    ``sqrt(2) * MAD(W_1) / 0.6745``. Returns (n,) m/s^2, NaN where the input was NaN.
    """
    fs = sampling_rate_hz(fs)
    _check_common(rule, threshold_sigmas, keep_below_hz, noise_sigma_m_s2)
    x, bad = _check_signal(acc_m_s2)
    n = x.size
    coeffs = wavelets.modwt(wavelets.reflect(x), wavelet, level)
    sigma = (
        math.sqrt(2.0) * _mad_sigma(coeffs[0, :n])
        if noise_sigma_m_s2 is None
        else float(noise_sigma_m_s2)
    )
    for j in range(1, level + 1):
        delta = band_threshold(sigma, j, n, threshold_sigmas)
        if fs / 2.0**j > keep_below_hz * (1.0 + 1e-9) and delta > 0:
            coeffs[j - 1] = pywt.threshold(coeffs[j - 1], delta, mode=rule)
    return _finish(wavelets.imodwt(coeffs, wavelet)[:n], bad)


def lowpass_butterworth(
    acc_m_s2: np.ndarray, fs: float, *, cutoff_hz: float, order: int = 4
) -> np.ndarray:
    """Zero-phase Butterworth low-pass (``scipy.signal.sosfiltfilt``), the seed's band filter.

    ``cutoff_hz`` is the -3 dB point of one pass (the forward-backward pair is -6 dB there), in
    Hz, below ``fs / 2``. Odd-extension padding at the ends as scipy does by default, shortened
    for short records. NaN handled as in the module notes. Returns (n,) m/s^2.
    """
    fs = sampling_rate_hz(fs)
    if not (isinstance(cutoff_hz, numbers.Real) and math.isfinite(cutoff_hz)):
        raise ValueError(f"cutoff_hz must be a finite frequency in Hz, got {cutoff_hz!r}.")
    if not 0 < cutoff_hz < fs / 2.0:
        raise ValueError(
            f"cutoff_hz must lie between 0 and the Nyquist frequency {fs / 2.0} Hz, "
            f"got {cutoff_hz}."
        )
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or not 1 <= order <= 12:
        raise ValueError(f"order must be an integer from 1 to 12, got {order!r}.")
    x, bad = _check_signal(acc_m_s2)
    sos = butter_sos(int(order), cutoff_hz, fs=fs)
    padlen = min(3 * (2 * sos.shape[0] + 1), x.size - 1)
    return _finish(signal.sosfiltfilt(sos, x, padlen=padlen), bad)
