"""Step 2: every phone's clock offset against one building-wide time base.

Not in the seed (its phones shared one shake table and one clock); needed
because a clock offset dt moves a floor's displacement by about v dt.
:func:`estimate_clock_offsets` runs four stages, each a function below:

1. :func:`link_within_floors`: pair lags between the phones of a floor,
   solved robustly for their relative offsets;
2. :func:`stack_floors`: each floor's phones moved onto its mean time base
   and averaged;
3. :func:`coarse_floor_lags` and :func:`fine_floor_observations`: the floor
   stacks tied to each other (low band in phase; then the modal subspace);
4. :func:`offsets_from_observations`: everything solved together with each
   phone's own clock as a prior (:mod:`pipeline.timebase.observations`).

Conventions as in :mod:`pipeline.timebase.correlation`: NaN is an absent
sample, a lag of a record against a reference means the record is late.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.arrays import sample_linear
from pipeline.checks import sampling_rate_hz
from pipeline.timebase.correlation import as_record, bandpass, peak_lag, sample_weights
from pipeline.timebase.floor_subspace import subspace_delays
from pipeline.timebase.observations import (
    LinearObservation,
    robust_floor_offsets,
    screen_against_clocks,
    solve_with_clock_prior,
)

__all__ = [
    "CLOCK_OUTLIER_MAX_S",
    "CLOCK_OUTLIER_PROB",
    "ClockOffsets",
    "ClockPrior",
    "PhoneRecords",
    "check_phone_records",
    "estimate_clock_offsets",
    "offsets_from_observations",
]

CLOCK_OUTLIER_PROB = 0.1
"""Prior probability that a phone's own clock is not NTP-synced (``estimate_clock_offsets``)."""

CLOCK_OUTLIER_MAX_S = 1.0
"""Such a clock is off by anything within +/- this, s (uniform)."""

MIN_USABLE_S = 4.0
"""A phone with less usable record than this, s, is placed by its own clock only."""


@dataclass(frozen=True)
class ClockOffsets:
    """Each phone's clock against one building-wide time base.

    ``offset_s`` (P,): phone clock minus building time, s; a phone's record
    goes on the building's axis with ``shift(record, offset_s[p], fs=fs)``
    (after any ``start_s`` difference). ``sd_s`` (P,): its standard deviation,
    s. ``covariance_s2`` (P, P): the full covariance; the uncertainty of a
    difference between phones (what a drift needs) is
    var_p + var_q - 2 cov_pq, which is smaller than sd_p and sd_q suggest when
    both lean on the same time base. ``clock_trusted`` (P,): the phone's own
    clock agrees with the time base within its NTP error (posterior
    probability > 0.5 of being an NTP-synced phone). ``linked`` (P,): the
    offset rests on correlation with other phones (False: only on the phone's
    own clock). ``floor_lag_s``: {(f, g): lag of floor f's stack against floor
    g's, s}. ``notes``: what was dropped and why.
    """

    offset_s: np.ndarray
    sd_s: np.ndarray
    covariance_s2: np.ndarray
    clock_trusted: np.ndarray
    linked: np.ndarray
    floor_lag_s: dict[tuple[int, int], float]
    notes: tuple[str, ...]


@dataclass(frozen=True)
class ClockPrior:
    """A phone's own clock: N(0, ``sd_s``) when NTP-synced, else (probability
    ``outlier_prob``) off by anything uniform in +/- ``outlier_max_s``; seconds."""

    sd_s: float
    outlier_prob: float
    outlier_max_s: float


@dataclass(frozen=True)
class PhoneRecords:
    """The checked input of a clock estimator.

    ``records`` (P,) 1-D accelerations on each phone's clock, NaN where absent;
    ``floors`` (P,); ``start_s`` (P,) phone-clock time of each first sample, s;
    ``weights`` (P,) per-sample weights in [0, 1], zero where the record is NaN;
    ``fs`` Hz.
    """

    records: tuple[np.ndarray, ...]
    floors: tuple[int, ...]
    start_s: np.ndarray
    weights: tuple[np.ndarray, ...]
    fs: float

    @property
    def n_phones(self) -> int:
        return len(self.records)

    def usable(self, p: int) -> bool:
        """Phone p holds at least ``MIN_USABLE_S`` of weighted samples."""
        return float(self.weights[p].sum()) >= MIN_USABLE_S * self.fs


def check_phone_records(
    records: Sequence[np.ndarray],
    floors: Sequence[int],
    fs: float,
    weights: Sequence[np.ndarray | None] | None,
    start_s: Sequence[float] | None,
    prior: ClockPrior,
    max_offset_s: float,
    *,
    caller: str,
) -> PhoneRecords:
    """The estimator's input and settings checked (ValueError naming the bad one)."""
    fs = sampling_rate_hz(fs)
    recs = [as_record(r, f"records[{k}]") for k, r in enumerate(records)]
    n_ph = len(recs)
    if n_ph == 0:
        raise ValueError(f"{caller} needs at least one record.")
    fl = [int(f) for f in floors]
    if len(fl) != n_ph:
        raise ValueError(f"floors must give one floor per record ({n_ph}), got {len(fl)}.")
    starts = np.zeros(n_ph) if start_s is None else np.asarray(start_s, dtype=float)
    if starts.shape != (n_ph,) or not np.all(np.isfinite(starts)):
        raise ValueError(f"start_s must hold {n_ph} finite times, got {start_s!r}.")
    ws = [None] * n_ph if weights is None else list(weights)
    if len(ws) != n_ph:
        raise ValueError(f"weights must have one entry per record ({n_ph}), got {len(ws)}.")
    for name, value in (("clock_sd_s", prior.sd_s), ("clock_outlier_max_s", prior.outlier_max_s),
                        ("max_offset_s", max_offset_s)):  # fmt: skip
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be finite and > 0 s, got {value}.")
    if not 0.0 <= prior.outlier_prob < 1.0:
        raise ValueError(f"clock_outlier_prob must be in [0, 1), got {prior.outlier_prob}.")
    raw_w = [
        sample_weights(r, w, f"weights[{k}]") for k, (r, w) in enumerate(zip(recs, ws, strict=True))
    ]
    return PhoneRecords(tuple(recs), tuple(fl), starts, tuple(raw_w), fs)


def estimate_clock_offsets(
    records: Sequence[np.ndarray],
    floors: Sequence[int],
    fs: float,
    *,
    weights: Sequence[np.ndarray | None] | None = None,
    start_s: Sequence[float] | None = None,
    max_offset_s: float = 2.0,
    within_band_hz: tuple[float, float] = (0.5, 20.0),
    floor_band_hz: tuple[float, float] = (0.1, 1.5),
    coarse_band_hz: tuple[float, float] = (0.1, 0.5),
    floor_rank: int = 2,
    clock_sd_s: float = 0.020,
    clock_outlier_prob: float = CLOCK_OUTLIER_PROB,
    clock_outlier_max_s: float = CLOCK_OUTLIER_MAX_S,
    cross_floor_sd_s: float = 0.002,
    min_correlation: float = 0.5,
    n_segments: int = 12,
) -> ClockOffsets:
    """Clock offset of every phone against a building-wide time base, with uncertainty.

    Parameters
    ----------
    records : P horizontal accelerations, m/s^2, each sampled at ``fs`` on its
        phone's own clock, sample k at phone time ``start_s[p] + k / fs``; NaN
        where absent. One common axis (the chain rotates phones first).
    floors : floor of each record (any integers).
    fs : sampling rate, Hz.
    weights : optional per-sample weights in [0, 1] per record (0 where a phone
        is suspected of sliding or the data is bad).
    start_s : phone-clock time of each record's first sample, s (default 0).
    max_offset_s : largest offset difference searched between two phones, s.
    within_band_hz : band of the within-floor correlation, Hz.
    floor_band_hz : band of the fine across-floor step, Hz: it should hold the
        ground motion and the first mode(s) (default up to 1.5 Hz, for a first
        period near 1 s; scale the top with 1 / T1).
    coarse_band_hz : band of the coarse across-floor step, Hz: at and below
        about half the first-mode frequency floors move nearly in phase.
    floor_rank : signals mixed into the floor motions in ``floor_band_hz``
        (2: the ground motion and the first mode).
    clock_sd_s, clock_outlier_prob, clock_outlier_max_s : the prior on a
        phone's own clock: N(0, clock_sd_s) for an NTP-synced phone, with
        probability ``clock_outlier_prob`` uniform in +/- clock_outlier_max_s.
    cross_floor_sd_s : least systematic error granted to a floor's time base, s.
    min_correlation : pairs whose correlation peak is lower are not used.
    n_segments : segments of the jackknife that gives each lag's sd.

    Method
    ------
    1. Within a floor every phone on a desk feels the same motion: each pair
       is cross-correlated in ``within_band_hz`` (sub-sample peak, jackknife
       sd) and the pairwise lags are solved for the phones' relative offsets
       by iteratively reweighted least squares (Huber), which rejects a phone
       that disagrees with its floor mates (sliding, a bump).
    2. Each floor's phones, shifted by those relative offsets, are averaged
       into a floor stack whose time base is the mean offset of its phones.
       Coarse: every pair of stacks, low-passed to ``coarse_band_hz``, is
       cross-correlated within +/- ``max_offset_s`` (this catches a floor
       whose phones are all far off). Fine (with at least ``floor_rank`` + 1
       floors): a linear, classically damped building moves every floor as an
       instantaneous mix of a few common signals (ground motion, modal
       accelerations), so each stack, moved by its time base, is fitted by
       the rank-``floor_rank`` principal subspace of the other stacks in
       ``floor_band_hz`` and the time base maximising the explained energy is
       kept (``floor_subspace.subspace_delays``); no in-phase assumption is needed. Each
       floor's sd adds, in quadrature to the delete-one-segment jackknife, a
       systematic term: the larger of ``cross_floor_sd_s`` and the change of
       the result when the band's top moves by -25 % and +25 % (the model is
       only approximate: higher modes, yielding). With fewer floors the
       coarse lags are used, with the same kind of sd.
    3. The lags fix every offset relative to the others; the phones' own clocks
       anchor the whole: each phone's clock is an observation "offset = 0"
       weighted by the posterior probability that it is NTP-synced (a
       two-component mixture, refitted until it settles). So the time base is
       in effect the consensus of the NTP-synced clocks, and a phone off by
       0.8 s is recognised as an outlier and corrected by correlation rather
       than dragging the others. The offsets are the weighted least-squares
       solution, their covariance its inverse normal matrix.

    The anti-alias filter of a phone delays its record by about one output
    sample; phones of different models therefore show that delay difference
    in their offsets, which is what aligning their records needs.
    A phone's clock rate error (tens of ppm) is neglected: a few ms per minute.
    """
    prior = ClockPrior(clock_sd_s, clock_outlier_prob, clock_outlier_max_s)
    phones = check_phone_records(records, floors, fs, weights, start_s, prior, max_offset_s,
                                 caller="estimate_clock_offsets")  # fmt: skip
    fs = phones.fs
    notes: list[str] = []
    max_lag = max(1, round(max_offset_s * fs))
    within = link_within_floors(phones, within_band_hz, max_lag, min_correlation, n_segments,
                                notes)  # fmt: skip
    stacks = stack_floors(phones, within)
    floor_lag, coarse = coarse_floor_lags(stacks, fs, coarse_band_hz, max_lag, min_correlation,
                                          n_segments, cross_floor_sd_s, notes)  # fmt: skip
    cross = fine_floor_observations(stacks, coarse, fs, floor_band_hz, floor_rank, n_segments,
                                    cross_floor_sd_s)  # fmt: skip
    relative_to_mean = cross is not None
    if cross is None:
        cross = coarse_floor_observations(stacks, coarse, coarse_band_hz, notes)
    obs = list(within.observations)
    obs.extend(screen_against_clocks(phones.n_phones, obs, cross, prior.sd_s, prior.outlier_prob,
                                     prior.outlier_max_s, notes,
                                     relative_to_mean=relative_to_mean))  # fmt: skip
    return offsets_from_observations(phones.n_phones, obs, prior, floor_lag, notes)


# --------------------------------------------------------------------------
# Stage 1: within each floor
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class WithinFloors:
    """Stage 1's result: the pair observations kept (sd from the robust fit),
    each phone's offset relative to its floor stack's time base (s), and whether
    the phone is in its floor's stack."""

    observations: tuple[LinearObservation, ...]
    relative_s: np.ndarray
    in_stack: np.ndarray


def link_within_floors(
    phones: PhoneRecords,
    band_hz: tuple[float, float],
    max_lag: int,
    min_correlation: float,
    n_segments: int,
    notes: list[str],
) -> WithinFloors:
    """Each floor's phone pairs cross-correlated in ``band_hz``, solved by Huber IRLS."""
    fs, starts, n_ph = phones.fs, phones.start_s, phones.n_phones
    usable = [phones.usable(p) for p in range(n_ph)]
    for p in range(n_ph):
        if not usable[p]:
            notes.append(f"phone {p}: under 4 s of usable samples; offset from its clock only.")
    band = [
        bandpass(r, w, fs, band_hz) for r, w in zip(phones.records, phones.weights, strict=True)
    ]
    # Pairs share phones, so their errors are not independent; inflating each
    # pair's sd by sqrt(k/2) keeps k phones from counting as k(k-1)/2 pairs.
    obs: list[LinearObservation] = []
    relative = np.zeros(n_ph)  # offset relative to the floor's stack
    in_stack = np.zeros(n_ph, dtype=bool)
    for f in sorted(set(phones.floors)):
        members = [p for p in range(n_ph) if phones.floors[p] == f and usable[p]]
        pair_obs = []
        for ai, p in enumerate(members):
            for q in members[ai + 1 :]:
                est = peak_lag(*band[q], *band[p], fs, max_lag, 0.5, n_segments)
                if not (math.isfinite(est.lag_s) and math.isfinite(est.sd_s)) or est.at_edge:
                    notes.append(f"floor {f}: phones {p} and {q} found no correlation peak.")
                    continue
                if est.correlation < min_correlation:
                    notes.append(
                        f"floor {f}: phones {p} and {q} correlate at {est.correlation:.2f} only;"
                        " pair not used."
                    )
                    continue
                # lag of p against q (arrays) -> o_p - o_q, see the module docstring.
                value = est.lag_s + starts[p] - starts[q]
                sd = math.hypot(est.sd_s, 0.02 / fs) * math.sqrt(max(1.0, len(members) / 2.0))
                pair_obs.append(LinearObservation({p: 1.0, q: -1.0}, value, sd))
        kept, rel, pair_weight = robust_floor_offsets(members, pair_obs)
        for p in members:
            if p not in kept:
                notes.append(
                    f"floor {f}: phone {p} is not consistently linked to its floor mates "
                    "(sliding? no correlation?); not stacked."
                )
        # Down-weighted pairs stay in, with the sd the robust fit gave them.
        obs.extend(
            LinearObservation(o.coef, o.value, o.sd / math.sqrt(wt))
            for o, wt in zip(pair_obs, pair_weight, strict=True)
            if wt > 0
        )
        for p in kept:
            relative[p] = rel[p]
            in_stack[p] = True
    return WithinFloors(tuple(obs), relative, in_stack)


# --------------------------------------------------------------------------
# Stage 2: floor stacks
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class FloorStack:
    """A floor's phones moved onto the floor's mean time base and averaged.

    ``acc`` the weighted mean record (NaN where no phone holds data), ``weight``
    its weight capped at 1, ``members`` the phones in it (their mean offset is
    the stack's time base).
    """

    acc: np.ndarray
    weight: np.ndarray
    members: tuple[int, ...]

    @property
    def mean_coef(self) -> dict[int, float]:
        """The stack's time base m_f = sum_p o_p / k_f as a linear observation's coefficients."""
        return {p: 1.0 / len(self.members) for p in self.members}


def stack_floors(phones: PhoneRecords, within: WithinFloors) -> dict[int, FloorStack]:
    """{floor: its stack}, for every floor with a phone in its stack."""
    fs, starts = phones.fs, phones.start_s
    stacks: dict[int, FloorStack] = {}
    for f in sorted(set(phones.floors)):
        members = [
            p for p in range(phones.n_phones) if phones.floors[p] == f and within.in_stack[p]
        ]
        if not members:
            continue
        length = max(phones.records[p].size for p in members)
        total = np.zeros(length)
        weight = np.zeros(length)
        for p in members:
            # Phone p's axis is the floor's axis shifted by relative[p] - (start shift).
            pos = np.arange(length) + (within.relative_s[p] - starts[p]) * fs
            moved = sample_linear(phones.records[p], pos)
            wp = sample_linear(phones.weights[p], pos)
            ok = np.isfinite(moved) & np.isfinite(wp) & (wp > 0)
            total[ok] += wp[ok] * moved[ok]
            weight[ok] += wp[ok]
        stack = np.where(weight > 0, total / np.maximum(weight, 1e-300), np.nan)
        stacks[f] = FloorStack(stack, np.minimum(weight, 1.0), tuple(members))
    return stacks


# --------------------------------------------------------------------------
# Stage 3: floors against each other
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class CoarseLag:
    """Lag of the ``a``-th stacked floor against the ``b``-th (sorted order), s, and its sd."""

    a: int
    b: int
    lag_s: float
    sd_s: float


def coarse_floor_lags(
    stacks: dict[int, FloorStack],
    fs: float,
    band_hz: tuple[float, float],
    max_lag: int,
    min_correlation: float,
    n_segments: int,
    cross_floor_sd_s: float,
    notes: list[str],
) -> tuple[dict[tuple[int, int], float], list[CoarseLag]]:
    """Every pair of floor stacks in the low band, searched widely (a whole floor off by up to
    ``max_lag`` samples is caught). Returns ({(f, g): lag_s}, the lags with their sd)."""
    floor_lag: dict[tuple[int, int], float] = {}
    stacked = sorted(stacks)
    n_fl = len(stacked)
    coarse: list[CoarseLag] = []
    for a, f in enumerate(stacked):
        for g in stacked[a + 1 :]:
            sf, sg = stacks[f], stacks[g]
            bf = bandpass(sf.acc, sf.weight, fs, band_hz)
            bg = bandpass(sg.acc, sg.weight, fs, band_hz)
            est = peak_lag(*bg, *bf, fs, max_lag, 0.5, n_segments)
            if not (math.isfinite(est.lag_s) and math.isfinite(est.sd_s)) or est.at_edge:
                notes.append(f"floors {f} and {g}: no correlation peak in {band_hz} Hz.")
            elif est.correlation < min_correlation:
                notes.append(
                    f"floors {f} and {g}: correlate at {est.correlation:.2f} only; not linked."
                )
            else:
                floor_lag[(f, g)] = est.lag_s
                # Floors are in phase only as the frequency goes to zero: the change
                # of the lag when the band's top is halved shows how far off it is.
                half = (band_hz[0], max(1.5 * band_hz[0], band_hz[1] / 2))
                hf = bandpass(sf.acc, sf.weight, fs, half)
                hg = bandpass(sg.acc, sg.weight, fs, half)
                low = peak_lag(*hg, *hf, fs, max(2, round(0.25 * fs)), 0.5, 0,
                               center=round(est.lag_s * fs))  # fmt: skip
                spread = abs(low.lag_s - est.lag_s) if math.isfinite(low.lag_s) else 0.0
                systematic = max(cross_floor_sd_s, spread)
                sd = math.hypot(est.sd_s, systematic) * math.sqrt(max(1.0, n_fl / 2.0))
                coarse.append(CoarseLag(stacked.index(f), stacked.index(g), est.lag_s, sd))
    return floor_lag, coarse


def coarse_floor_observations(
    stacks: dict[int, FloorStack],
    coarse: list[CoarseLag],
    band_hz: tuple[float, float],
    notes: list[str],
) -> list[LinearObservation]:
    """The coarse lags as observations m_a - m_b (when the fine step cannot run)."""
    stacked = sorted(stacks)
    n_fl = len(stacked)
    if n_fl > 1 and coarse:
        notes.append(
            f"{n_fl} floors only: floor-to-floor offsets from the {band_hz} Hz band "
            "assume floors move in phase there."
        )
    cross = []
    for c in coarse:
        coef = dict(stacks[stacked[c.a]].mean_coef)
        for q, v in stacks[stacked[c.b]].mean_coef.items():
            coef[q] = coef.get(q, 0.0) - v
        cross.append(LinearObservation(coef, c.lag_s, c.sd_s))
    return cross


def fine_floor_observations(
    stacks: dict[int, FloorStack],
    coarse: list[CoarseLag],
    fs: float,
    band_hz: tuple[float, float],
    rank: int,
    n_segments: int,
    cross_floor_sd_s: float,
) -> list[LinearObservation] | None:
    """Each floor's time base against the mean of all, from the modal subspace, or None.

    None with fewer than ``rank`` + 1 floors, no coarse lag to start from, or
    stacks the subspace cannot use. Each floor against the rank-r subspace of
    the others (floor motions are mixtures of a few common signals: the ground
    motion and the modal responses), which holds with no phase assumption.
    """
    stacked = sorted(stacks)
    n_fl = len(stacked)
    if not (n_fl - 1 >= rank and coarse):
        return None
    accs = [stacks[f].acc for f in stacked]
    wts = [stacks[f].weight for f in stacked]
    init = relative_floor_times(n_fl, coarse)
    fine = subspace_delays(accs, wts, fs, band_hz, rank, init, n_segments)
    if fine is None:
        return None
    delta, jk_sd = fine
    variants = []
    for factor in (0.75, 1.25):
        alt = subspace_delays(accs, wts, fs, (band_hz[0], band_hz[1] * factor), rank, delta, 0)
        if alt is not None:
            variants.append(alt[0])
    spread = np.max(np.abs(np.array(variants) - delta), axis=0) if variants else 0.0
    systematic = np.maximum(cross_floor_sd_s, spread)
    cross = []
    for k, f in enumerate(stacked):
        coef = {p: c * 1.0 for p, c in stacks[f].mean_coef.items()}
        for g in stacked:
            for q, c in stacks[g].mean_coef.items():
                coef[q] = coef.get(q, 0.0) - c / n_fl
        sd = math.hypot(jk_sd[k], systematic[k])
        cross.append(LinearObservation(coef, float(delta[k]), sd))
    return cross


def relative_floor_times(n_fl: int, pairs: list[CoarseLag]) -> np.ndarray:
    """Floor time bases (mean zero) from pairwise lags m_a - m_b, least squares."""
    a = np.zeros((len(pairs) + 1, n_fl))
    b = np.zeros(len(pairs) + 1)
    for r, c in enumerate(pairs):
        a[r, c.a], a[r, c.b], b[r] = 1.0 / c.sd_s, -1.0 / c.sd_s, c.lag_s / c.sd_s
    a[-1, :] = 1.0 / min(c.sd_s for c in pairs)
    return np.linalg.lstsq(a, b, rcond=None)[0]


# --------------------------------------------------------------------------
# Stage 4: the solution
# --------------------------------------------------------------------------


def offsets_from_observations(
    n_ph: int,
    obs: list[LinearObservation],
    prior: ClockPrior,
    floor_lag: dict[tuple[int, int], float],
    notes: list[str],
) -> ClockOffsets:
    """The offsets solved from the observations and the clocks' prior, with their covariance."""
    offset, cov, trusted = solve_with_clock_prior(
        n_ph, obs, prior.sd_s, prior.outlier_prob, prior.outlier_max_s
    )
    linked = np.zeros(n_ph, dtype=bool)
    for o in obs:
        for p in o.coef:
            linked[p] = True
    for p in np.flatnonzero(~trusted):
        notes.append(f"phone {p}: own clock is off by {offset[p]:+.3f} s; corrected.")
    return ClockOffsets(
        offset_s=offset,
        sd_s=np.sqrt(np.diag(cov)),
        covariance_s2=cov,
        clock_trusted=trusted,
        linked=linked,
        floor_lag_s=floor_lag,
        notes=tuple(notes),
    )
