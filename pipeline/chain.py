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
from pipeline.displacement import Integration, floor_displacements, highpass_corner
from pipeline.floors import (
    Columns,
    FloorRecords,
    NoShaking,
    floor_consensus,
    floor_coverage,
    fuse_and_bridge,
    fused_stillness,
    shaking_window,
    still_records,
)
from pipeline.height_filter import HeightFilter, fit_for_floors
from pipeline.integrate import ShakingWindow
from pipeline.preprocess import PhoneRejected, already_denoised, denoise_phone, own_grid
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


@dataclass(frozen=True)
class Stage:
    """The live phones aligned on the building grid: their columns (``members``: the index
    in the building's phones of each column), the floor records and the shaking window."""

    members: tuple[int, ...]
    columns: Columns
    records: FloorRecords
    window: ShakingWindow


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
    try:
        phones, stage = _align_until_stable(phones, building, cfg, clock)
        with clock("sync"):
            retimed = modal_retime(
                stage.columns, stage.records, stage.window, building.n_floors, cfg
            )
        phones = _apply_modal_delays(phones, retimed.delays_s)
        if retimed.applied:
            phones, stage = _align(phones, building, cfg, clock, resync=False)
    except NoShaking:
        rejected = provenance.rejections(phones, unreadable)
        return provenance.unknown_result(meta, config_doc, rejected, "no shaking found")
    phones, stage = _refuse_unusable(phones, stage, building, cfg, clock)

    window, records, fs = stage.window, stage.records, building.fs
    floor_info, measured = floor_coverage(
        records, stage.columns.has_phones(building.n_floors), window, cfg.drift
    )
    with clock("integrate"):
        still = still_records(records.acc_m_s2, window)
        if still.shape[0] < (cfg.pre_event.end_s - cfg.pre_event.start_s) * fs:
            # the records start shaking (uploads from the phones' triggers): noise windows
            still = fused_stillness(
                [_still_x(phones[i]) for i in stage.members], stage.columns, building.n_floors
            )
        corner = None
        if measured.any():
            corner = highpass_corner(
                records.acc_m_s2[:, measured], still[:, measured], window, fs, cfg.integrate
            )
        plan = Integration(fs, window, building.heights_m, corner, cfg.drift, still)
        plan = replace(plan, height=_height_filter(records.acc_m_s2, measured, plan))
        filled, restored = floor_displacements(records.acc_m_s2, measured, plan, floor_info)
    with clock("drift"):
        idr = drift.story_drift_ratios(filled.disp_m, building.heights_m)
        peak = drift.peak_abs(idr)
        band_plan = replace(plan, like=restored)
        shares = np.array([phones[i].outvoted_share for i in stage.members])
        band = bootstrap_band(stage.columns, shares, measured, band_plan, cfg)
        band = widen_for_corner(band, peak, records.acc_m_s2, measured, band_plan, cfg)
        peak = peak - noise_peak_bias(idr, measured, plan)
        band = with_model_error(band, peak, cfg.drift)
        band = with_restoration_error(band, peak, restored, limits["yellow"], cfg.drift)
        stories = provenance.stories(peak, band, drift.story_sources(filled.floor_source))
        contested = contested_floors(
            ((p.floor, p.outvoted_share) for p in phones),
            min_phones=cfg.tag.contested_min_phones,
            fraction=cfg.tag.contested_fraction,
        )
        posted = placard(stories, meta.structure_type, cfg.tag.limits, contested)

    grid_start = building.epoch_s + stage.columns.t0_s
    t_start, t_end = grid_start + window.start / fs, grid_start + window.end / fs
    rejected = provenance.rejections(phones, unreadable)
    result = {
        "building_id": meta.building_id,
        "event": {"start": iso_utc(t_start), "end": iso_utc(t_end)},
        "tag": posted.tag,
        "max_peak_idr": posted.max_peak_idr,
        "stories": stories,
        "floors": provenance.floors(phones, rejected, filled.disp_m, building.n_floors),
        "provenance": {
            "config": config_doc,
            "tag_reason": posted.reason,
            "window": {
                "start": iso_utc(t_start),
                "end": iso_utc(t_end),
                "duration_s": round(window.duration_s, 3),
            },
            "modal_sync": retimed.info,
            "highpass_corner_hz": None if corner is None else round(corner, 4),
            "height_filter": None if plan.height is None else plan.height.provenance(),
            "low_band_restored": provenance.restoration(restored),
            "phones": [provenance.phone(p) for p in phones],
            "unreadable": [{"stem": s, "reason": r} for s, r in reading.failures],
            "floors": floor_info,
            "timings_s": clock.totals(),
        },
    }
    if keep_records:
        has_phones = stage.columns.has_phones(building.n_floors)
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
    return result


# ----------------------------------------------------------------------------- steps


def _stamps(p: PhoneState, building: Building, cfg: ChainConfig) -> PhoneState:
    """Stamps, the phone's own grid and its noise (:func:`pipeline.preprocess.own_grid`)."""
    try:
        grid = own_grid(p.recording, fs_hz=building.fs, epoch_s=building.epoch_s, cfg=cfg)
    except PhoneRejected as exc:
        return replace(p, reject_reason=str(exc))
    return replace(p, grid=grid)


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


def _align_until_stable(
    phones: list[PhoneState], building: Building, cfg: ChainConfig, clock: provenance.StepClock
) -> tuple[list[PhoneState], Stage]:
    """Steps 2 and 4 until no phone is outvoted by its floor mates through much of the
    shaking (:func:`_outvoted`): each round sends the dissenters away, their clocks' pull
    on the sync included, and aligns the rest again."""
    phones, stage = _align(phones, building, cfg, clock, resync=True)
    while outvoted := _outvoted(phones, stage, cfg):
        phones = list(phones)
        for i in outvoted:
            phones[i] = replace(
                phones[i],
                reject_reason=f"outvoted by its floor mates on {phones[i].outvoted_share:.0%} "
                "of the shaking: not measuring the floor (sliding unnoticed, or not a phone "
                "on it)",
            )
        phones, stage = _align(phones, building, cfg, clock, resync=True)
    return phones, stage


def _align(
    phones: list[PhoneState],
    building: Building,
    cfg: ChainConfig,
    clock: provenance.StepClock,
    *,
    resync: bool,
) -> tuple[list[PhoneState], Stage]:
    """The live phones on one grid: clock offsets (step 2, when ``resync``; else the current
    ones), the floor consensus, fusion and bridge (step 4) and the shaking window; each
    phone's outvoted shares noted. :class:`NoShaking` when there is none."""
    members = tuple(i for i, p in enumerate(phones) if p.live)
    live = [phones[i] for i in members]
    floors = [p.floor for p in live]
    fs = building.fs
    with clock("sync"):
        if resync:
            masks = [p.slip.mask for p in live]
            clocks = synchronise([p.prepared for p in live], floors, masks, fs, cfg)
            live = [replace(p, clock=c) for p, c in zip(live, reanchor_floors(floors, clocks, cfg),
                                                       strict=True)]  # fmt: skip
        t0, n = building_grid([(p.prepared, p.clock) for p in live], fs)
        cols = [to_building_grid(p.prepared, p.clock, p.slip.mask, t0, n, fs, cfg) for p in live]
    acc = np.column_stack([c.acc_m_s2 for c in cols])
    sliding = np.column_stack([c.sliding for c in cols])
    usable = np.column_stack([c.valid for c in cols]) & ~sliding
    floor_of = np.array(floors)
    noise_var = np.array([c.noise_var for c in cols])
    with clock("fuse"):
        bad = floor_consensus(acc, usable, floor_of, noise_var, fs, cfg)
        columns = Columns(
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
        records = fuse_and_bridge(columns, building.n_floors, building.heights_m, cfg)
    with clock("integrate"):
        window = shaking_window(columns, records, building.n_floors)
    out = list(phones)
    for j, (i, p) in enumerate(zip(members, live, strict=True)):
        out[i] = replace(
            p,
            consensus_rejected_fraction=round(float(bad[:, j].mean()), 4),
            outvoted_share=float(bad[window.start : window.end, j].mean()),
        )
    return out, Stage(members, columns, records, window)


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
    usable_w = stage.columns.usable[w]
    out, dropped = list(phones), []
    for j, i in enumerate(stage.members):
        frac = float(usable_w[:, j].mean())
        out[i] = replace(out[i], usable_fraction_in_window=round(frac, 4))
        if frac < cfg.drift.min_usable_fraction:
            sliding = stage.columns.sliding[w, j].mean() > 0.5
            reason = "sliding" if sliding else "no usable data during the shaking"
            out[i] = replace(out[i], reject_reason=reason)
            dropped.append(j)
    if not dropped:
        return out, stage
    # a rejected phone must not feed the floor at all: fuse and bridge again without it
    usable = stage.columns.usable.copy()
    usable[:, dropped] = False
    columns = replace(stage.columns, usable=usable)
    with clock("fuse"):
        records = fuse_and_bridge(columns, building.n_floors, building.heights_m, cfg)
    return out, replace(stage, columns=columns, records=records)


def _still_x(p: PhoneState) -> np.ndarray:
    """The phone's still x samples through step 1, less their mean (m/s^2)."""
    return p.prepared.still_denoised_m_s2[:, 0] - p.prepared.grid.pre_mean_m_s2[0]


def _height_filter(
    floor_acc: np.ndarray, measured: np.ndarray, plan: Integration
) -> HeightFilter | None:
    """Step 6a where ``drift.height_filter`` is on and there is a corner
    (:func:`pipeline.height_filter.fit_for_floors`)."""
    if plan.corner_hz is None or not plan.settings.height_filter:
        return None
    return fit_for_floors(
        floor_acc,
        plan.still_acc_m_s2,
        measured,
        plan.window,
        plan.fs,
        plan.corner_hz,
        seed=plan.settings.band_seed,
    )
