"""Step 6a, the filter over height: known signals and noise (closed form), and in the chain."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import drift
from pipeline.config import chain_config
from pipeline.height_filter import MIN_FLOORS, fit_height_filter

K = 8  # floors


def _modal(t: np.ndarray) -> np.ndarray:
    """(n, K) displacements: a rigid ground motion and two modes, whose shapes are sines."""
    z = np.arange(K) / (K - 1)
    ground = 0.03 * np.sin(2 * np.pi * 0.4 * t)
    q1 = 0.02 * np.sin(2 * np.pi * 1.0 * t + 0.3)
    q2 = 0.004 * np.sin(2 * np.pi * 3.1 * t + 1.1)
    return (
        ground[:, None]
        + q1[:, None] * np.sin(np.pi * z / 2)[None]
        + q2[:, None] * np.sin(3 * np.pi * z / 2)[None]
    )


def _noise(rng, n: int, sd: np.ndarray, draws: int | None = None) -> np.ndarray:
    shape = (n, sd.size) if draws is None else (draws, n, sd.size)
    return rng.standard_normal(shape) * sd


def test_the_filter_removes_the_noise_outside_the_signals_shapes():
    rng = np.random.default_rng(3)
    t = np.arange(4000) / 50.0
    truth = _modal(t)
    sd = np.linspace(0.5e-3, 1.5e-3, K)  # floors with unequal noise
    noisy = truth + _noise(rng, t.size, sd)
    hf = fit_height_filter(noisy, _noise(rng, 1000, sd, draws=20))
    out = hf.apply(noisy)
    raw_story = np.diff(noisy - truth, axis=1)
    out_story = np.diff(out - truth, axis=1)
    # three shapes carry the signal, so about 3/8 of the noise's variance is left
    assert np.sqrt(np.mean(out_story**2)) < 0.7 * np.sqrt(np.mean(raw_story**2))
    assert np.count_nonzero(hf.weights > 0.5) == 3
    assert np.all(hf.weights[:2] > 0.99) and hf.weights[2] > 0.9  # the signal passes (nearly) whole
    assert np.max(np.abs(out - truth)) < np.max(np.abs(noisy - truth))


def test_a_signal_strong_in_every_shape_passes_unchanged():
    rng = np.random.default_rng(4)
    signal = rng.standard_normal((3000, K)) * 0.05  # every shape far above the noise
    sd = np.full(K, 1e-3)
    hf = fit_height_filter(signal, _noise(rng, 1000, sd, draws=10))
    np.testing.assert_allclose(hf.matrix, np.eye(K), atol=0.01)


def test_noise_alone_is_mostly_removed():
    rng = np.random.default_rng(5)
    sd = np.full(K, 1e-3)
    noise = _noise(rng, 3000, sd)
    out = fit_height_filter(noise, _noise(rng, 1000, sd, draws=20)).apply(noise)
    assert np.mean(out**2) < 0.1 * np.mean(noise**2)


def test_few_floors_are_left_alone():
    rng = np.random.default_rng(6)
    sd = np.full(MIN_FLOORS - 1, 1e-3)
    noise = _noise(rng, 2000, sd)
    hf = fit_height_filter(noise, _noise(rng, 500, sd, draws=5))
    np.testing.assert_array_equal(hf.matrix, np.eye(MIN_FLOORS - 1))


def test_the_filter_follows_a_floors_units():
    """A floor and its noise draws scaled by c: its filtered column scales by c, the rest stay."""
    rng = np.random.default_rng(7)
    t = np.arange(3000) / 50.0
    sd = np.full(K, 1e-3)
    data, draws = _modal(t) + _noise(rng, t.size, sd), _noise(rng, 800, sd, draws=10)
    scaled, scaled_draws = data.copy(), draws.copy()
    scaled[:, 2] *= 7.0
    scaled_draws[..., 2] *= 7.0
    a = fit_height_filter(data, draws).apply(data)
    b = fit_height_filter(scaled, scaled_draws).apply(scaled)
    a[:, 2] *= 7.0
    np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize(
    ("disp", "noise", "match"),
    [
        (np.zeros((10, 5)), np.ones((2, 10, 4)), "must share k"),
        (np.full((10, 5), np.nan), np.ones((2, 10, 5)), "finite"),
        (np.ones((10, 5)), np.zeros((2, 10, 5)), "noise sd is unknown"),
    ],
)
def test_bad_inputs_are_refused(disp, noise, match):
    with pytest.raises(ValueError, match=match):
        fit_height_filter(disp, noise)


def test_the_chain_filter_brings_the_story_drifts_closer_to_the_noise_free_ones():
    """``fit_for_floors`` with the chain's own noise draws, through ``floor_displacements``:
    the noise-free record processed alike is the reference."""
    from dataclasses import replace

    from pipeline.displacement import Integration, floor_displacements
    from pipeline.floors import still_records
    from pipeline.height_filter import fit_for_floors
    from pipeline.integrate import ShakingWindow

    fs, corner = 100.0, 0.25
    heights = np.full(K - 1, 3.5)
    t = np.arange(round(70 * fs)) / fs
    envelope = np.where((t >= 20) & (t <= 50), np.sin(np.pi * (t - 20) / 30) ** 2, 0.0)
    disp = _modal(t) * envelope[:, None] * 0.3
    clean = np.gradient(np.gradient(disp, 1 / fs, axis=0), 1 / fs, axis=0)
    noisy = clean + np.random.default_rng(8).normal(0.0, 0.03, clean.shape)
    window = ShakingWindow(round(12 * fs), t.size, fs)
    measured = np.ones(K, dtype=bool)
    cfg = chain_config({"drift": {"restore_low_band": False, "height_filter": True}})
    still = still_records(noisy, window)
    plan = Integration(fs, window, heights, corner, cfg.drift, still)

    def stories(acc, height=None):
        filled, _ = floor_displacements(acc, measured, replace(plan, height=height))
        return drift.story_drift_ratios(filled.disp_m, heights)

    reference = stories(clean)
    height = fit_for_floors(noisy, still, measured, window, fs, corner, seed=cfg.drift.band_seed)
    assert height is not None and height.floors == tuple(range(K))
    raw = np.sqrt(np.mean((stories(noisy) - reference) ** 2))
    filtered = np.sqrt(np.mean((stories(noisy, height) - reference) ** 2))
    assert filtered < 0.7 * raw
    few = measured.copy()
    few[MIN_FLOORS - 1 :] = False
    assert fit_for_floors(noisy, still, few, window, fs, corner, seed=0) is None  # too few floors
