"""Estimating a floor's motion through intervals where every phone on it slides.

A phone's accelerometer always measures the phone's own absolute
acceleration, sticking or sliding. While it sticks, its velocity is the
floor's. So if a phone sticks at instants t_a and t_b and slides in between,
the floor's velocity change over [t_a, t_b] equals the phone's:

    integral_{t_a}^{t_b} a_floor dt = integral_{t_a}^{t_b} a_phone dt

even though a_phone inside the interval is the friction plateau, not the
floor. The fused floor record (step 4) has a hole wherever no phone on the
floor sticks; this module fills each such run with a curve that

1. meets the fused acceleration at both ends of the run, and
2. integrates to the floor's velocity change that the phones imply,

namely a straight line between the end values plus a parabolic bump
``c * s (1 - s)`` whose size ``c`` satisfies (2). Phones with different
friction slide at different instants, so the parts of [t_a, t_b] outside
the run are measured by the others and enter the constraint as known
integrals. The fill therefore carries the floor's velocity, hence its
displacement, through the slip correctly to first order; what it cannot
know is the shape of the acceleration inside the run, which matters little
for displacement over runs shorter than a fraction of the building period.

One phone's slip may span several of the floor's runs (its floor mates
stick briefly in between): its constraint is then one equation in their
bumps, and it sizes a run once the others are sized by constraints of their
own (:func:`_bump_sizes`); a run is never sized by splitting one velocity
change among several unknowns, and one reached only that way needs two such
constraints that agree. Each run takes the median over its constraints,
robust to a phone whose 'stick' was not one. Runs longer than
``MAX_BRIDGE_S``, or that no constraint sizes, are left unbridged (linear
fill, reported) and count against the floor's coverage.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline import arrays

MAX_BRIDGE_S = 1.5
"""Longest run of a floor without a sticking phone that is bridged."""

MAX_CONSTRAINT_SPAN_S = 4.0
"""A phone's stick-to-stick interval used as a constraint must be at most this long."""

PEELED_MIN_CONSTRAINTS = 2
PEELED_MAX_SPREAD_M_S = 0.1
"""A run sized through other runs' sizes (:func:`_bump_sizes`) needs at least
``PEELED_MIN_CONSTRAINTS`` such constraints whose velocity changes agree within this:
each one carries the other runs' errors, so one alone is not enough."""


@dataclass
class BridgeReport:
    """What the bridge did on one floor (for provenance and uncertainty)."""

    bridged_runs: int = 0
    bridged_samples: int = 0
    unbridged_runs: int = 0
    unbridged_samples: int = 0
    velocity_spread_m_s: list[float] = field(default_factory=list)
    unbridged: list[tuple[int, int]] = field(default_factory=list)
    """[start, end) of every run filled without a velocity constraint, edges included."""

    def as_dict(self) -> dict:
        return {
            "bridged_runs": self.bridged_runs,
            "bridged_samples": self.bridged_samples,
            "unbridged_runs": self.unbridged_runs,
            "unbridged_samples": self.unbridged_samples,
            "max_velocity_spread_m_s": max(self.velocity_spread_m_s, default=0.0),
        }


def bridge_floor(
    floor_acc_m_s2: np.ndarray,
    observed: np.ndarray,
    phone_acc_m_s2: np.ndarray,
    phone_usable: np.ndarray,
    fs: float,
    *,
    max_bridge_s: float = MAX_BRIDGE_S,
    base_m_s2: np.ndarray | None = None,
) -> tuple[np.ndarray, BridgeReport]:
    """Fill the unobserved runs of one floor's fused acceleration.

    ``floor_acc_m_s2`` (n,): fused acceleration, meaningful where
    ``observed``; ``phone_acc_m_s2`` (n, m): this floor's phones on the same
    grid (NaN where missing); ``phone_usable`` (n, m): True where a phone
    sticks and has data. ``base_m_s2`` (n,), optional: a prior shape for the
    fill (e.g. the neighbouring floors' motion interpolated over height);
    the fill is then that shape, corrected to meet the end values and the
    velocity constraint, instead of a straight line. Returns the filled
    record (a new array) and a report.
    """
    acc = np.array(floor_acc_m_s2, dtype=float)
    observed = np.asarray(observed, dtype=bool)
    phones = np.atleast_2d(np.asarray(phone_acc_m_s2, dtype=float).T).T
    usable = np.atleast_2d(np.asarray(phone_usable, dtype=bool).T).T
    n = acc.size
    if observed.shape != (n,) or phones.shape[0] != n or usable.shape != phones.shape:
        raise ValueError("floor record, observed mask and phone arrays must share the time axis")
    dt = 1.0 / fs
    report = BridgeReport()
    max_run = round(max_bridge_s * fs)
    max_span = round(MAX_CONSTRAINT_SPAN_S * fs)
    runs, bumps = [], []
    for start, end in arrays.runs(~observed):
        if start == 0 or end == n:
            report.unbridged.append((start, end))  # nothing to anchor to on one side
            continue
        a_left, a_right = acc[start - 1], acc[end]
        s = (np.arange(start, end) - (start - 1)) / (end - (start - 1))
        line = a_left + (a_right - a_left) * s
        if base_m_s2 is not None and np.all(np.isfinite(base_m_s2[start - 1 : end + 1])):
            b = base_m_s2
            line = b[start:end] + (a_left - b[start - 1]) * (1 - s) + (a_right - b[end]) * s
        acc[start:end] = line
        runs.append((start, end))
        bumps.append(s * (1.0 - s))
    short = [k for k, (start, end) in enumerate(runs) if end - start <= max_run]
    constraints = _constraints(acc, observed, phones, usable, runs, short, max_span, max_run, dt)
    sizes, spreads = _bump_sizes(constraints, [dt * b.sum() for b in bumps])
    for k, (start, end) in enumerate(runs):
        if k not in sizes:
            report.unbridged_runs += 1
            report.unbridged_samples += end - start
            report.unbridged.append((start, end))
            continue
        acc[start:end] += sizes[k] * bumps[k]
        report.bridged_runs += 1
        report.bridged_samples += end - start
        report.velocity_spread_m_s.append(spreads[k])
    return acc, report


def _constraints(acc, observed, phones, usable, runs, short, max_span, max_run, dt):
    """Per phone slip that covers floor runs: (the runs' indices, the velocity change
    their bumps must add to ``acc``, the line-filled record).

    For run k and phone p: t_a is p's last sticking sample before the run, t_b its
    first after; every floor run inside (t_a, t_b) is covered (p slides throughout,
    so the floor is unobserved only in whole runs there). The constraint holds when
    all those runs are short enough, the span is at most ``max_span`` (``max_run``,
    the longest run bridged, when it covers several runs: the unknown shapes inside
    must not matter more than one bridged run's) and p has data throughout: sum of
    bumps = integral of p over [t_a, t_b] - that of ``acc``.
    """
    starts = np.array([start for start, _ in runs])
    ends = np.array([end for _, end in runs])
    found = {}
    for k in short:
        start, end = runs[k]
        for p in range(phones.shape[1]):
            before = np.flatnonzero(usable[:start, p])
            after = np.flatnonzero(usable[end:, p])
            if before.size == 0 or after.size == 0:
                continue
            t_a, t_b = int(before[-1]), end + int(after[0])
            if (p, t_a) in found or t_b - t_a > max_span:
                continue
            if not np.all(np.isfinite(phones[t_a : t_b + 1, p])):
                continue
            covered = np.flatnonzero((starts > t_a) & (ends <= t_b))
            if covered.size > 1 and t_b - t_a > max_run:
                continue
            if not set(covered.tolist()) <= set(short) or not observed[[t_a, t_b]].all():
                continue
            phone_dv = np.trapezoid(phones[t_a : t_b + 1, p], dx=dt)
            found[(p, t_a)] = (
                tuple(covered.tolist()),
                phone_dv - np.trapezoid(acc[t_a : t_b + 1], dx=dt),
            )
    return list(found.values())


def _bump_sizes(constraints, bump_integrals):
    """Run index -> bump size c, and run index -> spread of its constraints' velocity
    changes (m/s).

    Round by round, a run is sized by the constraints that the runs sized so far
    reduce to it alone: first the single-run ones, then those of a slip spanning
    several runs once the others are known (one equation sizes one run). A run
    takes the median over those constraints, robust to a phone whose 'stick' was
    not one; a run that only multi-run constraints reach needs
    ``PEELED_MIN_CONSTRAINTS`` of them agreeing within ``PEELED_MAX_SPREAD_M_S``,
    since each carries the other runs' errors.
    """
    sizes: dict[int, float] = {}
    spreads: dict[int, float] = {}
    while True:
        reduced: dict[int, list[tuple[bool, float]]] = {}
        for covered, target in constraints:
            unknown = [k for k in covered if k not in sizes]
            if len(unknown) == 1:
                known = sum(sizes[k] * bump_integrals[k] for k in covered if k in sizes)
                reduced.setdefault(unknown[0], []).append((len(covered) > 1, target - known))
        progress = False
        for k, found in reduced.items():
            targets = [t for _, t in found]
            spread = float(np.ptp(targets)) if len(targets) > 1 else 0.0
            through_others = all(multi for multi, _ in found)
            if through_others and (
                len(targets) < PEELED_MIN_CONSTRAINTS or spread > PEELED_MAX_SPREAD_M_S
            ):
                continue  # not corroborated
            sizes[k] = float(np.median(targets)) / bump_integrals[k]
            spreads[k] = spread
            progress = True
        if not progress:
            return sizes, spreads


def height_base(
    acc_m_s2: np.ndarray, observed: np.ndarray, elevation_m: np.ndarray, f: int
) -> np.ndarray:
    """Floor ``f``'s acceleration guessed from the nearest observed floors at each instant.

    ``acc_m_s2`` / ``observed`` (n, n_floors): the fused floors; ``elevation_m`` (n_floors,).
    Linear in elevation between the nearest observed floor below and above
    (floors move in a smooth shape over height), or extrapolated from the two
    nearest on one side for the top or bottom floor; NaN where neither is
    possible. The bridge (``base_m_s2`` of :func:`bridge_floor`) corrects it to the
    ends and the velocity constraint.
    """
    acc, elevation = acc_m_s2, elevation_m
    base = np.full(acc.shape[0], np.nan)
    need = np.flatnonzero(~observed[:, f])
    for k in need:
        seen = np.flatnonzero(observed[k])
        below, above = seen[seen < f], seen[seen > f]
        if below.size and above.size:
            lo, hi = below[-1], above[0]
        elif below.size >= 2:
            lo, hi = below[-2], below[-1]
        elif above.size >= 2:
            lo, hi = above[0], above[1]
        else:
            continue
        w = (elevation[f] - elevation[lo]) / (elevation[hi] - elevation[lo])
        base[k] = acc[k, lo] + w * (acc[k, hi] - acc[k, lo])
    for k in (need - 1, need + 1):  # the run's end samples anchor the shape
        k = k[(k >= 0) & (k < acc.shape[0])]
        base[k] = np.where(np.isnan(base[k]), acc[k, f], base[k])
    return base
