"""Lognormal fragility curves fitted by maximum likelihood to binomial counts.

The seed (§2.5, Fig. 2-17) fits its "probability of exceeding the slip limit" (PESL) curves with
the FEMA P-58 conditional-probability curve-fit tool. That tool, like Baker (2015, "Efficient
analytical fragility function fitting using dynamic structural analysis", Earthquake Spectra
31(1)), takes n_j analyses at each intensity level x_j, of which z_j exceeded the limit, and
maximises the binomial likelihood of a lognormal CDF

    P(exceed | x) = Phi((ln x - ln theta) / beta)

over the median theta and the dispersion beta:

    ln L = sum_j [ z_j ln Phi(eta_j) + (n_j - z_j) ln Phi(-eta_j) ],
    eta_j = (ln x_j - ln theta) / beta

(the binomial coefficients do not depend on theta, beta and are left out).

Written as eta = a + b (ln x - mean ln x), with b = 1 / beta, this is probit regression, whose
log-likelihood is concave in (a, b); a bounded quasi-Newton search therefore finds the global
maximum. theta is in the units of the intensities given; beta is dimensionless.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import optimize, special

__all__ = [
    "FragilityFit",
    "fit_lognormal_fragility",
    "lognormal_fragility",
    "lognormal_log_likelihood",
]

DEFAULT_BETA_BOUNDS = (1.0e-3, 10.0)
"""Search range of the dispersion beta: below 1e-3 the curve is a step for any data."""


@dataclass(frozen=True)
class FragilityFit:
    """A fitted lognormal fragility.

    Attributes:
        theta: median, in the units of the intensities fitted (inf when nothing exceeded,
            0 when everything did).
        beta: dispersion (standard deviation of ln x); 0 for completely separated data, nan
            when nothing or everything exceeded.
        log_likelihood: ln L at (theta, beta), binomial coefficients left out.
        status: "ok"; "beta-at-bound" when the optimum lies on a bound of the beta range
            (a nearly flat or a decreasing trend); "separated" when every level below some
            intensity has no exceedance and every level above has all (the likelihood is 1
            for a step anywhere in the gap; theta is the gap's geometric midpoint, beta 0);
            "quasi-separated" when that holds except at one level x*, which is mixed (the
            MLE is the limit beta -> 0 with theta -> x*; theta = x*, beta 0);
            "no-exceedance"; "all-exceed".
    """

    theta: float
    beta: float
    log_likelihood: float
    status: str

    def probability(self, im: np.ndarray | float) -> np.ndarray:
        """P(exceed | im) of this fit, same shape as ``im``."""
        return lognormal_fragility(im, self.theta, self.beta)


def lognormal_fragility(im: np.ndarray | float, theta: float, beta: float) -> np.ndarray:
    """Lognormal CDF Phi(ln(im / theta) / beta), same shape as ``im`` (beta = 0: a step)."""
    x = np.asarray(im, dtype=float)
    if beta == 0.0:
        return np.where(x >= theta, 1.0, 0.0)
    with np.errstate(divide="ignore"):
        return special.ndtr(np.log(x / theta) / beta)


def lognormal_log_likelihood(
    theta: float, beta: float, im: np.ndarray, n_trials: np.ndarray, n_exceed: np.ndarray
) -> float:
    """Binomial log-likelihood of (theta, beta) for the counts, coefficients left out."""
    x, n, z = _check_counts(im, n_trials, n_exceed)
    if not (theta > 0.0 and beta > 0.0):
        raise ValueError(f"theta and beta must be > 0, got theta={theta!r}, beta={beta!r}.")
    eta = np.log(x / theta) / beta
    return float(np.sum(z * special.log_ndtr(eta) + (n - z) * special.log_ndtr(-eta)))


def fit_lognormal_fragility(
    im: np.ndarray,
    n_trials: np.ndarray,
    n_exceed: np.ndarray,
    *,
    beta_bounds: tuple[float, float] = DEFAULT_BETA_BOUNDS,
) -> FragilityFit:
    """Maximum-likelihood lognormal fragility from counts at intensity levels (Baker 2015).

    Args:
        im: intensity levels x_j (> 0), any unit (e.g. Sa(T1) in g), shape (m,).
        n_trials: analyses at each level n_j (> 0), shape (m,).
        n_exceed: of those, how many exceeded the limit z_j (0 <= z_j <= n_j), shape (m,).
            Counts need not be integers (the likelihood is defined for real counts).
        beta_bounds: search range (beta_min, beta_max) of the dispersion.

    Returns:
        The fit; see ``FragilityFit`` for the degenerate cases.

    Raises:
        ValueError: on bad shapes, non-positive intensities or counts out of range.
    """
    x, n, z = _check_counts(im, n_trials, n_exceed)
    beta_min, beta_max = (float(b) for b in beta_bounds)
    if not 0.0 < beta_min < beta_max < math.inf:
        raise ValueError(f"beta_bounds must satisfy 0 < min < max < inf, got {beta_bounds!r}.")
    if np.all(z == 0.0):
        return FragilityFit(math.inf, math.nan, 0.0, "no-exceedance")
    if np.all(z == n):
        return FragilityFit(0.0, math.nan, 0.0, "all-exceed")
    separated = _separation(x, n, z)
    if separated is not None:
        return separated

    s = np.log(x)
    s_mean = float(np.mean(s))
    ds = s - s_mean

    def negative_ll(p: np.ndarray) -> tuple[float, np.ndarray]:
        eta = p[0] + p[1] * ds
        lp, lq = special.log_ndtr(eta), special.log_ndtr(-eta)
        log_pdf = -0.5 * eta**2 - 0.5 * math.log(2.0 * math.pi)
        # d lnL / d eta = z phi/Phi - (n - z) phi/(1 - Phi), in logs for the tails
        score = z * np.exp(log_pdf - lp) - (n - z) * np.exp(log_pdf - lq)
        value = -float(np.sum(z * lp + (n - z) * lq))
        return value, -np.array([np.sum(score), np.sum(score * ds)])

    start = _probit_start(ds, n, z, beta_min, beta_max)
    result = optimize.minimize(
        negative_ll,
        start,
        jac=True,
        method="L-BFGS-B",
        bounds=[(None, None), (1.0 / beta_max, 1.0 / beta_min)],
        options={"ftol": 1e-15, "gtol": 1e-10, "maxiter": 1000},
    )
    a, b = (float(v) for v in result.x)
    beta = 1.0 / b
    theta = math.exp(s_mean - a * beta)
    at_bound = math.isclose(beta, beta_min, rel_tol=1e-6) or math.isclose(
        beta, beta_max, rel_tol=1e-6
    )
    return FragilityFit(theta, beta, -float(result.fun), "beta-at-bound" if at_bound else "ok")


def _check_counts(
    im: object, n_trials: object, n_exceed: object
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    x = np.asarray(im, dtype=float)
    n = np.asarray(n_trials, dtype=float)
    z = np.asarray(n_exceed, dtype=float)
    if x.ndim != 1 or x.size == 0 or n.shape != x.shape or z.shape != x.shape:
        raise ValueError(
            f"im, n_trials and n_exceed must be 1-D of one length, got shapes "
            f"{x.shape}, {n.shape}, {z.shape}."
        )
    if not np.all(np.isfinite(x) & (x > 0.0)):
        raise ValueError(f"Every intensity must be finite and > 0, got {x.tolist()}.")
    if not np.all(np.isfinite(n) & (n > 0.0)):
        raise ValueError(f"Every n_trials must be finite and > 0, got {n.tolist()}.")
    if not np.all(np.isfinite(z) & (z >= 0.0) & (z <= n)):
        raise ValueError(f"n_exceed must lie in [0, n_trials], got {z.tolist()} of {n.tolist()}.")
    return x, n, z


def _separation(x: np.ndarray, n: np.ndarray, z: np.ndarray) -> FragilityFit | None:
    """The limiting fit of (quasi-)separated counts, else None (then a finite MLE exists).

    With one covariate, the probit MLE is finite unless the levels split into "none exceed"
    below and "all exceed" above, with at most one mixed level in between (Albert and
    Anderson 1984); repeated intensities are pooled first.
    """
    levels, inverse = np.unique(x, return_inverse=True)
    n_pool = np.bincount(inverse, weights=n)
    z_pool = np.bincount(inverse, weights=z)
    none, full = z_pool == 0.0, z_pool == n_pool
    mixed = np.flatnonzero(~(none | full))
    if mixed.size > 1:
        return None
    if mixed.size == 1:
        k = int(mixed[0])
        if not (np.all(none[:k]) and np.all(full[k + 1 :])):
            return None
        p = z_pool[k] / n_pool[k]
        ll = z_pool[k] * math.log(p) + (n_pool[k] - z_pool[k]) * math.log1p(-p)
        return FragilityFit(float(levels[k]), 0.0, float(ll), "quasi-separated")
    k = int(np.argmax(full))  # first level where all exceed (some level does, some does not)
    if np.all(none[:k]) and np.all(full[k:]):
        return FragilityFit(math.sqrt(levels[k - 1] * levels[k]), 0.0, 0.0, "separated")
    return None


def _probit_start(
    ds: np.ndarray, n: np.ndarray, z: np.ndarray, beta_min: float, beta_max: float
) -> np.ndarray:
    """Starting (a, b): least squares of Phi^-1(p) on centred ln x, fractions kept off 0 and 1."""
    p = (z + 0.5) / (n + 1.0)
    q = special.ndtri(p)
    if np.ptp(ds) > 0.0:
        b, a = np.polyfit(ds, q, 1)
    else:
        b, a = 0.0, float(np.mean(q))
    b = float(np.clip(b, 1.0 / beta_max, 1.0 / beta_min)) if b > 0.0 else 1.0 / 0.5
    return np.array([float(a), b])
