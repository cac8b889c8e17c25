"""Step 5, ZUPT double integration (seed §5.2.6), against PEER's processed records."""

import numpy as np
import pytest

from clients.sim.groundmotion import read_ground_motion
from pipeline.integrate import (
    ShakingWindow,
    integrate_zupt,
    remove_pre_event_mean,
    shaking_window,
)


@pytest.mark.parametrize("component", ["E", "N", "V"])
def test_integration_reproduces_peer_processed_displacement(ground_motions_dir, component):
    """RSN1616 Duzce: our double integration of the .AT2 matches PEER's .VT2 and .DT2."""
    base = ground_motions_dir / "with_velocity_displacement" / f"RSN1616_DUZCE_362-{component}"
    acc = read_ground_motion(base.with_suffix(".AT2"))
    vel = read_ground_motion(base.with_suffix(".VT2")).values
    disp = read_ground_motion(base.with_suffix(".DT2")).values
    out = integrate_zupt(acc.values, acc.fs, ShakingWindow(0, acc.values.size, acc.fs))
    peak = np.max(np.abs(disp))
    assert np.max(np.abs(out.disp_m)) == pytest.approx(peak, rel=0.01)
    assert np.sqrt(np.mean((out.disp_m - disp) ** 2)) < 0.005 * peak
    assert np.sqrt(np.mean((out.vel_m_s - vel) ** 2)) < 0.005 * np.max(np.abs(vel))


def test_zupt_removes_a_constant_bias_exactly():
    """A constant bias b integrates to a velocity ramp b*t; ZUPT removes it, not the motion."""
    fs = 100.0
    t = np.arange(0, 40.0, 1 / fs)
    omega = 2 * np.pi * 0.8
    envelope = np.sin(np.pi * t / t[-1]) ** 2
    disp_true = 0.05 * envelope * np.sin(omega * t)
    acc_true = np.gradient(np.gradient(disp_true, 1 / fs), 1 / fs)
    window = ShakingWindow(0, t.size, fs)
    clean = integrate_zupt(acc_true, fs, window)
    biased = integrate_zupt(acc_true + 0.02, fs, window)
    np.testing.assert_allclose(biased.disp_m, clean.disp_m, atol=1e-9)
    assert biased.terminal_velocity_m_s == pytest.approx(
        clean.terminal_velocity_m_s + 0.02 * (t[-1] - t[0]), rel=1e-9
    )
    assert np.max(np.abs(clean.disp_m - disp_true)) < 0.01 * 0.05


def test_shaking_window_brackets_the_motion():
    fs = 200.0
    rng = np.random.default_rng(0)
    acc = rng.standard_normal(int(60 * fs)) * 0.01
    acc[int(20 * fs) : int(35 * fs)] += np.sin(np.arange(int(15 * fs)) / fs * 2 * np.pi * 2)
    window = shaking_window(acc, fs, noise_sigma_m_s2=0.01)
    assert 17.0 <= window.start / fs <= 20.0
    assert 35.0 <= window.end / fs <= 38.5
    with pytest.raises(ValueError, match="no shaking"):
        shaking_window(rng.standard_normal(1000) * 0.01, fs, noise_sigma_m_s2=0.01)


def test_pre_event_mean_and_nan_guard():
    acc = np.column_stack([np.full(100, 0.3), np.full(100, -0.1)])
    out = remove_pre_event_mean(acc, slice(0, 50))
    np.testing.assert_allclose(out, 0.0, atol=1e-12)
    acc[60, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        integrate_zupt(acc, 100.0, ShakingWindow(0, 100, 100.0))
