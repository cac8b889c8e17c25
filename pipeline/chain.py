"""The assessment chain: a building's phone recordings in, story drifts and a tag out.

The six steps of seed Ch. 5 (Fig. 5-1), made robust for real phones in real buildings,
run in this order (:data:`pipeline.config.STEPS` holds their settings):

``stamps``    clean each phone's stamps, resample it on its own clock at the grid rate,
              measure its pre-event noise (:mod:`pipeline.preprocess`);
``denoise``   step 1, MODWPT shrinkage of x and y with the phone's own noise;
``slip``      step 3, every phone's slip mask (the shipped LSTM of seed §4.3.7 by default,
              :mod:`pipeline.slip`); it needs no common clock, so it runs before the sync,
              which then ignores sliding samples;
``sync``      step 2, each phone's clock offset to one building time base, and floors
              re-anchored on their own clocks (:mod:`pipeline.timebase.clocks`);
``consensus`` samples where a phone disagrees with its floor mates dropped, then
``fuse``      step 4, Kalman fusion of each floor's sticking phones, bridged through the
              runs where they all slide (:mod:`pipeline.floors`). Phones their floor mates
              outvote through much of the shaking leave, and the phones are aligned again
              until the set is stable;
``retime``    step 4b, each floor moved onto the ground floor's time base through an
              input-output modal model (:mod:`pipeline.timebase.retime`), fused again;
``integrate`` step 5, ZUPT double integration over the shaking window;
``drift``     step 6, the spline over height for floors without data, story drifts and the
              90 % band (:mod:`pipeline.displacement`, :mod:`pipeline.uncertainty`);
``tag``       the placard (:func:`pipeline.tagging.placard`).

One bad phone never stops a building: it is rejected with a reason and the chain goes
on. The effective config and every step's record travel in the result's ``provenance``
(:mod:`pipeline.provenance`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from pipeline import consensus, drift, io, provenance, slip
from pipeline.config import ChainConfig, chain_config
from pipeline.displacement import (
    Integration,
    first_mode,
    floor_displacements,
    integration_plan,
)
from pipeline.floors import (
    Columns,
    FloorRecords,
    NoShaking,
    coverage,
    floor_consensus,
    fuse_and_bridge_axes,
    shaking_window,
)
from pipeline.integrate import ShakingWindow
from pipeline.orient import Alignment, level_grid, orient_phones, turned
from pipeline.preprocess import (
    PhoneRejected,
    PreparedPhone,
    already_denoised,
    denoise_phone,
    own_grid,
)
from pipeline.state import PhoneState
from pipeline.tagging import contested_floors, drift_limits, placard
from pipeline.timebase.clocks import reanchor_floors, synchronise
from pipeline.timebase.grid import building_grid, to_building_grid
from pipeline.timebase.retime import modal_retime
from pipeline.times import iso_utc
from pipeline.uncertainty import (
    bootstrap_band,
    noise_peak_bias,
    widen_for_corner,
    with_model_error,
    with_restoration_error,
)


@dataclass(frozen=True)
class Building:
    """What every step knows of the building: ``heights_m`` (stories,), the grid rate."""

    heights_m: np.ndarray
    fs: float
    epoch_s: float
    """Whole UNIX second at or before the earliest stamp; times in the chain are after it."""

    @property
    def n_floors(self) -> int:
        return self.heights_m.size + 1


class NoPhones(Exception):
    """No phone is left live (every one rejected, ``phones`` says why)."""

    def __init__(self, phones: list[PhoneState]):
        super().__init__("no usable phones")
        self.phones = phones


@dataclass(frozen=True)
class Stage:
    """The live phones aligned on the building grid, along each building axis the chain
    uses (x, then y): their columns (``members``: the index in the building's phones of
    each column; the masks are the same on every axis), the floor records, and the
    shaking window (the span of every axis's)."""

    members: tuple[int, ...]
    columns: tuple[Columns, ...]
    records: tuple[FloorRecords, ...]
    window: ShakingWindow

    @property
    def lead(self) -> int:
        """The axis the building shook most along (the fused floors' energy in the window)."""
        w = slice(self.window.start, self.window.end)
        energy = [float(np.nansum(r.acc_m_s2[w] ** 2)) for r in self.records]
        return int(np.argmax(energy))


def assess_folder(folder: str | Path, config: dict | ChainConfig | None = None) -> dict:
    """Read a contract folder and assess it (see :func:`assess`)."""
    return assess(io.read_folder(folder), config)


def assess(
    reading: io.FolderReading,
    config: dict | ChainConfig | None = None,
    *,
    keep_records: bool = False,
) -> dict:
    """The assessment of one building (CONTRACT §3 plus ``provenance``).

    ``config``: overrides by step name (:func:`pipeline.config.chain_config`) or a built
    :class:`ChainConfig`. With ``keep_records`` the result also holds ``records``: the
    fused floor accelerations on the building's synchronised time base (``starttime_s``
    UNIX epoch s, ``fs_hz``, ``floor_acc_m_s2`` {floor: (n,) m/s^2 along the building axis,
    as steps 5-6 integrate it}, floors without phones absent) and the floor displacements
    of step 6 over the shaking window (``disp_starttime_s``, ``floor_disp_m`` {floor: (m,)
    m}, ``floor_source`` {floor: measured | interpolated | unknown}). Not JSON.
    """
    cfg = config if isinstance(config, ChainConfig) else chain_config(config)
    config_doc = cfg.as_dict()
    meta = reading.building
    limits = drift_limits(meta.structure_type, cfg.tag.limits)  # fail before the work
    unreadable = reading.rejections()
    phones = [PhoneState(recording=r, floor=r.metadata.floor) for r in reading.recordings]
    if not phones:
        return provenance.unknown_result(meta, config_doc, unreadable, "no readable recordings")
    building = Building(
        heights_m=np.asarray(meta.story_heights_m, dtype=float),
        fs=float(cfg.stamps.grid_fs_hz),
        epoch_s=math.floor(min(float(np.min(p.recording.time_s)) for p in phones)),
    )
    clock = provenance.StepClock()

    with clock("stamps"):
        phones = [_stamps(p, building, cfg) for p in phones]
    with clock("denoise"):
        phones = [_denoise(p, cfg) if p.live else p for p in phones]
    with clock("slip"):
        phones = _detect_slip(phones, cfg)
    if not any(p.live for p in phones):
        rejected = provenance.rejections(phones, unreadable)
        return provenance.unknown_result(meta, config_doc, rejected, "no usable phones")
    axes = (0,) if cfg.orient.horizontal == "x" else (0, 1)
    try:
        phones, stage, alignment = _align_until_stable(phones, building, meta, cfg, clock)
        with clock("sync"):
            lead = stage.lead
            retimed = modal_retime(
                stage.columns[lead], stage.records[lead], stage.window, building.n_floors, cfg
            )
        phones = _apply_modal_delays(phones, retimed.delays_s)
        if retimed.applied:
            phones, stage = _align(phones, building, cfg, clock, axes, resync=False)
    except NoShaking:
        rejected = provenance.rejections(phones, unreadable)
        return provenance.unknown_result(meta, config_doc, rejected, "no shaking found")
    except NoPhones as gone:
        rejected = provenance.rejections(gone.phones, unreadable)
        return provenance.unknown_result(meta, config_doc, rejected, "no usable phones")
    phones, stage = _refuse_unusable(phones, stage, building, cfg, clock)

    window, fs = stage.window, building.fs
    with clock("integrate"):
        has_phones = stage.columns[0].has_phones(building.n_floors)
        floor_info, measured = coverage(stage.records, has_phones, stage.window, cfg.drift)
        f1 = _lead_first_mode(stage, measured, building)
        plans = [_plan(phones, stage, a, measured, building, cfg, f1) for a in range(len(axes))]
        done = [
            floor_displacements(r.acc_m_s2, measured, p, floor_info if a == 0 else None)
            for a, (r, p) in enumerate(zip(stage.records, plans, strict=True))
        ]
    with clock("drift"):
        idr = [drift.story_drift_ratios(filled.disp_m, building.heights_m) for filled, _ in done]
        peak = drift.peak_length(idr)
        band_plans = [
            replace(p, like=restored) for p, (_, restored) in zip(plans, done, strict=True)
        ]
        accs = [r.acc_m_s2 for r in stage.records]
        shares = np.array([phones[i].outvoted_share for i in stage.members])
        band = bootstrap_band(stage.columns, shares, measured, band_plans, cfg)
        band = widen_for_corner(band, peak, accs, measured, band_plans, cfg)
        peak = peak - noise_peak_bias(idr, measured, plans)
        band = with_model_error(band, peak, cfg.drift)
        applied = _restored_anywhere([restored for _, restored in done])
        band = with_restoration_error(band, peak, applied, limits["yellow"], cfg.drift)
        filled = done[0][0]
        stories = provenance.stories(peak, band, drift.story_sources(filled.floor_source))
        if alignment is not None and alignment.frame == "building-axes":
            provenance.add_axes(stories, [drift.peak_abs(x) for x in idr])
        contested = contested_floors(
            ((p.floor, p.outvoted_share) for p in phones),
            min_phones=cfg.tag.contested_min_phones,
            fraction=cfg.tag.contested_fraction,
        )
        posted = placard(stories, meta.structure_type, cfg.tag.limits, contested)

    grid_start = building.epoch_s + stage.columns[0].t0_s
    t_start, t_end = grid_start + window.start / fs, grid_start + window.end / fs
    rejected = provenance.rejections(phones, unreadable)
    result = {
        "building_id": meta.building_id,
        "event": {"start": iso_utc(t_start), "end": iso_utc(t_end)},
        "tag": posted.tag,
        "max_peak_idr": posted.max_peak_idr,
        "stories": stories,
        "floors": provenance.floors(
            phones, rejected, [f.disp_m for f, _ in done], building.n_floors
        ),
        "provenance": {
            "config": config_doc,
            "tag_reason": posted.reason,
            "window": {
                "start": iso_utc(t_start),
                "end": iso_utc(t_end),
                "duration_s": round(window.duration_s, 3),
            },
            "orientation": None if alignment is None else alignment.provenance(),
            "modal_sync": retimed.info,
            **provenance.per_axis(plans, [restored for _, restored in done]),
            "phones": [provenance.phone(p) for p in phones],
            "unreadable": [{"stem": s, "reason": r} for s, r in reading.failures],
            "notes": [{"stem": s, "reason": r} for s, r in reading.notes],
            "floors": floor_info,
            "timings_s": clock.totals(),
        },
    }
    if keep_records:
        records = stage.records[0]
        has_phones = stage.columns[0].has_phones(building.n_floors)
        result["records"] = {
            "starttime_s": grid_start,
            "fs_hz": fs,
            # what steps 5-6 integrated: the fusion, bridged through slip intervals
            "floor_acc_m_s2": {
                f: records.acc_m_s2[:, f].copy() for f in range(building.n_floors) if has_phones[f]
            },
            # step 6's floor displacements over the shaking window (spline-filled floors too)
            "disp_starttime_s": t_start,
            "floor_disp_m": {f: filled.disp_m[:, f].copy() for f in range(building.n_floors)},
            "floor_source": dict(enumerate(filled.floor_source)),
        }
        if len(axes) > 1:  # the same along the building's y axis
            result["records"]["floor_acc_y_m_s2"] = {
                f: stage.records[1].acc_m_s2[:, f].copy()
                for f in range(building.n_floors)
                if has_phones[f]
            }
            result["records"]["floor_disp_y_m"] = {
                f: done[1][0].disp_m[:, f].copy() for f in range(building.n_floors)
            }
    return result


# ----------------------------------------------------------------------------- steps


def _stamps(p: PhoneState, building: Building, cfg: ChainConfig) -> PhoneState:
    """Stamps, the phone's own grid and its noise (:func:`pipeline.preprocess.own_grid`)."""
    try:
        grid = own_grid(p.recording, fs_hz=building.fs, epoch_s=building.epoch_s, cfg=cfg)
    except PhoneRejected as exc:
        return replace(p, reject_reason=str(exc))
    if cfg.orient.horizontal == "x":
        return replace(p, grid=grid)
    try:
        leveled = level_grid(grid)
    except ValueError as exc:
        return replace(p, grid=grid, reject_reason=f"cannot be leveled: {exc}")
    return replace(p, grid=leveled.grid, leveling=leveled.leveling, moved=leveled.moved)


def _denoise(p: PhoneState, cfg: ChainConfig) -> PhoneState:
    """Step 1 on the phone's own clock, and the input its slip method will read."""
    prepared = denoise_phone(p.grid, cfg)
    try:
        slip_input = slip.slip_input(
            prepared.denoised_m_s2,
            prepared.own.fs,
            pre_event=prepared.pre_event,
            denoise=already_denoised,
        )
    except ValueError as exc:
        return replace(p, prepared=prepared, reject_reason=f"slip detection failed: {exc}")
    return replace(p, prepared=prepared, slip_input=slip_input)


def _detect_slip(phones: list[PhoneState], cfg: ChainConfig) -> list[PhoneState]:
    """Step 3 for every live phone at once (the LSTM batches all phones' windows); one
    phone's failure is retried alone, so it rejects that phone only."""
    live = [i for i, p in enumerate(phones) if p.live]
    out = list(phones)
    method = cfg.slip.method
    try:
        results = slip.detect_slip_batch([phones[i].slip_input for i in live], method=method)
    except ValueError:
        results = []
        for i in live:
            try:
                results.extend(slip.detect_slip_batch([phones[i].slip_input], method=method))
            except ValueError as exc:
                out[i] = replace(out[i], reject_reason=f"slip detection failed: {exc}")
                results.append(None)
    for i, result in zip(live, results, strict=True):
        out[i] = replace(out[i], slip=result, slip_input=None)
    return out


def _orient(
    phones: list[PhoneState], building: Building, meta: io.Building, cfg: ChainConfig
) -> tuple[list[PhoneState], Alignment | None]:
    """Every live phone's heading in one building frame (:func:`pipeline.orient.orient_phones`)
    where ``orient.horizontal`` is "both"; a phone without a usable heading leaves with the
    reason (and is tried again the next round). None for the alignment along x alone."""
    if cfg.orient.horizontal == "x":
        return phones, None
    # a phone left out for its heading is placed again: its floor mates may have changed
    live = [i for i, p in enumerate(phones) if p.live or _heading_rejected(p)]
    orientations, alignment = orient_phones(
        [phones[i].prepared for i in live],
        [phones[i].leveling for i in live],
        [phones[i].device_id for i in live],
        [phones[i].floor for i in live],
        [phones[i].slip.mask for i in live],
        [phones[i].recording.metadata.heading_deg for i in live],
        meta.axes_azimuth_deg,
        building.fs,
        cfg,
    )
    out = list(phones)
    for i, o in zip(live, orientations, strict=True):
        out[i] = replace(phones[i], orientation=o, reject_reason=o.reason)
    return out, alignment


def _heading_rejected(p: PhoneState) -> bool:
    o = p.orientation
    return o is not None and o.reason is not None and p.reject_reason == o.reason


def _view(p: PhoneState, axis: int) -> PreparedPhone:
    """The phone's record through step 1 with the building ``axis`` (0: x, 1: y) as its
    column 0: turned by its heading (less a quarter turn for y)."""
    heading = 0.0 if p.orientation is None else p.orientation.heading_rad
    return turned(p.prepared, heading - axis * math.pi / 2)


def _align_until_stable(
    phones: list[PhoneState],
    building: Building,
    meta: io.Building,
    cfg: ChainConfig,
    clock: provenance.StepClock,
) -> tuple[list[PhoneState], Stage, Alignment | None]:
    """The orientation and steps 2 and 4 until no phone is outvoted by its floor mates
    through much of the shaking (:func:`_outvoted`): each round sends the dissenters away,
    their pull on the headings and the sync included, and aligns the rest again.
    :class:`NoPhones` when the orientation leaves none."""
    axes = (0,) if cfg.orient.horizontal == "x" else (0, 1)
    outvoted: list[int] = []
    while True:
        phones = list(phones)
        for i in outvoted:
            phones[i] = replace(
                phones[i],
                reject_reason=f"outvoted by its floor mates on {phones[i].outvoted_share:.0%} "
                "of the shaking: not measuring the floor (sliding unnoticed, or not a phone "
                "on it)",
            )
        with clock("orient"):
            phones, alignment = _orient(phones, building, meta, cfg)
        if not any(p.live for p in phones):
            raise NoPhones(phones)
        phones, stage = _align(phones, building, cfg, clock, axes, resync=True)
        outvoted = _outvoted(phones, stage, cfg)
        if not outvoted:
            return phones, stage, alignment


def _align(
    phones: list[PhoneState],
    building: Building,
    cfg: ChainConfig,
    clock: provenance.StepClock,
    axes: tuple[int, ...],
    *,
    resync: bool,
) -> tuple[list[PhoneState], Stage]:
    """The live phones on one grid: clock offsets (step 2, when ``resync``, along the axis
    the phones shook most along; else the current ones), then along every building axis
    in ``axes`` the floor consensus (a sample outvoted along any axis is dropped from all),
    fusion and bridge (step 4) and the shaking window; each phone's outvoted shares
    noted. :class:`NoShaking` when there is none."""
    members = tuple(i for i, p in enumerate(phones) if p.live)
    live = [phones[i] for i in members]
    floors = [p.floor for p in live]
    fs = building.fs
    views = [[_view(p, a) for p in live] for a in axes]
    with clock("sync"):
        if resync:
            masks = [p.slip.mask for p in live]
            along = views[_most_shaken(views)]
            clocks = synchronise(along, floors, masks, fs, cfg)
            live = [replace(p, clock=c) for p, c in zip(live, reanchor_floors(floors, clocks, cfg),
                                                       strict=True)]  # fmt: skip
        t0, n = building_grid([(p.prepared, p.clock) for p in live], fs)
        grids = [
            [to_building_grid(v, p.clock, p.slip.mask, t0, n, fs, cfg) for v, p in zip(view, live,
                                                                                  strict=True)]
            for view in views
        ]  # fmt: skip
    first = grids[0]
    sliding = np.column_stack([c.sliding for c in first])
    usable = np.column_stack([c.valid for c in first]) & ~sliding
    floor_of = np.array(floors)
    with clock("fuse"):
        accs = [np.column_stack([c.acc_m_s2 for c in cols]) for cols in grids]
        noise = [np.array([c.noise_var for c in cols]) for cols in grids]
        bad = np.zeros_like(usable)
        for acc, noise_var in zip(accs, noise, strict=True):
            bad |= floor_consensus(acc, usable, floor_of, noise_var, fs, cfg)
        columns = tuple(
            Columns(
                t0_s=t0,
                fs=fs,
                acc_m_s2=acc,
                usable=usable & ~bad,
                sliding=sliding,
                floors=floor_of,
                noise_var=noise_var,
                offset_sd_s=np.array([p.clock.offset_sd_s for p in live]),
                outvoted=bad,
                from_trigger=np.array([p.prepared.grid.pre_event is None for p in live]),
            )
            for acc, noise_var in zip(accs, noise, strict=True)
        )
        records = fuse_and_bridge_axes(columns, building.n_floors, building.heights_m, cfg)
    with clock("integrate"):
        window = _span(columns, records, building.n_floors)
    out = list(phones)
    for j, (i, p) in enumerate(zip(members, live, strict=True)):
        out[i] = replace(
            p,
            consensus_rejected_fraction=round(float(bad[:, j].mean()), 4),
            outvoted_share=float(bad[window.start : window.end, j].mean()),
        )
    return out, Stage(members, columns, records, window)


def _most_shaken(views: list[list[PreparedPhone]]) -> int:
    """The axis whose phones' denoised records hold the most energy (the sync's input)."""
    if len(views) == 1:
        return 0
    energy = [
        sum(float(np.nansum((v.denoised_m_s2[:, 0] - v.grid.pre_mean_m_s2[0]) ** 2)) for v in view)
        for view in views
    ]
    return int(np.argmax(energy))


def _span(
    columns: tuple[Columns, ...], records: tuple[FloorRecords, ...], n_floors: int
) -> ShakingWindow:
    """The shaking window covering every axis's (:func:`pipeline.floors.shaking_window`);
    :class:`NoShaking` when no axis has one."""
    found, why = [], None
    for c, r in zip(columns, records, strict=True):
        try:
            found.append(shaking_window(c, r, n_floors))
        except NoShaking as exc:
            why = exc
    if not found:
        raise why
    return ShakingWindow(min(w.start for w in found), max(w.end for w in found), found[0].fs)


def _outvoted(phones: list[PhoneState], stage: Stage, cfg: ChainConfig) -> list[int]:
    """The aligned phones to reject for being outvoted (:func:`consensus.dissenters`),
    as indices in ``phones``."""
    floors = [phones[i].floor for i in stage.members]
    shares = [phones[i].outvoted_share for i in stage.members]
    picked = consensus.dissenters(floors, shares, cfg.drift.max_outvoted_fraction)
    return [stage.members[j] for j in picked]


def _apply_modal_delays(phones: list[PhoneState], delays_s: dict[int, float]) -> list[PhoneState]:
    """Step 4b's floor delays added to the live phones' clock offsets."""
    out = []
    for p in phones:
        if p.live and p.floor in delays_s:
            delay = delays_s[p.floor]
            clock = replace(
                p.clock, offset_s=p.clock.offset_s + delay, modal_delay_s=round(delay, 5)
            )
            p = replace(p, clock=clock)
        out.append(p)
    return out


def _refuse_unusable(
    phones: list[PhoneState],
    stage: Stage,
    building: Building,
    cfg: ChainConfig,
    clock: provenance.StepClock,
) -> tuple[list[PhoneState], Stage]:
    """Reject the phones with under ``drift.min_usable_fraction`` of the shaking usable and
    fuse again without them (their columns stay, unusable, for the band's draws)."""
    w = slice(stage.window.start, stage.window.end)
    first = stage.columns[0]
    usable_w = first.usable[w]
    out, dropped = list(phones), []
    for j, i in enumerate(stage.members):
        frac = float(usable_w[:, j].mean())
        out[i] = replace(out[i], usable_fraction_in_window=round(frac, 4))
        if frac < cfg.drift.min_usable_fraction:
            sliding = first.sliding[w, j].mean() > 0.5
            reason = "sliding" if sliding else "no usable data during the shaking"
            out[i] = replace(out[i], reject_reason=reason)
            dropped.append(j)
    if not dropped:
        return out, stage
    # a rejected phone must not feed the floor at all: fuse and bridge again without it
    usable = first.usable.copy()
    usable[:, dropped] = False
    with clock("fuse"):
        columns = tuple(replace(c, usable=usable) for c in stage.columns)
        records = fuse_and_bridge_axes(columns, building.n_floors, building.heights_m, cfg)
    return out, replace(stage, columns=columns, records=records)


def _plan(
    phones: list[PhoneState],
    stage: Stage,
    axis: int,
    measured: np.ndarray,
    building: Building,
    cfg: ChainConfig,
    first_mode_hz: float | None,
) -> Integration:
    """How steps 5-6 integrate the floors along ``axis`` (:func:`integration_plan`)."""
    stills = [_still(_view(phones[i], axis)) for i in stage.members]
    return integration_plan(
        stage.records[axis].acc_m_s2, stills, stage.columns[axis], measured, stage.window,
        building.heights_m, cfg, first_mode_hz,
    )  # fmt: skip


def _lead_first_mode(stage: Stage, measured: np.ndarray, building: Building) -> float | None:
    """The first mode along the axis the building shook most along, which caps every
    axis's high-pass corner: an axis with no shaking above its noise shows no mode of its
    own. None along x alone (the axis finds its own) or with under 2 measured floors."""
    if len(stage.records) == 1 or measured.sum() < 2:
        return None
    acc = stage.records[stage.lead].acc_m_s2[:, measured]
    return first_mode(acc, stage.window, building.fs)


def _restored_anywhere(restored: list) -> np.ndarray | None:
    """(stories,) the stories step 5b restored along any axis; None where it restored none."""
    applied = [r.applied for r in restored if r is not None]
    return None if not applied else np.logical_or.reduce(applied)


def _still(phone: PreparedPhone) -> np.ndarray:
    """The phone's still column-0 samples through step 1, less their mean (m/s^2)."""
    return phone.still_denoised_m_s2[:, 0] - phone.grid.pre_mean_m_s2[0]
