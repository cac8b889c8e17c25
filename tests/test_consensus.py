"""Floor consensus (pipeline/consensus.py): outliers dropped, and colluding phones that
claim a quiet sensor do not outvote their honest floor mates (RELIABILITY_TESTS E5)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.consensus import ConsensusParams, disagreeing

FS = 200.0
PREVIOUS = ConsensusParams(weight_cap_quantile=None, window_fraction=1.0)


def floor_records(fake_amplitude: float, n_fakes: int, seed: int = 0):
    """3 honest phones reading 2 m/s^2 at 1.25 Hz, plus fakes reading a larger sine."""
    rng = np.random.default_rng(seed)
    t = np.arange(round(8 * FS)) / FS
    honest = 2.0 * np.sin(2 * np.pi * 1.25 * t)
    sigma = [0.08, 0.10, 0.17] + [0.07] * n_fakes  # the fakes claim the quietest sensors
    columns = [honest] * 3 + [fake_amplitude * np.sin(2 * np.pi * 1.25 * t)] * n_fakes
    noisy = [c + rng.normal(0, s, t.size) for c, s in zip(columns, sigma, strict=True)]
    acc = np.column_stack(noisy)
    return acc, np.ones(acc.shape, bool), np.array(sigma)


def test_honest_phones_agree_and_are_kept():
    acc, usable, sigma = floor_records(0.0, 0)
    bad = disagreeing(acc, usable, sigma, FS)
    assert bad.mean() < 0.01


@pytest.mark.parametrize("n_fakes", [1, 2])
def test_a_minority_of_quiet_fakes_does_not_outvote_the_floor(n_fakes):
    acc, usable, sigma = floor_records(9.0, n_fakes)
    bad = disagreeing(acc, usable, sigma, FS)
    assert bad[:, :3].mean() < 0.02  # the honest phones stay
    assert bad[:, 3:].mean() > 0.97  # the fakes go, near their zero crossings too


def test_the_previous_inverse_variance_rule_was_outvoted_by_two_fakes():
    acc, usable, sigma = floor_records(9.0, 2)
    bad = disagreeing(acc, usable, sigma, FS, PREVIOUS)
    assert bad[:, :3].mean() > 0.5  # the honest phones were dropped as the outliers
    assert bad[:, 3:].mean() < 0.1


def test_a_short_disagreement_stays_short_and_a_long_one_drops_its_window():
    acc, usable, sigma = floor_records(0.0, 0)
    acc[400:430, 0] += 3.0  # 0.15 s plateau-like error: 15 % of a 1 s window
    acc[1000:1140, 1] += 3.0  # 0.7 s
    bad = disagreeing(acc, usable, sigma, FS)
    assert bad[400:430, 0].all() and not bad[300:380, 0].any() and not bad[460:560, 0].any()
    assert bad[1000:1140, 1].all()
    assert bad[960:1000, 1].all() and bad[1140:1180, 1].all()  # the surrounding window
    assert not bad[:800, 1].any() and not bad[1400:, 1].any()


def test_a_bad_weight_cap_is_refused():
    acc, usable, sigma = floor_records(0.0, 0)
    with pytest.raises(ValueError, match="weight_cap_quantile"):
        disagreeing(acc, usable, sigma, FS, ConsensusParams(weight_cap_quantile=1.5))
