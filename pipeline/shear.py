"""Step 5b: the low band the high-pass removed, restored from the story shear.

Not in the seed, whose shake-table floors stayed elastic. Step 5 must high-pass
the floor accelerations before integrating (seed §5.2.6 plus the SNR corner of
:func:`pipeline.integrate.snr_corner_hz`, 0.05-0.5 Hz), and a story that yields
moves in long one-sided plastic excursions whose content lies below that corner:
the high-pass alone loses a large part of such a story's peak *even with
noise-free floor records*. Integrating lower only trades that loss for the
phones' noise. Something other than integration has to tell the low band.

The physics that does: Newton's second law for the part of the building above
story k. The story's restoring force (its frame plus its damping) carries the
inertia of every floor above it, ``V_k(t) = -sum_{j>=k} m_j a_j(t)``, where
``a_j`` are the floors' *absolute* accelerations: exactly what the phones
measure, with no integration, so no low-frequency drift. quaketag does not know
the floor masses (CONTRACT §2 has none), so equal masses are taken and the force
is known up to a factor, ``S_k = sum_{j>=k} a_j`` (a lighter roof changes the
shape of ``S_k`` only a little; the factor is identified). The story drift is
modelled as

    d_k(t) = beta_k S_k(t) + gamma_k v_k(t) + p_k(t)

with ``beta_k`` the story's flexibility over the mass (negative: the restoring
force opposes the inertia), ``gamma_k v_k`` the part of the force the damping
carries (``v_k`` the story's drift velocity), and ``p_k`` the plastic drift, which
changes only while the story *flows*: loading (moving the way the force pushes it)
at over ``flow_fraction`` of its peak force on that side. Inside a flow interval
the plastic drift grows with the drift itself, so each interval adds one unknown
times the drift accumulated inside it.

Identification: the high-passed drift of step 5 is regressed on the same
high-pass of each term (least squares; the filter is linear, so it cancels).
Restoration: ``d = d_hp + LP(beta S + p)``, with ``LP = 1 - HP`` the complement of
the very filter step 5 used. Above the corner the measured drift stands
untouched; only the band the filter removed comes from the force model. A story
whose fit does not explain its high-passed drift (R^2 below ``min_r2``, or a
flexibility of the wrong sign) keeps the plain high-passed drift.

Plastic terms fitted to a story that stayed elastic fit the phones' errors and
add them to its low band, so a story is taken to have flowed only when both (a)
its drift outgrew its force (:func:`_apparent_ductility` at least ``min_ductility``) and
(b) the plastic terms remove ``min_plastic_cut`` of what the elastic fit leaves;
each plastic share is bounded (``PLASTIC_SHARE_MAX``). Stories that yielded only a
little (ductility 2-3) mostly fail (a) and keep the elastic model's low band: the
restoration recovers the large plastic excursions, not the small ones.

Measured losses and errors: docs/design-notes.md, "pipeline/shear.py".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import optimize, signal

from pipeline import integrate
from pipeline.arrays import runs
from pipeline.filters import butter_sos

FLOW_FRACTION = 0.75
"""A story flows while loading at over this share of its peak force on that side."""

MIN_APPARENT_DUCTILITY = 1.5
"""A story is taken to have flowed only if its drift outgrew its force this much."""

FORCE_SMOOTHING_CORNERS = 4.0
"""The force that decides where a story flows is low-passed at this many corners."""

PLASTIC_SHARE_MAX = 2.0
"""Upper bound of an interval's plastic drift over the drift its high-passed velocity
accumulated: all of a flow's drift is plastic, but the high-pass under-counts a long
flow, so the bound is above 1 (docs/design-notes.md, "pipeline/shear.py")."""

MIN_R2 = 0.8
"""Share of the high-passed drift's variance the force model must explain to be used."""

MIN_PLASTIC_CUT = 0.35
"""The plastic terms are kept only where they remove this share of the variance the
elastic fit leaves: fitted to a story that stayed elastic they would add their noise to
its low band (a few dozen terms fitted to noise remove about a tenth of it)."""


@dataclass(frozen=True)
class Restored:
    """Story drifts (m, N) in metres with their low band restored, and how, per story.

    ``applied`` (N,) bool: the force model was used; ``r2`` (N,): the share of the
    high-passed drift it explained (NaN where it could not be fitted);
    ``flow_intervals`` (N,): how many plastic-flow intervals it used (0: the story was
    taken as elastic); ``apparent_ductility`` (N,): the peak drift over the elastic
    drift of the peak force (:func:`_apparent_ductility`).
    """

    drift_m: np.ndarray
    applied: np.ndarray
    r2: np.ndarray
    flow_intervals: np.ndarray
    apparent_ductility: np.ndarray


def story_force_sums(floor_acc_m_s2: np.ndarray) -> np.ndarray:
    """``S_k = sum_{j>=k} a_j`` for stories k = 1..N from floors 0..N, shape (m, N)."""
    acc = np.asarray(floor_acc_m_s2, dtype=float)
    return np.cumsum(acc[:, :0:-1], axis=1)[:, ::-1]


def restore_low_band(
    drift_m: np.ndarray,
    drift_vel_m_s: np.ndarray,
    floor_acc_m_s2: np.ndarray,
    fs: float,
    corner_hz: float,
    *,
    flow_fraction: float = FLOW_FRACTION,
    min_r2: float = MIN_R2,
    min_plastic_cut: float = MIN_PLASTIC_CUT,
    min_ductility: float = MIN_APPARENT_DUCTILITY,
    like: Restored | None = None,
) -> Restored:
    """The story drifts of step 5 with the band below ``corner_hz`` restored.

    ``drift_m`` and ``drift_vel_m_s`` (m, N): the high-passed (``corner_hz``) story
    drift and drift velocity over the shaking window, as
    :func:`pipeline.integrate.integrate_zupt` gives them (differenced over floors);
    ``floor_acc_m_s2`` (m, N+1): the floors' absolute accelerations over the same
    window, unfiltered. A story with NaN in any of its inputs (a floor above it
    unknown) is returned as given.

    With ``like`` (the estimate's own restoration) every story makes the same
    choices as there, restored or not, with or without plastic terms, instead of
    testing its fit again: the 90 % band's resamples then measure how the data move
    the estimate, not how often a resample crosses a threshold.
    """
    d_hp = np.asarray(drift_m, dtype=float)
    v_hp = np.asarray(drift_vel_m_s, dtype=float)
    force = story_force_sums(floor_acc_m_s2)
    if d_hp.shape != force.shape or v_hp.shape != force.shape:
        raise ValueError(
            f"drift {d_hp.shape}, velocity {v_hp.shape} and floors {force.shape} do not match"
        )
    n_stories = force.shape[1]
    out = d_hp.copy()
    applied = np.zeros(n_stories, dtype=bool)
    r2 = np.full(n_stories, np.nan)
    flows = np.zeros(n_stories, dtype=int)
    ductility = np.full(n_stories, np.nan)
    for k in range(n_stories):
        s, v, d = force[:, k], v_hp[:, k], d_hp[:, k]
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(v)) and np.all(np.isfinite(d))):
            continue
        if like is not None and not like.applied[k]:
            continue
        push = -_smoothed(s, fs, corner_hz)  # the restoring force: along the drift
        may_flow = like is None or like.flow_intervals[k] > 0
        ramps = _plastic_ramps(push, v, fs, flow_fraction) if may_flow else np.zeros((d.size, 0))
        filtered = _highpass_like_step5(np.column_stack([s[:, None], ramps]), fs, corner_hz)
        elastic = np.column_stack([filtered[:, 0], v])
        coef, r2[k] = _fit(elastic, d)
        if like is None:
            ductility[k] = _apparent_ductility(d, push, elastic)
        if ramps.shape[1]:
            coef_p, r2_p = _fit(np.column_stack([elastic, filtered[:, 1:]]), d, ramps.shape[1])
            # it flowed if its drift outgrew its force and the plastic terms explain a
            # real share of what the elastic fit leaves
            flowed = like is not None or (
                ductility[k] >= min_ductility
                and 1.0 - r2_p <= (1.0 - min_plastic_cut) * (1.0 - r2[k])
            )
            if flowed:
                coef, r2[k] = coef_p, r2_p
                flows[k] = ramps.shape[1]
        if not (coef[0] < 0 and (like is not None or r2[k] >= min_r2)):
            continue
        model = coef[0] * s + (ramps @ coef[2:] if flows[k] else 0.0)
        out[:, k] = d + (model - _highpass_like_step5(model[:, None], fs, corner_hz)[:, 0])
        applied[k] = True
    return Restored(
        drift_m=out, applied=applied, r2=r2, flow_intervals=flows, apparent_ductility=ductility
    )


def _smoothed(s: np.ndarray, fs: float, corner_hz: float) -> np.ndarray:
    """The force low-passed at ``FORCE_SMOOTHING_CORNERS`` corners, for judging flow.

    A story flows for a good part of a cycle, while the floors' accelerations carry
    short spikes (impacts, a sliding phone's bridge) that would otherwise set the
    peak every threshold is drawn from (2 Hz at the 4-story buildings' 0.5 Hz).
    """
    top = min(FORCE_SMOOTHING_CORNERS * corner_hz, 0.4 * fs)
    return signal.sosfiltfilt(butter_sos(2, top, fs=fs), s)


def _apparent_ductility(d: np.ndarray, push: np.ndarray, elastic: np.ndarray) -> float:
    """Peak drift over the drift the peak force would give an elastic story.

    The flexibility is fitted where the force stays under half its peak, where every
    story is elastic. An elastic story comes out near 1, one that yielded (its drift
    grew while its force levelled off) above, though its high-passed peak has lost
    some of that growth (values on bench scenarios: docs/design-notes.md).
    """
    small = np.abs(push) <= 0.5 * np.abs(push).max()
    if small.sum() <= elastic.shape[1]:
        return np.nan
    flexibility = _fit(elastic[small], d[small])[0][0]
    elastic_peak = np.abs(flexibility) * np.abs(push).max()
    return float(np.abs(d).max() / elastic_peak) if elastic_peak > 0 else np.nan


def _fit(design: np.ndarray, y: np.ndarray, n_plastic: int = 0) -> tuple[np.ndarray, float]:
    """Least-squares coefficients and the share of ``y``'s variance they explain.

    The last ``n_plastic`` coefficients, each the share of an interval's drift that
    was plastic, are held to [0, ``PLASTIC_SHARE_MAX``]: flow adds drift the way the
    story moves (bounded least squares; unbounded, a resample's noise can swing a
    few of them far out, and the band with them).
    """
    if n_plastic:
        free = np.full(design.shape[1] - n_plastic, np.inf)
        lower = np.r_[-free, np.zeros(n_plastic)]
        upper = np.r_[free, np.full(n_plastic, PLASTIC_SHARE_MAX)]
        coef = optimize.lsq_linear(design, y, bounds=(lower, upper), method="bvls").x
    else:
        coef, *_ = np.linalg.lstsq(design, y, rcond=None)
    total = float(np.sum((y - y.mean()) ** 2))
    resid = float(np.sum((y - design @ coef) ** 2))
    return coef, (1.0 - resid / total if total > 0 else np.nan)


def _plastic_ramps(push: np.ndarray, v: np.ndarray, fs: float, flow_fraction: float) -> np.ndarray:
    """One column per flow interval: the drift accumulated inside it, constant after."""
    top, bottom = push.max(), push.min()
    loading_up = (push >= flow_fraction * top) & (v > 0)
    loading_down = (push <= flow_fraction * bottom) & (v < 0)
    flowing = loading_up | loading_down
    cols = []
    for start, end in runs(flowing):
        inside = np.zeros(push.size)
        inside[start:end] = v[start:end]
        cols.append(np.cumsum(inside) / fs)
    return np.column_stack(cols) if cols else np.zeros((push.size, 0))


def _highpass_like_step5(x: np.ndarray, fs: float, corner_hz: float) -> np.ndarray:
    """The zero-padded, zero-phase high-pass :func:`integrate.integrate_zupt` applies."""
    pad = round(1.5 * integrate.HIGHPASS_ORDER / corner_hz * fs)
    padded = np.pad(x, [(pad, pad), (0, 0)])
    return integrate.highpass_zero_phase(padded, fs, corner_hz)[pad : pad + x.shape[0]]
