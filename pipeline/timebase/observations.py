"""Linear observations of clock offsets and their solution under the clocks' prior.

Every piece of timing evidence about a building's phones is a linear
observation ``coef . o = value`` (sd ``sd``) of the offset vector ``o`` (phone
clock minus building time, s): a within-floor pair lag is ``o_p - o_q``, a
floor-to-floor lag a difference of floor means. :func:`robust_floor_offsets`
solves a floor's pair lags robustly (Huber), :func:`screen_against_clocks`
drops floor-to-floor observations that the phones' own clocks contradict, and
:func:`solve_with_clock_prior` is the final weighted least squares with each
phone's clock as a two-component prior (NTP-synced or off).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "CROSS_FLOOR_OUTLIER_Z",
    "LinearObservation",
    "connected_groups",
    "robust_floor_offsets",
    "screen_against_clocks",
    "solve_with_clock_prior",
]


@dataclass(frozen=True)
class LinearObservation:
    """One linear observation  coef . o = value  with standard deviation sd."""

    coef: dict[int, float]
    value: float
    sd: float


def robust_floor_offsets(
    members: list[int], pair_obs: list[LinearObservation]
) -> tuple[set[int], dict[int, float], list[float]]:
    """Relative offsets (mean zero) of a floor's phones from pair lags; Huber IRLS.

    Returns the phones kept (linked, and not only through outlying pairs),
    their offsets relative to the kept phones' mean, and each pair's final
    Huber weight (0 for a pair outside the linked group).
    """
    if not members:
        return set(), {}, []
    if not pair_obs:
        # No usable pair: only the first phone can define the floor's stack.
        return {members[0]}, {members[0]: 0.0}, []
    # Phones reachable through pairs from the best-connected phone.
    counts = {p: sum(p in o.coef for o in pair_obs) for p in members}
    root = max(members, key=lambda p: counts[p])
    comp = {root}
    grew = True
    while grew:
        grew = False
        for o in pair_obs:
            keys = set(o.coef)
            if keys & comp and not keys <= comp:
                comp |= keys
                grew = True
    idx = {p: k for k, p in enumerate(sorted(comp))}
    rows = [o for o in pair_obs if set(o.coef) <= comp]
    a = np.zeros((len(rows) + 1, len(idx)))
    b = np.zeros(len(rows) + 1)
    sd = np.ones(len(rows) + 1)
    for r, o in enumerate(rows):
        for p, c in o.coef.items():
            a[r, idx[p]] = c
        b[r], sd[r] = o.value, o.sd
    a[-1, :] = 1.0  # gauge: mean zero
    huber = np.ones(len(rows) + 1)
    x = np.zeros(len(idx))
    for _ in range(20):
        w = huber / sd
        x = np.linalg.lstsq(a * w[:, None], b * w, rcond=None)[0]
        z = np.abs(a @ x - b) / sd
        new = np.where(z <= 2.5, 1.0, 2.5 / np.maximum(z, 1e-300))
        new[-1] = 1.0
        if np.allclose(new, huber):
            break
        huber = new
    # A phone all of whose pairs are down-weighted below 1/4 disagrees with the floor.
    kept = set()
    for p in comp:
        pw = [huber[r] for r, o in enumerate(rows) if p in o.coef]
        if len(comp) <= 2 or max(pw) > 0.25:
            kept.add(p)
    offs = {p: float(x[idx[p]]) for p in kept}
    mean = float(np.mean(list(offs.values())))
    row_of = {id(o): r for r, o in enumerate(rows)}
    weights = [float(huber[row_of[id(o)]]) if id(o) in row_of else 0.0 for o in pair_obs]
    return kept, {p: v - mean for p, v in offs.items()}, weights


CROSS_FLOOR_OUTLIER_Z = 3.0
"""A floor-to-floor observation this many sd away from what the clocks say is dropped."""


def screen_against_clocks(
    n_ph: int,
    within: list[LinearObservation],
    cross: list[LinearObservation],
    clock_sd_s: float,
    outlier_prob: float,
    outlier_max_s: float,
    notes: list[str],
    *,
    relative_to_mean: bool,
) -> list[LinearObservation]:
    """The floor-to-floor observations, screened by the phones' own clocks.

    The floors' time bases are known twice, independently: from the
    floor-to-floor correlation (a model of the building's motion, which
    yielding, higher modes and sliding break) and from the NTP clocks of the
    floor's phones (about ``clock_sd_s / sqrt(k)`` for k synced phones). The
    model's own sd (jackknife, band changes) claims a few ms where a strongly
    yielding building can put it hundreds of ms off. Each observation's
    residual against the clocks-only solution is r = value - coef.x0, of
    variance sd^2 + coef' C0 coef. The spread of the residuals (robust: 1.4826
    MAD about their median) beyond that variance is the model's systematic
    error; an observation more than ``CROSS_FLOOR_OUTLIER_Z`` sd (that error
    included) from the clocks is dropped. The kept ones keep their own sd, so
    the clocks do not pull every floor (docs/design-notes.md).

    Only floors with at least two synced phones are screened and enter the
    spread (a lone phone's clock may be the one that is off). With fewer than
    three such observations the spread cannot be estimated and only the screen
    applies. ``relative_to_mean``: the observations are each floor against the
    mean of all floors (the fine step), so a floor far off shifts all the
    others by its share of the mean; their median residual is that shift and
    is taken out of the kept values.
    """
    if not cross:
        return []
    x0, cov0, synced = solve_with_clock_prior(n_ph, within, clock_sd_s, outlier_prob, outlier_max_s)
    resid, var_pred, supported = [], [], []
    for o in cross:
        c = np.zeros(n_ph)
        for p, v in o.coef.items():
            c[p] = v
        resid.append(o.value - float(c @ x0))
        var_pred.append(float(c @ cov0 @ c))
        # The clocks can overrule the lag only where each floor it ties has two or
        # more synced phones that agree: one phone's clock may itself be off by a second,
        # and a whole floor of agreeing clocks all off together is what is improbable.
        sides = [c > 0] if relative_to_mean else [c > 0, c < 0]
        supported.append(all(int(np.sum(synced & side)) >= 2 for side in sides))
    r = np.array(resid)
    v = np.array(var_pred)
    sd = np.array([o.sd for o in cross])
    ok = np.array(supported)
    centre = float(np.median(r[ok])) if relative_to_mean and ok.sum() >= 3 else 0.0
    systematic2 = 0.0
    if ok.sum() >= 3:
        spread = 1.4826 * float(np.median(np.abs(r[ok] - np.median(r[ok]))))
        systematic2 = max(0.0, spread**2 - float(np.median(sd[ok] ** 2 + v[ok])))
    kept = []
    for o, ri, vi, si, sup in zip(cross, r, v, sd, ok, strict=True):
        inflated = math.sqrt(si**2 + systematic2)
        z = abs(ri - centre) / math.sqrt(inflated**2 + vi)
        if sup and z > CROSS_FLOOR_OUTLIER_Z:
            notes.append(
                f"a floor-to-floor lag {ri * 1e3:+.0f} ms from the phones' clocks "
                f"({z:.1f} sd) was dropped."
            )
            continue
        kept.append(LinearObservation(o.coef, o.value - centre, si))
    if systematic2 > 0:
        notes.append(
            f"floor-to-floor lags scatter {math.sqrt(systematic2) * 1e3:.1f} ms beyond their "
            "own sd against the clocks; the screen allowed for it."
        )
    return kept


def solve_with_clock_prior(
    n_ph: int,
    obs: list[LinearObservation],
    clock_sd_s: float,
    outlier_prob: float,
    outlier_max_s: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted least squares of the lag observations plus each phone's clock prior.

    The prior "o_p = 0" has precision r_p / clock_sd^2 + (1 - r_p) / var_uniform,
    r_p the posterior probability that phone p's clock is NTP-synced; r_p and
    the solution are refitted in turn. Returns (offsets, covariance, trusted).
    """
    a = np.zeros((len(obs), n_ph))
    b = np.zeros(len(obs))
    w_obs = np.zeros(len(obs))
    for r, o in enumerate(obs):
        for p, c in o.coef.items():
            a[r, p] += c
        b[r], w_obs[r] = o.value, 1.0 / o.sd**2
    normal_obs = a.T @ (a * w_obs[:, None])
    rhs_obs = a.T @ (b * w_obs)
    var_uniform = outlier_max_s**2 / 3.0
    density_out = outlier_prob / (2.0 * outlier_max_s)

    # Start: the lags alone (gauge left free), then each connected group of phones
    # moved so that its median clock reads zero: robust to a minority of outliers.
    x = np.linalg.lstsq(normal_obs + 1e-12 * np.eye(n_ph) * max(1.0, np.trace(normal_obs)),
                        rhs_obs, rcond=None)[0]  # fmt: skip
    for group in connected_groups(n_ph, obs):
        x[group] -= np.median(x[group])

    resp = np.ones(n_ph)
    cov = np.eye(n_ph) * clock_sd_s**2
    for _ in range(50):
        dens_in = (
            (1.0 - outlier_prob)
            * np.exp(-0.5 * (x / clock_sd_s) ** 2)
            / (math.sqrt(2.0 * math.pi) * clock_sd_s)
        )
        inside = np.abs(x) <= outlier_max_s
        new = dens_in / (dens_in + np.where(inside, density_out, 0.0) + 1e-300)
        precision = new / clock_sd_s**2 + (1.0 - new) / var_uniform
        normal = normal_obs + np.diag(precision)
        cov = np.linalg.inv(normal)
        x_new = cov @ rhs_obs
        done = np.allclose(new, resp, atol=1e-6) and np.allclose(x_new, x, atol=1e-9)
        x, resp = x_new, new
        if done:
            break
    return x, 0.5 * (cov + cov.T), resp > 0.5


def connected_groups(n_ph: int, obs: list[LinearObservation]) -> list[np.ndarray]:
    """Connected groups of phones, linked by sharing an observation."""
    parent = list(range(n_ph))

    def find(p: int) -> int:
        while parent[p] != p:
            parent[p] = parent[parent[p]]
            p = parent[p]
        return p

    for o in obs:
        keys = list(o.coef)
        for q in keys[1:]:
            parent[find(q)] = find(keys[0])
    roots: dict[int, list[int]] = {}
    for p in range(n_ph):
        roots.setdefault(find(p), []).append(p)
    return [np.array(g) for g in roots.values()]
