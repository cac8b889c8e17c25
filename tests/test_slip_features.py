"""Window features, segmentation and ReliefF of seed §4.3.3-4.3.5 against hand-computed values."""

import math

import numpy as np
import pytest
from scipy import stats

from pipeline.sliplearn import features as feat
from pipeline.sliplearn.relieff import relieff, relieff_ranking

ACC = feat.FEATURE_NAMES.index


def features_of(x, fs=1.0):
    """The 8 acceleration features of one window holding all of ``x``."""
    x = np.asarray(x, dtype=float)
    bounds = np.array([[0, x.size]])
    row = feat.feature_matrix(x, np.zeros_like(x), bounds, fs)[0, :8]
    return dict(zip(feat.BASE_FEATURES, row, strict=True))


def test_moments_of_1_2_3_6():
    # mean 3; deviations -2, -1, 0, 3: m2 = 14/4, m3 = 18/4.
    f = features_of([1.0, 2.0, 3.0, 6.0])
    assert f["mean"] == pytest.approx(3.0)
    assert f["std"] == pytest.approx(math.sqrt(3.5))
    assert f["range"] == pytest.approx(5.0)
    assert f["skewness"] == pytest.approx(4.5 / 3.5**1.5)


def test_skewness_matches_scipy_and_is_zero_when_flat():
    x = np.random.default_rng(1).exponential(size=37)
    assert features_of(x)["skewness"] == pytest.approx(stats.skew(x, bias=True))
    assert features_of([2.5] * 6)["skewness"] == 0.0


def test_percentile_squared_sums_use_magnitudes():
    # |x| = 3, 1, 2, 6: 25th percentile 1.75 -> {1}; 75th 3.75 -> {3, 1, 2}.
    f = features_of([-3.0, 1.0, -2.0, 6.0])
    assert f["sq_sum_p25"] == pytest.approx(1.0)
    assert f["sq_sum_p75"] == pytest.approx(1.0 + 4.0 + 9.0)
    # The sums are time integrals: 1/fs.
    assert features_of([-3.0, 1.0, -2.0, 6.0], fs=100.0)["sq_sum_p75"] == pytest.approx(0.14)


def test_wavelet_level_puts_the_band_edge_at_12_5_hz():
    assert feat.wavelet_level(100.0) == 2
    assert feat.wavelet_level(200.0) == 3


def test_wavelet_energy_of_known_signals():
    fs = 100.0  # J = 2: energy above 12.5 Hz
    # Nyquist (50 Hz) alternation: level-1 details are sqrt(2) x 4, energy 8 = all of it.
    assert features_of([1.0, -1.0] * 4, fs)["wavelet_energy"] == pytest.approx(8.0 / fs)
    # 25 Hz square wave: level-1 details 0, level-2 details 2 x 2.
    assert features_of([1.0, 1.0, -1.0, -1.0] * 2, fs)["wavelet_energy"] == pytest.approx(8 / fs)
    # 12.5 Hz square wave: all its energy stays in the level-2 approximation.
    assert features_of([1.0] * 4 + [-1.0] * 4, fs)["wavelet_energy"] == pytest.approx(0.0)
    assert features_of([3.0], fs)["wavelet_energy"] == 0.0


def test_packet_entropy_of_uniform_and_single_node_splits():
    fs = 100.0  # level 2: four nodes
    # A unit impulse spreads its energy evenly: 1/4 per Haar packet node -> ln 4.
    assert features_of([1.0, 0.0, 0.0, 0.0], fs)["packet_entropy"] == pytest.approx(math.log(4))
    # At 200 Hz (level 3, 8 nodes) an 8-sample impulse gives ln 8.
    impulse = [1.0] + [0.0] * 7
    assert features_of(impulse, 200.0)["packet_entropy"] == pytest.approx(math.log(8))
    # A constant sits in one node: entropy 0; no energy at all: 0 too.
    assert features_of([2.0] * 4, fs)["packet_entropy"] == pytest.approx(0.0)
    assert features_of([0.0] * 4, fs)["packet_entropy"] == 0.0


def test_velocity_features_see_the_velocity():
    acc = np.zeros(8)
    vel = np.array([1.0, 2.0, 3.0, 6.0, 1.0, 2.0, 3.0, 6.0])
    row = feat.feature_matrix(acc, vel, np.array([[0, 4], [4, 8]]), 1.0)
    assert row[:, ACC("vel_mean")] == pytest.approx([3.0, 3.0])
    assert row[:, ACC("acc_range")] == pytest.approx([0.0, 0.0])


def test_batched_windows_equal_one_by_one():
    rng = np.random.default_rng(2)
    acc, vel = rng.normal(size=60), rng.normal(size=60)
    bounds = np.array([[0, 7], [7, 14], [14, 30], [30, 37], [37, 60]])
    together = feat.feature_matrix(acc, vel, bounds, 100.0)
    for i, (a, b) in enumerate(bounds):
        alone = feat.feature_matrix(acc[a:b], vel[a:b], np.array([[0, b - a]]), 100.0)
        np.testing.assert_allclose(together[i], alone[0], rtol=1e-12, atol=1e-15)


def test_zero_crossing_windows_follow_sign_changes():
    x = np.array([1.0, 2.0, -1.0, -2.0, -3.0, 4.0, 5.0])
    np.testing.assert_array_equal(
        feat.zero_crossing_windows(x, hysteresis_m_s2=0.0), [[0, 2], [2, 5], [5, 7]]
    )


def test_zero_crossing_hysteresis_ignores_small_wiggles():
    x = np.array([1.0, 0.1, -0.1, 0.2, -1.0, -2.0, 1.0, 2.0])
    # Raw sign changes at 2, 3, 4, 6; only the passages beyond +/-0.5 count, and each window
    # starts at the last sign change before that passage.
    np.testing.assert_array_equal(
        feat.zero_crossing_windows(x, hysteresis_m_s2=0.0)[:, 0], [0, 2, 3, 4, 6]
    )
    np.testing.assert_array_equal(
        feat.zero_crossing_windows(x, hysteresis_m_s2=0.5), [[0, 4], [4, 6], [6, 8]]
    )
    y = np.array([1.0, -0.1, 0.1, -0.2, -1.0])
    np.testing.assert_array_equal(
        feat.zero_crossing_windows(y, hysteresis_m_s2=0.5), [[0, 3], [3, 5]]
    )
    np.testing.assert_array_equal(feat.zero_crossing_windows(np.zeros(5)), [[0, 5]])


def test_fixed_windows_tile_the_record():
    np.testing.assert_array_equal(
        feat.fixed_windows(10, 4.0, 0.5), [[0, 2], [2, 4], [4, 6], [6, 8], [8, 10]]
    )
    np.testing.assert_array_equal(
        feat.fixed_windows(10, 4.0, 0.75), [[0, 3], [3, 6], [6, 9], [9, 10]]
    )
    with pytest.raises(ValueError, match="window_s"):
        feat.fixed_windows(10, 4.0, 0.0)


def test_majority_labels_and_masks():
    sliding = np.array([1, 1, 0, 0, 0, 1], dtype=bool)
    bounds = np.array([[0, 3], [3, 6]])
    np.testing.assert_array_equal(feat.window_labels(sliding, bounds), [True, False])
    # Only valid samples vote; a tie is sticking.
    valid = np.array([1, 0, 1, 1, 1, 1], dtype=bool)
    np.testing.assert_array_equal(feat.window_labels(sliding, bounds, valid), [False, False])
    mask = feat.windows_to_mask(np.array([True, False]), bounds, 6)
    np.testing.assert_array_equal(mask, [1, 1, 1, 0, 0, 0])
    with pytest.raises(ValueError, match="tiling"):
        feat.windows_to_mask(np.array([True]), np.array([[0, 3]]), 6)


def test_principal_axis_undoes_a_rotated_phone():
    s = np.sin(np.linspace(0, 20, 400)) * np.linspace(0.1, 2.0, 400)
    for deg, sign in ((30.0, 1.0), (120.0, -1.0)):
        th = math.radians(deg)
        h = np.column_stack([s * math.cos(th), s * math.sin(th)])
        h[[5, 50]] = np.nan
        out = feat.principal_acceleration(h)
        assert np.isnan(out[[5, 50]]).all()
        keep = np.isfinite(out)
        np.testing.assert_allclose(out[keep], sign * s[keep], atol=1e-12)


def test_velocity_integrates_and_removes_drift():
    fs = 100.0
    t = np.arange(0, 60, 1 / fs)
    np.testing.assert_allclose(feat.velocity(np.ones(50), fs, highpass_hz=0.0), np.arange(50) / fs)
    # A 0.05 m/s^2 bias under a 1 Hz motion: the raw integral drifts by 3 m/s in 60 s;
    # the high-passed velocity stays on the motion's own velocity, -cos(2 pi t) / (2 pi).
    acc = np.sin(2 * np.pi * t) + 0.05
    vel = feat.velocity(acc, fs)
    true = (1 - np.cos(2 * np.pi * t)) / (2 * np.pi)
    middle = slice(1000, 5000)
    assert np.max(np.abs(vel[middle] - (true[middle] - true[middle].mean()))) < 0.02
    gappy = acc.copy()
    gappy[300:310] = np.nan
    assert np.isnan(feat.velocity(gappy, fs)[300:310]).all()


def test_phone_windows_cover_the_phone():
    rng = np.random.default_rng(3)
    h = rng.normal(size=(1000, 2))
    h[100:110] = np.nan
    for window in feat.WINDOWS:
        pw = feat.phone_windows(h, 100.0, window)
        assert pw.features.shape == (pw.bounds.shape[0], 16)
        assert np.isfinite(pw.features).all()
        assert pw.to_mask(np.ones(pw.bounds.shape[0], dtype=bool)).shape == (1000,)


def test_relieff_by_hand():
    # z = 0, 1/3, 2/3, 1 with classes 0, 0, 1, 1 and k = 1: the end points gain 1/3 each
    # (hit 1/3 away, miss 2/3 away), the middle ones 0: W = (1/3 + 1/3) / 4.
    x = np.array([[0.0, 5.0], [1.0, 5.0], [2.0, 5.0], [3.0, 5.0]])
    w = relieff(x, np.array([0, 0, 1, 1]), k=1)
    assert w == pytest.approx([1.0 / 6.0, 0.0])


def test_relieff_ranks_the_informative_feature_first():
    rng = np.random.default_rng(4)
    y = rng.random(400) < 0.5
    x = np.column_stack([rng.normal(size=400), y + 0.1 * rng.normal(size=400), rng.random(400)])
    w = relieff(x, y, k=10, n_samples=200, seed=1)
    assert relieff_ranking(w)[0] == 1
    assert w[1] > 0.3 and abs(w[0]) < 0.05 and abs(w[2]) < 0.05
    np.testing.assert_array_equal(w, relieff(x, y, k=10, n_samples=200, seed=1))
