"""Step 1 (denoise): known signals plus white noise of known sigma, and closed-form filters."""

import math

import numpy as np
import pytest

from pipeline.denoise import (
    band_threshold,
    denoise_modwpt,
    denoise_modwt,
    estimate_noise_sigma,
    lowpass_butterworth,
)

FS = 200.0
N = 6000  # 30 s at 200 Hz
T_S = np.arange(N) / FS
SIGMA = 0.1  # m/s^2, about the Galaxy S7 (seed Table 4-1: 106 mg^2 mean square)
INNER = slice(100, -100)  # the reflected ends carry a few samples of boundary error


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a))))


def _noise(seed: int) -> np.ndarray:
    return SIGMA * np.random.default_rng(seed).standard_normal(N)


FLOOR = np.sin(2 * np.pi * 2.0 * T_S) + 0.4 * np.sin(2 * np.pi * 4.5 * T_S + 1.0)


@pytest.mark.parametrize(
    ("method", "threshold_sigmas", "factor"),
    [
        (denoise_modwpt, 2.5, 2.4),
        (denoise_modwpt, None, 2.8),
        (denoise_modwt, 2.5, 2.3),
        (denoise_modwt, None, 2.8),
    ],
)
def test_denoising_a_floor_motion_cuts_rmse(method, threshold_sigmas, factor):
    """Keeping only the 0-12.5 Hz band of white noise leaves sqrt(12.5/100) = 0.35 of it (a
    factor 2.8); the default 2.5-sigma hard threshold lets about 10 % of the rest through."""
    noisy = FLOOR + _noise(0)
    out = method(noisy, FS, noise_sigma_m_s2=SIGMA, threshold_sigmas=threshold_sigmas)
    assert _rms(noisy - FLOOR) / _rms(out - FLOOR) > factor


def test_high_frequency_content_is_kept_where_a_low_pass_loses_it():
    clean = FLOOR + 0.5 * np.sin(2 * np.pi * 30.0 * T_S)
    noisy = clean + _noise(1)
    wpt = _rms(denoise_modwpt(noisy, FS, noise_sigma_m_s2=SIGMA) - clean)
    low = _rms(lowpass_butterworth(noisy, FS, cutoff_hz=12.5) - clean)
    assert wpt < 0.8 * _rms(noisy - clean)
    assert low > 3.0 * wpt


def test_modwpt_keeps_sliding_jumps_better_than_a_low_pass():
    """Stick/slip-like plateaus (jumps of 1.6 m/s^2) on floor motion: shrinkage keeps the
    jumps, any zero-phase Butterworth rounds them or keeps more noise."""
    clean = 0.5 * np.sin(2 * np.pi * 1.5 * T_S)
    clean[1500:2500] = 1.6
    clean[4000:4300] = -1.6
    noisy = clean + _noise(2)
    wpt = _rms(denoise_modwpt(noisy, FS, noise_sigma_m_s2=SIGMA) - clean)
    best_low = min(
        _rms(lowpass_butterworth(noisy, FS, cutoff_hz=fc) - clean) for fc in (10, 12.5, 20, 30, 40)
    )
    assert wpt < 0.9 * best_low
    assert wpt < 0.5 * _rms(noisy - clean)


@pytest.mark.parametrize("method", [denoise_modwpt, denoise_modwt])
def test_noise_free_signal_is_left_unchanged(method):
    # Nothing to shrink: sigma 0 is an exact round trip; an estimated sigma is ~0 on clean data.
    np.testing.assert_allclose(method(FLOOR, FS, noise_sigma_m_s2=0.0), FLOOR, atol=1e-12)
    np.testing.assert_allclose(method(FLOOR, FS), FLOOR, atol=1e-3)
    # With the phone's sigma, structural-band motion is kept (only the record's ends move).
    out = method(FLOOR, FS, noise_sigma_m_s2=SIGMA)
    np.testing.assert_allclose(out[INNER], FLOOR[INNER], atol=2e-3)


def test_noise_sigma_is_estimated_from_the_top_node():
    noisy = FLOOR + _noise(3)
    assert estimate_noise_sigma(noisy) == pytest.approx(SIGMA, rel=0.07)
    # estimated sigma gives about the same result as the true one
    known = _rms(denoise_modwpt(noisy, FS, noise_sigma_m_s2=SIGMA) - FLOOR)
    estimated = _rms(denoise_modwpt(noisy, FS) - FLOOR)
    assert estimated == pytest.approx(known, rel=0.1)


def test_threshold_follows_the_noise_of_each_level():
    assert band_threshold(0.1, 4, 6000, 2.5) == pytest.approx(2.5 * 0.1 / 4.0)
    assert band_threshold(0.1, 1, 6000, None) == pytest.approx(
        0.1 / math.sqrt(2.0) * math.sqrt(2.0 * math.log(6000))
    )


@pytest.mark.parametrize("method", [denoise_modwpt, denoise_modwt])
def test_nan_gaps_are_restored_and_do_not_spread(method):
    noisy = FLOOR + _noise(4)
    gappy = noisy.copy()
    gappy[3000:3040] = np.nan
    before = gappy.copy()
    out = method(gappy, FS, noise_sigma_m_s2=SIGMA)
    np.testing.assert_array_equal(gappy, before)  # input not mutated
    assert np.all(np.isnan(out[3000:3040]))
    assert np.all(np.isfinite(np.delete(out, np.arange(3000, 3040))))
    full = method(noisy, FS, noise_sigma_m_s2=SIGMA)
    np.testing.assert_allclose(out[:2800], full[:2800], atol=1e-6)
    np.testing.assert_allclose(out[3300:], full[3300:], atol=1e-6)


def test_butterworth_gain_matches_the_closed_form():
    """Forward-backward order-4 digital (bilinear) Butterworth:
    |H|^2 = 1 / (1 + (tan(pi f / fs) / tan(pi fc / fs))^8)."""
    fc = 10.0
    for f in (2.0, 10.0, 14.0):
        x = np.sin(2 * np.pi * f * T_S)
        y = lowpass_butterworth(x, FS, cutoff_hz=fc)
        gain = _rms(y[1000:-1000]) / _rms(x[1000:-1000])
        ratio = math.tan(math.pi * f / FS) / math.tan(math.pi * fc / FS)
        assert gain == pytest.approx(1.0 / (1.0 + ratio**8), rel=0.01)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: denoise_modwpt(FLOOR, 0.0), "fs"),
        (lambda: denoise_modwpt(FLOOR, FS, rule="median"), "rule"),
        (lambda: denoise_modwpt(FLOOR, FS, noise_sigma_m_s2=-1.0), "noise_sigma"),
        (lambda: denoise_modwpt(FLOOR, FS, threshold_sigmas=float("nan")), "threshold_sigmas"),
        (lambda: denoise_modwpt(FLOOR, FS, wavelet="bior2.2"), "orthogonal"),
        (lambda: denoise_modwt(np.full(50, np.nan), FS), "NaN everywhere"),
        (lambda: denoise_modwt(np.array([1.0, np.inf, 0.0, 1.0]), FS), "infinite"),
        (lambda: denoise_modwt(np.ones((10, 3)), FS), "1-D"),
        (lambda: lowpass_butterworth(FLOOR, FS, cutoff_hz=120.0), "Nyquist"),
        (lambda: lowpass_butterworth(FLOOR, FS, cutoff_hz=10.0, order=0), "order"),
    ],
)
def test_bad_input_raises_value_error(call, match):
    with pytest.raises(ValueError, match=match):
        call()
