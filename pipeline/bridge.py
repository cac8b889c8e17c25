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
Runs longer than ``MAX_BRIDGE_S``, or with no phone sticking on both sides,
are left unbridged (linear fill, reported) and count against the floor's
coverage.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MAX_BRIDGE_S = 1.5
"""Longest run of a floor without a sticking phone that is bridged."""

MAX_CONSTRAINT_SPAN_S = 4.0
"""A phone's stick-to-stick interval used as a constraint must be at most this long."""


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


def runs_of(mask: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs [start, end) where ``mask`` is True."""
    padded = np.concatenate([[False], np.asarray(mask, dtype=bool), [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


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
    for start, end in runs_of(~observed):
        if start == 0 or end == n:
            report.unbridged.append((start, end))  # nothing to anchor to on one side
            continue
        a_left, a_right = acc[start - 1], acc[end]
        s = (np.arange(start, end) - (start - 1)) / (end - (start - 1))
        line = a_left + (a_right - a_left) * s
        if base_m_s2 is not None and np.all(np.isfinite(base_m_s2[start - 1 : end + 1])):
            b = base_m_s2
            line = b[start:end] + (a_left - b[start - 1]) * (1 - s) + (a_right - b[end]) * s
        targets = []
        if end - start <= max_run:
            targets = _run_integrals(acc, observed, phones, usable, start, end, max_span, dt)
        if not targets:
            acc[start:end] = line
            report.unbridged_runs += 1
            report.unbridged_samples += end - start
            report.unbridged.append((start, end))
            continue
        target = float(np.median(targets))  # robust to a phone whose 'stick' was not one
        # trapezoid integral over [start-1, end] of the line alone, then size the bump
        line_integral = dt * (0.5 * a_left + line.sum() + 0.5 * a_right)
        bump = s * (1.0 - s)
        c = (target - line_integral) / (dt * bump.sum())
        acc[start:end] = line + c * bump
        report.bridged_runs += 1
        report.bridged_samples += end - start
        report.velocity_spread_m_s.append(float(np.ptp(targets)) if len(targets) > 1 else 0.0)
    return acc, report


def _run_integrals(
    acc: np.ndarray,
    observed: np.ndarray,
    phones: np.ndarray,
    usable: np.ndarray,
    start: int,
    end: int,
    max_span: int,
    dt: float,
) -> list[float]:
    """Per phone, the floor's velocity change over [start-1, end] that its slip implies."""
    targets = []
    for p in range(phones.shape[1]):
        before = np.flatnonzero(usable[:start, p])
        after = np.flatnonzero(usable[end:, p])
        if before.size == 0 or after.size == 0:
            continue
        t_a, t_b = int(before[-1]), end + int(after[0])
        if t_b - t_a > max_span or not np.all(np.isfinite(phones[t_a : t_b + 1, p])):
            continue
        # the floor must be observed on [t_a, start-1] and [end, t_b] (one run per constraint)
        if not (observed[t_a:start].all() and observed[end : t_b + 1].all()):
            continue
        phone_dv = np.trapezoid(phones[t_a : t_b + 1, p], dx=dt)
        known = np.trapezoid(acc[t_a:start], dx=dt) + np.trapezoid(acc[end : t_b + 1], dx=dt)
        targets.append(phone_dv - known)
    return targets
