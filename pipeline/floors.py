"""From the phones' columns on the building grid to one record per floor (seed Ch. 5 step 4).

The floor consensus drops samples where a phone disagrees with its floor mates
(:mod:`pipeline.consensus`), the Kalman filter fuses the rest (:mod:`pipeline.fusion`),
the bridge carries each floor through the runs where all its phones slide
(:mod:`pipeline.bridge`), and the shaking window is found on the fused floors. The
coverage rule then says which floors are measured well enough to integrate.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from pipeline import bridge, consensus, drift, fusion, integrate
from pipeline.config import ChainConfig, DriftSettings


class NoShaking(Exception):
    """The fused records hold no shaking window."""


@dataclass(frozen=True)
class Columns:
    """The live phones on the building grid, one column each.

    ``t0_s``: the grid's start, s after the building epoch; ``acc_m_s2`` (n, k) NaN where
    missing; ``usable`` (n, k) valid, sticking and not outvoted; ``sliding`` (n, k) the
    widened slip masks; ``floors`` (k,); ``noise_var`` (k,) (m/s^2)^2; ``offset_sd_s`` (k,)
    the clocks' sd; ``outvoted`` (n, k) where the floor consensus dropped a sample;
    ``from_trigger`` (k,) the phones whose records start shaking (uploads around their own
    trigger, CONTRACT §7: their stillness came from a noise window).
    """

    t0_s: float
    fs: float
    acc_m_s2: np.ndarray
    usable: np.ndarray
    sliding: np.ndarray
    floors: np.ndarray
    noise_var: np.ndarray
    offset_sd_s: np.ndarray
    outvoted: np.ndarray
    from_trigger: np.ndarray

    def quiet_edges(self, n_floors: int) -> np.ndarray:
        """(n_floors,) floors whose every phone uploads around its own trigger: before its
        first sample and after its last the floor moved less than the phones trigger on,
        so those edges count as quiet (:func:`quiet_outside`), not as missing."""
        return np.array(
            [np.any(self.floors == f) and np.all(self.from_trigger[self.floors == f])
             for f in range(n_floors)]
        )  # fmt: skip

    def has_phones(self, n_floors: int) -> np.ndarray:
        """(n_floors,) True for floors with at least one live phone."""
        return np.array([np.any(self.floors == f) for f in range(n_floors)])


@dataclass(frozen=True)
class FloorRecords:
    """The fused floors (:class:`fusion.FusedFloors`), their bridged accelerations
    ``acc_m_s2`` (n, n_floors) and each floor's :class:`bridge.BridgeReport`."""

    fused: fusion.FusedFloors
    acc_m_s2: np.ndarray
    bridges: dict[int, bridge.BridgeReport]


def floor_consensus(
    acc: np.ndarray, usable: np.ndarray, floors: np.ndarray, noise_var: np.ndarray, fs: float,
    cfg: ChainConfig,
) -> np.ndarray:  # fmt: skip
    """(n, k) True where a phone disagrees with its floor mates (:func:`consensus.disagreeing`)."""
    bad = np.zeros(usable.shape, dtype=bool)
    for f in np.unique(floors):
        on = np.flatnonzero(floors == f)
        bad[:, on] = consensus.disagreeing(
            acc[:, on], usable[:, on], np.sqrt(noise_var[on]), fs, cfg.consensus
        )
    return bad


def quiet_outside(acc: np.ndarray, observed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One floor's record (n,) with the samples before its first observed one and after
    its last set to 0 m/s^2 and counted observed (a quiet edge, :meth:`Columns.quiet_edges`)."""
    seen = np.flatnonzero(observed)
    if seen.size == 0:
        return acc, observed
    acc, observed = acc.copy(), observed.copy()
    for edge in (slice(0, seen[0]), slice(seen[-1] + 1, None)):
        acc[edge], observed[edge] = 0.0, True
    return acc, observed


def fuse_and_bridge(
    columns: Columns, n_floors: int, heights_m: np.ndarray, cfg: ChainConfig
) -> FloorRecords:
    """Step 4 and the bridge: every floor's fused record, bridged through its slip runs,
    shaped there by its neighbours' motion (:func:`bridge.height_base`)."""
    return fuse_and_bridge_axes((columns,), n_floors, heights_m, cfg)[0]


def fuse_and_bridge_axes(
    axes: tuple[Columns, ...], n_floors: int, heights_m: np.ndarray, cfg: ChainConfig
) -> tuple[FloorRecords, ...]:
    """:func:`fuse_and_bridge` along each building axis (``axes``: the phones' columns along
    each, masks alike). The axes are fused in one filter, each floor and axis its own state:
    the states do not interact (:mod:`pipeline.fusion`), so this is each axis's fusion."""
    fused = fusion.fuse_floors(
        np.hstack([c.acc_m_s2 for c in axes]),
        np.hstack([c.usable for c in axes]),
        np.concatenate([c.floors + a * n_floors for a, c in enumerate(axes)]),
        np.concatenate([c.noise_var for c in axes]),
        n_floors * len(axes),
        process_noise_m2_s4=cfg.fuse.process_noise_m2_s4,
    )
    out = []
    for a, columns in enumerate(axes):
        cols = slice(a * n_floors, (a + 1) * n_floors)
        along = replace(
            fused,
            acc_m_s2=fused.acc_m_s2[:, cols],
            var_m2_s4=fused.var_m2_s4[:, cols],
            observed=fused.observed[:, cols],
        )
        out.append(_bridged(columns, along, n_floors, heights_m, cfg))
    return tuple(out)


def _bridged(
    columns: Columns,
    fused: fusion.FusedFloors,
    n_floors: int,
    heights_m: np.ndarray,
    cfg: ChainConfig,
) -> FloorRecords:
    """The fused floors with quiet edges kept quiet, bridged through their slip runs."""
    quiet = columns.quiet_edges(n_floors)
    if quiet.any():
        acc, observed = np.array(fused.acc_m_s2), np.array(fused.observed)
        for f in np.flatnonzero(quiet):
            acc[:, f], observed[:, f] = quiet_outside(acc[:, f], observed[:, f])
        fused = replace(fused, acc_m_s2=acc, observed=observed)
    out = np.array(fused.acc_m_s2)
    reports = {}
    elevation = drift.floor_elevations_m(heights_m)
    for f in range(n_floors):
        on = columns.floors == f
        if not on.any():
            continue
        base = bridge.height_base(fused.acc_m_s2, fused.observed, elevation, f)
        out[:, f], reports[f] = bridge.bridge_floor(
            fused.acc_m_s2[:, f],
            fused.observed[:, f],
            columns.acc_m_s2[:, on],
            columns.usable[:, on],
            columns.fs,
            max_bridge_s=cfg.bridge.max_bridge_s,
            base_m_s2=base,
        )
    return FloorRecords(fused, out, reports)


def shaking_window(
    columns: Columns, records: FloorRecords, n_floors: int
) -> integrate.ShakingWindow:
    """The shaking window of the observed fused floors; :class:`NoShaking` when none."""
    has_phones = columns.has_phones(n_floors)
    noise_sigma = float(np.sqrt(np.median(columns.noise_var)))
    try:
        return integrate.shaking_window(
            np.where(records.fused.observed[:, has_phones], records.acc_m_s2[:, has_phones], 0.0),
            columns.fs,
            noise_sigma_m_s2=noise_sigma,
        )
    except ValueError as exc:
        raise NoShaking(str(exc)) from exc


def still_records(floor_acc: np.ndarray, window: integrate.ShakingWindow) -> np.ndarray:
    """The floors' records in the stillness before the shaking window (its pad left out):
    what the noise models of steps 5-6 are measured on (at least 2 samples)."""
    fs = window.fs
    return floor_acc[: max(2, window.start - round(integrate.WINDOW_PAD_S[0] * fs))]


def fused_stillness(still_x: list[np.ndarray], columns: Columns, n_floors: int) -> np.ndarray:
    """(m, n_floors) the floors' stillness fused from their phones' own still samples
    (``still_x``, one (m_i,) record of each column's phone, less its mean, through step 1),
    for a building whose records start shaking (uploads from the phones' triggers): each
    floor the inverse-variance mean of its phones (seed Eq. 5-7) over the shortest
    record's length; floors without phones are zeros."""
    m = min(x.size for x in still_x)
    out = np.zeros((m, n_floors))
    for f in range(n_floors):
        on = np.flatnonzero(columns.floors == f)
        if on.size:
            w = 1.0 / columns.noise_var[on]
            stacked = np.column_stack([np.nan_to_num(still_x[j][:m]) for j in on])
            out[:, f] = stacked @ w / w.sum()
    return out


def unbridged_in_window(report: bridge.BridgeReport, window: integrate.ShakingWindow) -> float:
    """Seconds of the shaking window the bridge had to fill without a velocity constraint."""
    total = 0
    for start, end in report.unbridged:
        total += max(0, min(end, window.end) - max(start, window.start))
    return total / window.fs


def covered(observed_fraction: float, unbridged_s: float, settings: DriftSettings) -> bool:
    """A floor is measured if enough of the window was observed and the rest bridged."""
    return (
        observed_fraction >= settings.min_observed_fraction
        and unbridged_s <= settings.max_unbridged_s
    )


def floor_coverage(
    records: FloorRecords,
    has_phones: np.ndarray,
    window: integrate.ShakingWindow,
    settings: DriftSettings,
) -> tuple[list[dict], np.ndarray]:
    """Per floor, whether it is measured well enough to integrate and why not: the
    floors' provenance entries and the (n_floors,) mask of measured floors."""
    info, measured = [], np.zeros(has_phones.size, dtype=bool)
    w = slice(window.start, window.end)
    for f in range(has_phones.size):
        entry: dict = {"floor": f}
        if not has_phones[f]:
            entry["status"] = "no phones"
        else:
            observed = float(records.fused.observed[w, f].mean())
            rep = records.bridges[f]
            unbridged = unbridged_in_window(rep, window)
            entry.update(
                {
                    "observed_fraction": round(observed, 4),
                    **rep.as_dict(),
                    "unbridged_s_in_window": round(unbridged, 3),
                }
            )
            ok = covered(observed, unbridged, settings)
            measured[f] = ok
            if ok:
                entry["status"] = "measured"
            elif observed < settings.min_observed_fraction:
                entry["status"] = "too few sticking samples"
            else:
                entry["status"] = "gaps too long to bridge"
        info.append(entry)
    return info, measured


def coverage(
    records: tuple[FloorRecords, ...],
    has_phones: np.ndarray,
    window: integrate.ShakingWindow,
    settings: DriftSettings,
) -> tuple[list[dict], np.ndarray]:
    """:func:`floor_coverage` along every building axis (``records`` one per axis): a floor
    is measured when it is along each. The entries are the x axis's, with the status of
    the axis that failed where another did."""
    found = [floor_coverage(r, has_phones, window, settings) for r in records]
    info, measured = found[0]
    for other_info, other in found[1:]:
        for f in np.flatnonzero(measured & ~other):
            info[f]["status"] = f"{other_info[f]['status']} (along y)"
        measured = measured & other
    return info, measured
