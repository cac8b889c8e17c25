"""Step 4, Kalman fusion (seed §5.2.5), against closed forms."""

import numpy as np
import pytest

from pipeline.fusion import fuse_floors, noise_weights


def test_weights_reproduce_seed_eq_5_7_example():
    """Seed §5.2.5: Table 4-1's mean squares give weights 0.482/0.123/0.190/0.151/0.055."""
    weights = noise_weights(np.array([106.09, 416.16, 268.96, 338.56, 930.25]))
    np.testing.assert_allclose(weights, [0.482, 0.123, 0.190, 0.151, 0.055], atol=6e-4)
    assert weights.sum() == pytest.approx(1.0)


def test_constant_signal_fuses_to_inverse_variance_average():
    """With negligible process noise the smoothed state is the inverse-variance mean of all data."""
    rng = np.random.default_rng(1)
    n = 4000
    var = np.array([0.01, 0.04, 0.09])
    z = 0.7 + rng.standard_normal((n, 3)) * np.sqrt(var)
    fused = fuse_floors(
        z, np.ones_like(z, bool), np.zeros(3, int), var, 1, process_noise_m2_s4=1e-14
    )
    w = 1.0 / var
    expected = np.sum(z * w) / (n * w.sum())
    np.testing.assert_allclose(fused.acc_m_s2[:, 0], expected, atol=1e-6)
    # posterior variance of that mean: 1 / (n * sum(1/var))
    assert fused.var_m2_s4[n // 2, 0] == pytest.approx(1.0 / (n * w.sum()), rel=1e-3)


def test_first_update_is_the_inverse_variance_average_of_that_instant():
    z = np.array([[1.0, 2.0, 4.0]])
    var = np.array([1.0, 2.0, 4.0])
    fused = fuse_floors(z, np.ones_like(z, bool), np.zeros(3, int), var, 1, smooth=False)
    w = 1.0 / var
    # the prior (variance 100) barely counts
    expected = (np.sum(w * z[0])) / (w.sum() + 1.0 / (100.0 + 1e-3))
    assert fused.acc_m_s2[0, 0] == pytest.approx(expected, rel=1e-9)


def test_masked_samples_are_not_measurements():
    rng = np.random.default_rng(2)
    n = 500
    truth = np.sin(np.arange(n) / 20.0)
    z = truth[:, None] + rng.standard_normal((n, 2)) * 0.01
    usable = np.ones((n, 2), bool)
    z[200:260, 1] = 50.0  # a sliding phone's plateau, masked
    usable[200:260, 1] = False
    clean = fuse_floors(z, usable, np.zeros(2, int), np.full(2, 1e-4), 1)
    assert np.max(np.abs(clean.acc_m_s2[:, 0] - truth)) < 0.05
    # the same data with the mask ignored is dragged far off
    dirty = fuse_floors(z, np.ones((n, 2), bool), np.zeros(2, int), np.full(2, 1e-4), 1)
    assert np.max(np.abs(dirty.acc_m_s2[:, 0] - truth)) > 10


def test_floors_are_independent_and_unobserved_floors_say_so():
    rng = np.random.default_rng(3)
    n = 300
    z = np.column_stack([np.full(n, 1.0), np.full(n, -2.0)]) + rng.standard_normal((n, 2)) * 0.01
    usable = np.ones((n, 2), bool)
    usable[100:150, 1] = False  # floor 1 unobserved for 50 samples
    fused = fuse_floors(z, usable, np.array([0, 1]), np.full(2, 1e-4), 3)
    assert np.mean(fused.acc_m_s2[:, 0]) == pytest.approx(1.0, abs=1e-3)
    assert np.mean(fused.acc_m_s2[:, 1]) == pytest.approx(-2.0, abs=1e-3)
    assert not fused.observed[100:150, 1].any() and fused.observed[:100, 1].all()
    assert not fused.observed[:, 2].any()  # floor 2 has no phone at all
    assert fused.var_m2_s4[125, 1] > 10 * fused.var_m2_s4[50, 1]


def test_bad_inputs_raise():
    z = np.zeros((10, 2))
    ok = np.ones((10, 2), bool)
    with pytest.raises(ValueError, match="outside"):
        fuse_floors(z, ok, np.array([0, 5]), np.ones(2), 2)
    with pytest.raises(ValueError, match="positive"):
        fuse_floors(z, ok, np.array([0, 1]), np.array([1.0, 0.0]), 2)
    with pytest.raises(ValueError, match="noise mean squares"):
        noise_weights(np.array([1.0, -1.0]))
