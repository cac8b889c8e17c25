"""Maximum-likelihood lognormal fragility fit (clients.sim.fragility) against closed forms."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import optimize, special, stats

from clients.sim.fragility import (
    fit_lognormal_fragility,
    lognormal_fragility,
    lognormal_log_likelihood,
)


def test_two_levels_fit_both_fractions_exactly():
    # Two levels, two parameters: the MLE reproduces both empirical fractions, so
    # ln x_j = ln theta + beta * Phi^-1(p_j) is solved in closed form.
    x = np.array([0.2, 0.6])
    n = np.array([22, 22])
    z = np.array([4, 15])
    q = special.ndtri(z / n)
    beta = (math.log(x[1]) - math.log(x[0])) / (q[1] - q[0])
    theta = math.exp(math.log(x[0]) - beta * q[0])
    fit = fit_lognormal_fragility(x, n, z)
    assert fit.status == "ok"
    assert fit.theta == pytest.approx(theta, rel=1e-6)
    assert fit.beta == pytest.approx(beta, rel=1e-6)
    np.testing.assert_allclose(fit.probability(x), z / n, atol=1e-7)


def test_expected_counts_of_a_known_lognormal_recover_it():
    # Counts equal to the expected number of exceedances: the likelihood equations are
    # solved by the generating parameters themselves (the score is zero there).
    theta, beta = 0.37, 0.45
    x = np.array([0.04, 0.07, 0.12, 0.26, 0.35, 0.45, 0.55, 0.8])
    n = np.full(x.size, 1000.0)
    z = n * stats.norm.cdf(np.log(x / theta) / beta)
    fit = fit_lognormal_fragility(x, n, z)
    assert fit.status == "ok"
    assert fit.theta == pytest.approx(theta, rel=1e-6)
    assert fit.beta == pytest.approx(beta, rel=1e-6)


def test_binomial_samples_recover_the_parameters_within_their_spread():
    rng = np.random.default_rng(7)
    theta, beta = 0.3, 0.5
    x = np.geomspace(0.05, 1.5, 12)
    n = np.full(x.size, 400)
    z = rng.binomial(n, stats.norm.cdf(np.log(x / theta) / beta))
    fit = fit_lognormal_fragility(x, n, z)
    # 4800 trials: the standard errors are about 2 % on theta and 5 % on beta.
    assert fit.theta == pytest.approx(theta, rel=0.08)
    assert fit.beta == pytest.approx(beta, rel=0.15)


def test_fit_is_the_likelihood_maximum():
    x = np.array([0.04, 0.07, 0.12, 0.26, 0.35, 0.45, 0.55])
    n = np.full(7, 22)
    z = np.array([0, 0, 2, 10, 18, 20, 22])  # the seed's Table 2-5, A_c = 0.2 g
    fit = fit_lognormal_fragility(x, n, z)
    assert fit.status == "ok"
    best = optimize.minimize(
        lambda p: -lognormal_log_likelihood(math.exp(p[0]), math.exp(p[1]), x, n, z),
        [math.log(0.3), math.log(0.4)],
        method="Nelder-Mead",
        options={"xatol": 1e-10, "fatol": 1e-12, "maxiter": 5000},
    )
    assert fit.log_likelihood == pytest.approx(-best.fun, abs=1e-8)
    assert fit.theta == pytest.approx(math.exp(best.x[0]), rel=1e-4)
    assert fit.beta == pytest.approx(math.exp(best.x[1]), rel=1e-4)
    assert fit.log_likelihood == pytest.approx(
        lognormal_log_likelihood(fit.theta, fit.beta, x, n, z), abs=1e-12
    )


@settings(max_examples=30, deadline=None)
@given(
    scale=st.floats(0.01, 100.0),
    z=st.lists(st.integers(0, 20), min_size=4, max_size=4).map(sorted),
)
def test_scaling_the_intensity_scales_theta_only(scale, z):
    x = np.array([0.1, 0.2, 0.4, 0.8])
    n = np.full(4, 20)
    base = fit_lognormal_fragility(x, n, z)
    scaled = fit_lognormal_fragility(x * scale, n, z)
    assert scaled.status == base.status
    if math.isfinite(base.theta):
        assert scaled.theta == pytest.approx(base.theta * scale, rel=1e-5)
    if base.status == "ok":
        assert scaled.beta == pytest.approx(base.beta, rel=1e-5)


def test_degenerate_counts():
    x = np.array([0.1, 0.2, 0.4])
    n = np.array([10, 10, 10])
    none = fit_lognormal_fragility(x, n, [0, 0, 0])
    assert none.status == "no-exceedance" and none.theta == math.inf
    every = fit_lognormal_fragility(x, n, [10, 10, 10])
    assert every.status == "all-exceed" and every.theta == 0.0
    step = fit_lognormal_fragility(x, n, [0, 0, 10])
    assert step.status == "separated"
    assert step.theta == pytest.approx(math.sqrt(0.2 * 0.4)) and step.beta == 0.0
    np.testing.assert_array_equal(step.probability(x), [0.0, 0.0, 1.0])
    # One mixed level between "none" and "all": the MLE is the limit of a step at that level,
    # with the likelihood of that level's fraction, 3 ln 0.3 + 7 ln 0.7.
    quasi = fit_lognormal_fragility(x, n, [0, 3, 10])
    assert quasi.status == "quasi-separated"
    assert quasi.theta == 0.2 and quasi.beta == 0.0
    assert quasi.log_likelihood == pytest.approx(3 * math.log(0.3) + 7 * math.log(0.7))
    # ... which no finite fit beats, and a small beta comes close to.
    assert quasi.log_likelihood > lognormal_log_likelihood(0.2, 0.1, x, n, [0, 3, 10])
    near = lognormal_log_likelihood(
        0.2 * math.exp(-1e-3 * special.ndtri(0.3)), 1e-3, x, n, [0, 3, 10]
    )
    assert near == pytest.approx(quasi.log_likelihood, abs=1e-9)
    # Two mixed levels: no longer separated, a finite fit.
    assert fit_lognormal_fragility(x, n, [0, 3, 9]).status == "ok"


def test_lognormal_fragility_is_half_at_the_median():
    assert lognormal_fragility(0.3, 0.3, 0.4) == pytest.approx(0.5)
    assert lognormal_fragility(0.3 * math.exp(0.4), 0.3, 0.4) == pytest.approx(stats.norm.cdf(1.0))


@pytest.mark.parametrize(
    ("x", "n", "z"),
    [
        ([0.1, 0.2], [10, 10], [0, 11]),  # more exceedances than trials
        ([0.1, -0.2], [10, 10], [0, 1]),  # negative intensity
        ([0.1, 0.2], [10], [0, 1]),  # shapes differ
        ([0.1, 0.2], [10, 0], [0, 0]),  # no trials at a level
    ],
)
def test_bad_counts_raise(x, n, z):
    with pytest.raises(ValueError):
        fit_lognormal_fragility(x, n, z)


def test_bad_beta_bounds_raise():
    with pytest.raises(ValueError, match="beta_bounds"):
        fit_lognormal_fragility([0.1, 0.2], [10, 10], [2, 5], beta_bounds=(0.5, 0.1))
