"""The assessment chain: a building's phone recordings in, story drifts and a tag out.

The six steps of seed Ch. 5 (Fig. 5-1), made robust for real phones in real
buildings, run in this order on every building:

``stamps``    clean each phone's stamps and resample it on its own clock at
              the grid rate (gaps longer than two of its own periods, or two
              grid periods for a phone faster than the grid, stay missing);
``denoise``   MODWPT shrinkage of x and y with the phone's pre-event noise (step 1);
``slip``      per-phone slip mask (step 3): the shipped LSTM of seed §4.3.7
              (:mod:`pipeline.sliplearn.lstm`) by default, all phones in one batch;
              it needs no common clock, so it runs before the synchronisation,
              which then ignores sliding samples;
``sync``      clock offset of every phone to one building time base (step 2);
``consensus`` drop samples where a phone disagrees with its floor mates
              (:mod:`pipeline.consensus`: slips the detector missed);
``fuse``      Kalman fusion of the sticking phones of each floor (step 4);
``bridge``    the floor's motion through intervals where all its phones slide
              (:mod:`pipeline.bridge`);
``retime``    step 4b: each floor's time base moved onto the ground floor's by an
              input-output modal model of the building (:mod:`pipeline.modal_sync`,
              :func:`_modal_retime`), then fused and bridged again;
``integrate`` shaking window, ZUPT double integration (step 5);
``drift``     coverage, spline over height for floors without usable data,
              story drift, a bootstrap 90 % band (step 6);
``tag``       placard from the limits table, ``unknown`` when the data cannot
              support a definite tag.

The chain is data: :data:`DEFAULT_CONFIG` is a versioned mapping of step
name to parameters, overrides are merged into it, and the effective config
travels with the result. Every step records what it did in the result's
``provenance``. One bad phone never stops a building: it is rejected with a
reason and the chain goes on.
"""

from __future__ import annotations

import contextlib
import copy
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy import stats
from scipy.ndimage import binary_dilation

from pipeline import (
    bridge,
    consensus,
    drift,
    fusion,
    integrate,
    io,
    modal_sync,
    resample,
    shear,
    slip,
    sync,
)
from pipeline.denoise import denoise_modwpt
from pipeline.height_filter import MIN_FLOORS, HeightFilter, fit_height_filter
from pipeline.tagging import DEFAULT_DRIFT_LIMITS, TAGS, drift_limits, tag_for_drift
from pipeline.times import iso_utc

CONFIG_VERSION = 9
"""2: step 3 uses the shipped LSTM (seed §4.3.7) instead of the KCOF method. 3: the
floor consensus weighs phones equally and drops windows of persistent disagreement
(:mod:`pipeline.consensus`); floor-to-floor lags are screened and calibrated against
the phones' own clocks (:func:`pipeline.sync.estimate_clock_offsets`); the band's
bootstrap draws only phones the consensus kept; a non-green placard resting on a floor
where a phone was outvoted through much of the shaking is ``unknown`` (``tag``). 4: step 5b
restores the band under the high-pass from the story shear (:mod:`pipeline.shear`), the
band's bootstrap drops a floor a draw leaves short of the coverage rule, and the band adds a
calibrated model error (``drift.model_error_fraction``). 5: a phone outvoted through much
of the shaking is rejected while two floor mates agree (``drift.max_outvoted_fraction``), a
floor is contested only by two or more outvoted phones, a building with unknown stories is
red when a known story's band reaches red, the softer corner widens a band only where
its rise beats the phones' noise (``_widen_for_corner``), and the point estimate is less
the lift that noise gives a peak (``drift.noise_bias_correction``). 6: step 6a, the filter
over height (``drift.height_filter``, :mod:`pipeline.height_filter`), off by default. 7: a
floor is re-anchored on its phones' own clocks when they make another time base 20 times
likelier than the sync's (:func:`_reanchor_floors`), not only when they all agree. 8: in a
building shaken past the yellow limit, the bands of restored stories carry step 5b's own
measured error (``drift.restore_error_quantiles``, :func:`_with_restoration_error`). 9: step
4b moves each floor's time base onto the ground floor's through an input-output modal model
of the building (``sync.modal``, :mod:`pipeline.modal_sync`, :func:`_modal_retime`)."""

DEFAULT_CONFIG: dict = {
    "version": CONFIG_VERSION,
    "stamps": {"grid_fs_hz": 200.0, "max_gap_periods": 2.0},
    "pre_event": {"start_s": 0.5, "end_s": 9.5},
    "denoise": {"method": "modwpt", "wavelet": "db4", "level": 4},
    "slip": {"method": "lstm", "fusion_dilation_s": 0.015},
    "sync": {
        "max_offset_s": 2.0,
        "floor_band_top_hz": 1.5,
        "ntp_sd_s": 0.02,
        # step 4b (_modal_retime): floors retimed on the ground floor by the modal model
        "modal": True,
        "modal_min_explained": 0.93,
        "modal_min_observed_fraction": 0.95,
        "modal_max_sd_s": 0.01,
    },
    "consensus": {
        "k_sigma": consensus.K_SIGMA,
        "relative": consensus.RELATIVE,
        "floor_m_s2": consensus.FLOOR_M_S2,
        "dilation_s": consensus.DILATION_S,
        "weight_cap_quantile": consensus.WEIGHT_CAP_QUANTILE,
        "window_s": consensus.WINDOW_S,
        "window_fraction": consensus.WINDOW_FRACTION,
    },
    "fuse": {"process_noise_m2_s4": fusion.DEFAULT_PROCESS_NOISE_M2_S4},
    "bridge": {"max_bridge_s": bridge.MAX_BRIDGE_S},
    "integrate": {
        "highpass": "snr",
        # a zero-phase 4th-order Butterworth at f1/2 passes f1 at 0.996
        "corner_cap_f1_fraction": 0.5,
        "band_corner_fraction": 0.35,
    },
    "drift": {
        "min_observed_fraction": 0.5,
        "max_unbridged_s": 0.1,
        "min_usable_fraction": 0.1,
        # a phone its floor mates outvoted on more of the shaking than this is rejected
        # when at least two floor mates within it remain (_outvoted); the band's
        # bootstrap leaves it out too
        "max_outvoted_fraction": 0.25,
        "band_level": 0.9,
        "band_replicates": 40,
        "band_seed": 0,
        # relative sd of the error the bootstrap cannot see (_with_model_error)
        "model_error_fraction": 0.10,
        # the point estimate less the lift the phones' noise gives a peak (_noise_peak_bias)
        "noise_bias_correction": True,
        # step 6a, off: the filter over height (pipeline/height_filter.py) lowered the 10-story
        # greens' errors but not the bench's (bench/results/assess.md, README)
        "height_filter": False,
        # step 5b: the band under the high-pass from the story shear (pipeline/shear.py)
        "restore_low_band": True,
        "flow_fraction": shear.FLOW_FRACTION,
        "restore_min_r2": shear.MIN_R2,
        "restore_min_plastic_cut": shear.MIN_PLASTIC_CUT,
        "restore_min_ductility": shear.MIN_APPARENT_DUCTILITY,
        # step 5b's own error, 5 % / 95 % quantiles, once past the yellow limit
        # (_with_restoration_error, bench/results/restore_error.md)
        "restore_error_quantiles": [-0.374, 0.074],
    },
    "tag": {
        "limits": DEFAULT_DRIFT_LIMITS,
        # a floor where this many phones were outvoted on over this share of the shaking
        # is contested: a non-green placard resting on it is not posted (see _tag)
        "contested_min_phones": 2,
        "contested_fraction": 0.2,
    },
}
"""Defaults of every step (``CONFIG_VERSION``). ``merge_config`` applies overrides."""


def merge_config(overrides: dict | None = None) -> dict:
    """The default config with ``overrides`` merged in (one level deep per step)."""
    cfg = copy.deepcopy(DEFAULT_CONFIG)
    if overrides is None:
        return cfg
    if not isinstance(overrides, dict):
        raise ValueError(
            f"chain overrides must be an object of steps, got {type(overrides).__name__}"
        )
    for step, params in overrides.items():
        if step not in cfg or step == "version":
            raise ValueError(
                f"unknown chain step {step!r}; steps are {sorted(set(cfg) - {'version'})}"
            )
        if not isinstance(params, dict):
            raise ValueError(f"parameters of step {step!r} must be an object, got {params!r}")
        unknown = set(params) - set(cfg[step])
        if unknown:
            raise ValueError(f"unknown parameters {sorted(unknown)} for step {step!r}")
        cfg[step].update(params)
    fs = cfg["stamps"]["grid_fs_hz"]
    if not (isinstance(fs, (int, float)) and not isinstance(fs, bool) and fs > 0):
        raise ValueError(f"stamps.grid_fs_hz must be a positive number, got {fs!r}")
    modal = cfg["sync"]
    if not isinstance(modal["modal"], bool):
        raise ValueError(f"sync.modal must be true or false, got {modal['modal']!r}")
    for key, top in (
        ("modal_min_explained", 1.0),
        ("modal_min_observed_fraction", 1.0),
        ("modal_max_sd_s", math.inf),
    ):
        value = modal[key]
        if not (
            isinstance(value, (int, float)) and not isinstance(value, bool) and 0 < value <= top
        ):
            raise ValueError(f"sync.{key} must be a number in (0, {top:g}], got {value!r}")
    quantiles = cfg["drift"]["restore_error_quantiles"]
    if not (
        isinstance(quantiles, (list, tuple))
        and len(quantiles) == 2
        and all(isinstance(q, (int, float)) and not isinstance(q, bool) for q in quantiles)
        and -1.0 < quantiles[0] <= 0.0 <= quantiles[1]
    ):
        raise ValueError(
            "drift.restore_error_quantiles must be [q05, q95] with -1 < q05 <= 0 <= q95, "
            f"got {quantiles!r}"
        )
    return cfg


@dataclass
class _Phone:
    """One phone as it moves through the chain."""

    rec: io.PhoneRecording
    floor: int
    stamp_notes: tuple[str, ...] = ()
    cleaned_t: np.ndarray | None = None  # cleaned stamps, s relative to the building epoch
    cleaned_acc: np.ndarray | None = None
    own: resample.UniformRecord | None = None
    pre_mean: np.ndarray | None = None  # (3,) pre-event mean, m/s^2
    noise_sigma: np.ndarray | None = None  # (3,) pre-event sigma, m/s^2
    slip_input: slip.SlipInput | None = None
    slip: slip.SlipResult | None = None
    offset_s: float = 0.0
    offset_sd_s: float = 0.0
    clock_trusted: bool = True
    x: np.ndarray | None = None  # denoised x on the building grid, pre-event mean removed
    valid: np.ndarray | None = None
    sliding: np.ndarray | None = None
    outvoted_share: float | None = None  # of the shaking window, its floor mates outvoting it
    noise_var_x: float = math.nan
    reject_reason: str | None = None
    info: dict = field(default_factory=dict)


def assess_folder(folder: str | Path, config: dict | None = None) -> dict:
    """Read a contract folder and assess it (see :func:`assess`)."""
    return assess(io.read_folder(folder), config)


def assess(
    reading: io.FolderReading, config: dict | None = None, *, keep_records: bool = False
) -> dict:
    """The assessment of one building (CONTRACT §3 plus ``provenance``).

    With ``keep_records`` the result also holds ``records``: the fused floor accelerations
    on the building's synchronised time base (``starttime_s`` UNIX epoch s, ``fs_hz``,
    ``floor_acc_m_s2`` {floor: (n,) m/s^2 along the building axis, as steps 5-6 integrate
    it}, floors without phones absent) and the floor displacements of step 6 over the shaking
    window (``disp_starttime_s``, ``floor_disp_m`` {floor: (m,) m}, ``floor_source``
    {floor: measured | interpolated | unknown}), for exports and the dashboard. Not JSON.
    """
    cfg = merge_config(config)
    building = reading.building
    drift_limits(building.structure_type, cfg["tag"]["limits"])  # fail before the work
    slip.slip_method(cfg["slip"]["method"])  # an unknown slip method too
    heights = np.asarray(building.story_heights_m, dtype=float)
    n_floors = heights.size + 1
    fs = float(cfg["stamps"]["grid_fs_hz"])
    rejected = reading.rejections()
    phones = [_Phone(rec=r, floor=r.metadata.floor) for r in reading.recordings]
    if not phones:
        return _unknown_result(building, cfg, rejected, "no readable recordings")
    epoch0 = math.floor(min(float(np.min(p.rec.time_s)) for p in phones))
    clock = _StepClock()

    with clock("stamps"):
        for p in phones:
            _stamps_and_noise(p, epoch0, fs, cfg)
    live = [p for p in phones if p.reject_reason is None]
    with clock("denoise"):
        for p in live:
            _denoise(p, fs, cfg)
    live = [p for p in live if p.reject_reason is None]
    with clock("slip"):
        _detect_slip(live, cfg)
    live = [p for p in live if p.reject_reason is None]
    if not live:
        return _unknown_result(building, cfg, _rejections(phones, rejected), "no usable phones")

    try:
        stage = _align_and_fuse(live, n_floors, fs, cfg, heights, clock)
        outvoted = _outvoted(live, cfg)
        if outvoted:
            # the dissenters leave every step, their clocks' pull on the sync included
            for i, share in outvoted.items():
                live[i].reject_reason = (
                    f"outvoted by its floor mates on {share:.0%} of the shaking: not "
                    "measuring the floor (sliding unnoticed, or not a phone on it)"
                )
            live = [p for p in live if p.reject_reason is None]
            stage = _align_and_fuse(live, n_floors, fs, cfg, heights, clock)
        with clock("sync"):
            modal = _modal_retime(live, stage, n_floors, fs, cfg)
        if modal["applied"]:
            stage = _grid_and_fuse(live, n_floors, fs, cfg, heights, clock)
    except _NoShaking:
        return _unknown_result(building, cfg, _rejections(phones, rejected), "no shaking found")
    for p in phones:
        p.info.pop("denoised_own", None)  # the building grid holds it now
    grid_t0, acc, usable, floors, noise_var, fused, floor_acc, bridge_reports, window = stage
    has_data = np.array([np.any(floors == f) for f in range(n_floors)])

    usable_w = usable[window.start : window.end]
    dropped = []
    for i, p in enumerate(live):
        frac = float(usable_w[:, i].mean())
        p.info["usable_fraction_in_window"] = round(frac, 4)
        if frac < cfg["drift"]["min_usable_fraction"]:
            p.reject_reason = (
                "sliding"
                if p.sliding[window.start : window.end].mean() > 0.5
                else "no usable data during the shaking"
            )
            dropped.append(i)
    if dropped:
        # a rejected phone must not feed the floor at all: fuse and bridge again without it
        usable[:, dropped] = False
        with clock("fuse"):
            fused, floor_acc, bridge_reports = _fuse_and_bridge(
                acc, usable, floors, noise_var, n_floors, fs, cfg, heights
            )

    floor_info, measured = _floor_coverage(fused, bridge_reports, has_data, window, fs, cfg)
    with clock("integrate"):
        corner = None
        if measured.any():
            corner = _highpass_corner(floor_acc[:, measured], window, fs, cfg)
        height = _height_filter(floor_acc, measured, window, fs, corner, cfg)
        filled, restored = _floor_displacements(
            floor_acc, measured, window, fs, corner, heights, cfg, floor_info, height=height
        )
    with clock("drift"):
        idr = drift.story_drift_ratios(filled.disp_m, heights)
        peak = drift.peak_abs(idr)
        band = _bootstrap_band(
            live,
            acc,
            usable,
            floors,
            noise_var,
            measured,
            window,
            fs,
            heights,
            cfg,
            corner,
            like=restored,
            height=height,
        )
        band = _widen_for_corner(
            band,
            peak,
            floor_acc,
            measured,
            window,
            fs,
            heights,
            corner,
            cfg,
            like=restored,
            height=height,
        )
        peak = peak - _noise_peak_bias(
            idr, floor_acc, measured, window, fs, heights, corner, cfg, height
        )
        band = _with_model_error(band, peak, cfg)
        yellow = drift_limits(building.structure_type, cfg["tag"]["limits"])["yellow"]
        band = _with_restoration_error(band, peak, restored, yellow, cfg)
        stories = _stories(peak, band, drift.story_sources(filled.floor_source))
        contested = _contested_floors(phones, cfg)
        tag, max_peak, tag_reason = _tag(stories, building.structure_type, cfg, contested)

    t_start = epoch0 + grid_t0 + window.start / fs
    t_end = epoch0 + grid_t0 + window.end / fs
    floors_out = []
    for f in range(n_floors):
        used = [p.rec.device_id for p in live if p.floor == f and p.reject_reason is None]
        rej = [
            {"device_id": d, "reason": r} for fl, d, r in _rejections(phones, rejected) if fl == f
        ]
        pk = drift.peak_abs(filled.disp_m[:, f])
        floors_out.append(
            {
                "floor": f,
                "devices_used": used,
                "devices_rejected": rej,
                "peak_displacement_m": None if np.isnan(pk) else round(float(pk), 5),
            }
        )
    result = {
        "building_id": building.building_id,
        "event": {"start": iso_utc(t_start), "end": iso_utc(t_end)},
        "tag": tag,
        "max_peak_idr": max_peak,
        "stories": stories,
        "floors": floors_out,
        "provenance": {
            "config": cfg,
            "tag_reason": tag_reason,
            "window": {
                "start": iso_utc(t_start),
                "end": iso_utc(t_end),
                "duration_s": round(window.duration_s, 3),
            },
            "modal_sync": modal,
            "highpass_corner_hz": None if corner is None else round(corner, 4),
            "height_filter": None if height is None else height.provenance(),
            "low_band_restored": _restoration_provenance(restored),
            "phones": [_phone_provenance(p) for p in phones],
            "unreadable": [{"stem": s, "reason": r} for s, r in reading.failures],
            "floors": floor_info,
            "timings_s": clock.totals(),
        },
    }
    if keep_records:
        result["records"] = {
            "starttime_s": epoch0 + grid_t0,
            "fs_hz": fs,
            # what steps 5-6 integrated: the fusion, bridged through slip intervals
            "floor_acc_m_s2": {f: floor_acc[:, f].copy() for f in range(n_floors) if has_data[f]},
            # step 6's floor displacements over the shaking window (spline-filled floors too)
            "disp_starttime_s": t_start,
            "floor_disp_m": {f: filled.disp_m[:, f].copy() for f in range(n_floors)},
            "floor_source": dict(enumerate(filled.floor_source)),
        }
    return result


# ----------------------------------------------------------------------------- steps


class _StepClock:
    """Wall seconds spent per step (``provenance.timings_s``; bench/chain reads them)."""

    def __init__(self) -> None:
        self._totals: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, step: str):
        started = time.perf_counter()
        try:
            yield
        finally:
            spent = time.perf_counter() - started
            self._totals[step] = self._totals.get(step, 0.0) + spent

    def totals(self) -> dict[str, float]:
        return {step: round(s, 4) for step, s in self._totals.items()}


def _stamps_and_noise(p: _Phone, epoch0: float, fs: float, cfg: dict) -> None:
    """Clean stamps, resample on the phone's own clock, measure pre-event noise."""
    meta = p.rec.metadata
    try:
        clean = resample.clean_stamps(p.rec.time_s, meta.nominal_rate_hz)
        t = clean.time_s - epoch0
        acc = np.asarray(p.rec.acc_m_s2)[clean.kept]
        # gaps are judged in the phone's own periods, whatever the grid rate
        gap = cfg["stamps"]["max_gap_periods"] * max(1.0, fs / meta.nominal_rate_hz)
        t0 = math.ceil(t[0] * fs) / fs
        own = resample.resample_uniform(t, acc, fs, t0_s=t0, max_gap_periods=gap)
    except ValueError as exc:
        p.reject_reason = f"bad timestamps: {exc}"
        return
    p.stamp_notes = clean.notes
    p.cleaned_t, p.cleaned_acc, p.own = t, acc, own
    pre = _pre_event_slice(own, cfg)
    window = own.acc_m_s2[pre]
    if window.shape[0] < 2 or np.mean(own.valid[pre]) < 0.8:
        p.reject_reason = "no pre-event stillness to measure noise"
        return
    p.pre_mean = np.nanmean(window, axis=0)
    p.noise_sigma = np.nanstd(window, axis=0)
    if not np.all(p.noise_sigma > 0):
        p.reject_reason = "pre-event record is constant (sensor stuck)"
    p.info["noise_rms_m_s2"] = [round(float(s), 5) for s in p.noise_sigma]


def _pre_event_slice(own: resample.UniformRecord, cfg: dict) -> slice:
    fs = own.fs
    return slice(round(cfg["pre_event"]["start_s"] * fs), round(cfg["pre_event"]["end_s"] * fs))


def _denoise(p: _Phone, fs: float, cfg: dict) -> None:
    """Step 1 on x and y, on the phone's own clock; prepares the phone's slip input."""
    params = cfg["denoise"]
    if params["method"] != "modwpt":
        raise ValueError(f"denoise method {params['method']!r} is not available in the chain")
    acc = np.array(p.own.acc_m_s2)
    for axis in (0, 1):
        acc[:, axis] = denoise_modwpt(
            acc[:, axis],
            fs,
            wavelet=params["wavelet"],
            level=params["level"],
            noise_sigma_m_s2=float(p.noise_sigma[axis]),
        )
    try:
        p.slip_input = slip.slip_input(
            acc, fs, pre_event=_pre_event_slice(p.own, cfg), denoise=_identity
        )
    except ValueError as exc:
        p.reject_reason = f"slip detection failed: {exc}"
        return
    p.info["denoised_own"] = acc  # kept for the building-grid step, dropped from provenance


def _detect_slip(phones: list[_Phone], cfg: dict) -> None:
    """Step 3 for every phone at once (the LSTM batches all phones' windows)."""
    method = cfg["slip"]["method"]
    params = {k: v for k, v in cfg["slip"].items() if k not in ("method", "fusion_dilation_s")}
    try:
        results = slip.detect_slip_batch([p.slip_input for p in phones], method=method, **params)
    except ValueError:  # one phone's failure must not stop the building: retry one by one
        results = []
        for p in phones:
            try:
                results.extend(slip.detect_slip_batch([p.slip_input], method=method, **params))
            except ValueError as exc:
                p.reject_reason = f"slip detection failed: {exc}"
                results.append(None)
    for p, result in zip(phones, results, strict=True):
        p.slip = result


def _identity(x: np.ndarray, fs: float) -> np.ndarray:  # the record is denoised already
    return x


def _synchronise(phones: list[_Phone], fs: float, cfg: dict) -> None:
    """Step 2: every phone's clock offset against the building time base."""
    records, weights, starts = [], [], []
    for p in phones:
        x = p.info["denoised_own"][:, 0] - p.pre_mean[0]
        records.append(np.where(p.own.valid, x, np.nan))
        dilated = binary_dilation(p.slip.mask, iterations=max(1, round(0.05 * fs)))
        weights.append((~dilated).astype(float))
        starts.append(p.own.t0_s)
    floors = [p.floor for p in phones]
    top = cfg["sync"]["floor_band_top_hz"]
    try:
        offsets = sync.estimate_clock_offsets(
            records,
            floors,
            fs,
            weights=weights,
            start_s=starts,
            max_offset_s=cfg["sync"]["max_offset_s"],
            clock_sd_s=cfg["sync"]["ntp_sd_s"],
            floor_band_hz=(0.1, top),
            coarse_band_hz=(0.1, min(0.5, top / 2)),
        )
    except ValueError as exc:
        for p in phones:
            p.info["sync"] = f"clock offsets not estimated ({exc}); phone clocks used as they are"
            p.clock_trusted = False
            p.offset_sd_s = cfg["sync"]["ntp_sd_s"]
        return
    for i, p in enumerate(phones):
        p.offset_s = float(offsets.offset_s[i])
        p.offset_sd_s = float(offsets.sd_s[i])
        p.clock_trusted = bool(offsets.clock_trusted[i])


REANCHOR_MIN_LIKELIHOOD_RATIO = 20.0
"""How much likelier a floor's own clocks must make another time base before it replaces
the cross-floor one (:func:`_reanchor_floors`)."""


def _reanchor_floors(phones: list[_Phone], cfg: dict) -> None:
    """Trust a floor's own clocks over a cross-floor lag that they contradict.

    Phones on one floor are tied to each other precisely (same motion); floors
    are tied to each other by a model (modal subspace) that a strongly
    yielding building can break. With the floor's relative offsets fixed, a
    shift s of its whole time base is judged by its phones' own clocks alone:
    L(s) = prod_p [(1 - q) N(o_p - s; 0, sd) + q U], each clock NTP-synced (sd
    ``sync.ntp_sd_s``) or, with probability q = ``sync.CLOCK_OUTLIER_PROB``, off
    anywhere in +/- ``sync.CLOCK_OUTLIER_MAX_S`` (the sync's own prior),
    maximised over a grid of shifts. If the best shift is beyond 3 sd, at least
    two phones agree with it within 3 sd, and it is
    ``REANCHOR_MIN_LIKELIHOOD_RATIO`` times likelier than the time base the sync
    gave (s = 0), the floor is re-anchored on it, keeping its relative offsets;
    the part of its phones' sd they share (the least of them: the cross-floor
    link's, now discarded) becomes the NTP error of the agreeing phones' mean. So a
    floor whose phones all agree on a shift moves (the clocks' 0.1 chance each
    of being off, agreeing within milliseconds, is far smaller than that of a
    wrong cross-floor lag), and so does one where two NTP-synced phones
    agree while the sync anchored it on a lone clock (b10-red-2 in bench/assess.py:
    floor 1, anchored on a phone 197 ms off, two outliers and two good clocks).
    """
    ntp_sd = cfg["sync"]["ntp_sd_s"]
    q, half = sync.CLOCK_OUTLIER_PROB, sync.CLOCK_OUTLIER_MAX_S
    for f in sorted({p.floor for p in phones}):
        on = [p for p in phones if p.floor == f]
        if len(on) < 2:
            continue
        offsets = np.array([p.offset_s for p in on])
        # the clocks' log-likelihood on a grid of shifts (a tenth of the NTP sd apart) and at 0
        grid = np.append(
            np.arange(offsets.min() - 3 * ntp_sd, offsets.max() + 3 * ntp_sd, ntp_sd / 10), 0.0
        )
        synced = (1 - q) * stats.norm.pdf(offsets[None, :] - grid[:, None], scale=ntp_sd)
        log_l = np.sum(np.log(synced + q / (2 * half)), axis=1)
        shift = float(grid[np.argmax(log_l)])
        gain = float(log_l.max() - log_l[-1])
        agree = np.abs(offsets - shift) <= 3 * ntp_sd
        if (
            abs(shift) <= 3 * ntp_sd
            or agree.sum() < 2
            or gain < math.log(REANCHOR_MIN_LIKELIHOOD_RATIO)
        ):
            continue
        # every phone of the floor shares the floor's time base error; the least sd on the
        # floor is taken as that shared part, replaced by the NTP error of the agreeing clocks
        shared = min(p.offset_sd_s for p in on)
        anchor_sd = ntp_sd / math.sqrt(agree.sum())
        for p in on:
            p.offset_s -= shift
            p.offset_sd_s = math.sqrt(anchor_sd**2 + p.offset_sd_s**2 - shared**2)
            p.clock_trusted = abs(p.offset_s) <= 3 * ntp_sd
            p.info["sync_reanchored_s"] = round(-shift, 5)


MODAL_PAD_S = 5.0
"""Seconds of record either side of the shaking window that step 4b's spectra include."""


def _modal_retime(live: list[_Phone], stage: _Stage, n_floors: int, fs: float, cfg: dict) -> dict:
    """Step 4b: each floor's time base moved onto the ground floor's by the modal model.

    :func:`pipeline.modal_sync.floor_delays` fits the floors observed through at least
    ``sync.modal_min_observed_fraction`` of the shaking (a floor bridged through long slips
    is partly the bridge's guess) against the ground floor. Where the model explains at
    least ``sync.modal_min_explained`` of their energy (a linear building), every floor
    whose delay's sd is at most ``sync.modal_max_sd_s`` has its phones' offsets moved up by
    its delay. What was done, for the provenance (``applied``: some floor moved; the caller
    then fuses again).

    The phones' offset sd (step 2's, about 10 ms) is kept for the band's clock jitter,
    although the modal delays are good to 1-3 ms (``sd_ms``). That jitter has been
    carrying errors the bootstrap cannot see: with step 4b's sd instead, a 3-story frame
    whose top story yielded (true 0.85 %, estimated 0.58 % under the high-pass, step 5b
    taking it as elastic) got a band topping at 0.69 % and a green placard against a true
    yellow (``test_placard_is_never_less_severe_than_the_truth``). Until those errors have
    terms of their own, the band keeps the wider jitter.
    """
    params = cfg["sync"]
    if not params["modal"]:
        return {"applied": False, "reason": "off (sync.modal)"}
    w = slice(stage.window.start, stage.window.end)
    has_data = np.array([np.any(stage.floors == f) for f in range(n_floors)])
    observed = stage.fused.observed[w].mean(axis=0)
    least = params["modal_min_observed_fraction"]
    good = [f for f in range(n_floors) if has_data[f] and observed[f] >= least]
    if 0 not in good or len(good) < 3:
        return {
            "applied": False,
            "reason": f"needs the ground floor and two more floors observed through {least:.0%} "
            "of the shaking",
        }
    pad = round(MODAL_PAD_S * fs)
    seg = slice(max(0, w.start - pad), min(stage.floor_acc.shape[0], w.stop + pad))
    records = np.nan_to_num(stage.floor_acc[seg][:, good])
    try:
        f1 = integrate.first_mode_hz(stage.floor_acc[w, 0], stage.floor_acc[w, good[-1]], fs)
        fit = modal_sync.floor_delays(
            records,
            fs,
            good,
            f1,
            max_modes=min(8, n_floors - 1),
            min_explained=params["modal_min_explained"],
        )
    except ValueError as exc:  # a shaking window too short to resolve the first mode
        return {"applied": False, "reason": f"the modal model could not be fitted ({exc})"}
    if fit is None:
        return {"applied": False, "reason": "the modal model could not be fitted"}
    info = {
        "explained": round(fit.explained, 4),
        "modes_hz": [round(f, 3) for f in fit.modes_hz],
        "damping": [round(z, 4) for z in fit.damping],
        "band_hz": [round(b, 3) for b in fit.band_hz],
    }
    if fit.explained < params["modal_min_explained"]:
        info.update(
            applied=False,
            reason=f"the model explains {fit.explained:.1%} of the floors' energy, under "
            f"{params['modal_min_explained']:.0%}: the building did not respond linearly",
        )
        return info
    floors_info, moved = {}, False
    for f, delay, sd in zip(fit.floors, fit.delay_s, fit.sd_s, strict=True):
        accepted = bool(sd <= params["modal_max_sd_s"])
        floors_info[str(f)] = {
            "delay_ms": round(1e3 * float(delay), 2),
            "sd_ms": round(1e3 * float(sd), 2),
            "accepted": accepted,
        }
        if not accepted:
            continue
        for p in live:
            if p.floor == f:
                p.offset_s += float(delay)
                p.info["modal_delay_s"] = round(float(delay), 5)
        moved = moved or bool(delay != 0.0)
    info.update(applied=moved, floors=floors_info)
    return info


def _building_grid(phones: list[_Phone], fs: float) -> tuple[float, int]:
    """Grid start (s after the epoch) and length covering every phone on building time."""
    starts = [p.own.t0_s - p.offset_s for p in phones]
    ends = [p.own.time_s[-1] - p.offset_s for p in phones]
    t0 = math.floor(min(starts) * fs) / fs
    return t0, math.floor((max(ends) - t0) * fs) + 1


def _to_building_grid(p: _Phone, t0: float, n: int, fs: float, cfg: dict) -> None:
    """Move the phone's denoised x and slip mask onto the building grid."""
    own_t = p.own.time_s
    target = t0 + np.arange(n) / fs + p.offset_s  # building grid in the phone's clock
    x = p.info["denoised_own"][:, 0] - p.pre_mean[0]
    inside = (target >= own_t[0]) & (target <= own_t[-1])
    pos = np.clip((target - own_t[0]) * fs, 0, own_t.size - 1)
    lo = np.floor(pos).astype(int)
    hi = np.minimum(lo + 1, own_t.size - 1)
    frac = pos - lo
    valid = inside & p.own.valid[lo] & p.own.valid[hi]
    p.x = np.where(valid, (1 - frac) * np.nan_to_num(x[lo]) + frac * np.nan_to_num(x[hi]), np.nan)
    p.valid = valid
    dilation = max(0, round(cfg["slip"]["fusion_dilation_s"] * fs))
    mask = p.slip.mask if dilation == 0 else binary_dilation(p.slip.mask, iterations=dilation)
    p.sliding = mask[np.rint(pos).astype(int)] & inside
    pre = _pre_event_slice(p.own, cfg)
    p.noise_var_x = float(np.nanvar(x[pre]))


class _NoShaking(Exception):
    """The fused records hold no shaking window."""


class _Stage(NamedTuple):
    """Steps 2-4 on one set of phones: the building grid, the phones' columns on it, the
    fused floors and the shaking window."""

    grid_t0: float
    acc: np.ndarray
    usable: np.ndarray
    floors: np.ndarray
    noise_var: np.ndarray
    fused: fusion.FusedFloors
    floor_acc: np.ndarray
    bridge_reports: list
    window: integrate.ShakingWindow


def _align_and_fuse(live, n_floors, fs, cfg, heights, clock) -> _Stage:
    """Synchronise ``live`` (step 2), move them onto one grid, apply the floor consensus,
    fuse and bridge (step 4), find the shaking window and note each phone's outvoted share
    of it (``_Phone.outvoted_share``). :class:`_NoShaking` when there is none."""
    with clock("sync"):
        _synchronise(live, fs, cfg)
        _reanchor_floors(live, cfg)
    return _grid_and_fuse(live, n_floors, fs, cfg, heights, clock)


def _grid_and_fuse(live, n_floors, fs, cfg, heights, clock) -> _Stage:
    """:func:`_align_and_fuse` after step 2: the phones' current clock offsets kept."""
    with clock("sync"):
        grid_t0, n_grid = _building_grid(live, fs)
        for p in live:
            _to_building_grid(p, grid_t0, n_grid, fs, cfg)
    acc = np.column_stack([p.x for p in live])
    usable = np.column_stack([p.valid & ~p.sliding for p in live])
    floors = np.array([p.floor for p in live])
    noise_var = np.array([p.noise_var_x for p in live])
    with clock("fuse"):
        bad = _apply_consensus(acc, usable, floors, noise_var, fs, cfg)
        fused, floor_acc, bridge_reports = _fuse_and_bridge(
            acc, usable, floors, noise_var, n_floors, fs, cfg, heights
        )
    has_data = np.array([np.any(floors == f) for f in range(n_floors)])
    noise_sigma = float(np.sqrt(np.median(noise_var)))
    try:
        with clock("integrate"):
            window = integrate.shaking_window(
                np.where(fused.observed[:, has_data], floor_acc[:, has_data], 0.0),
                fs,
                noise_sigma_m_s2=noise_sigma,
            )
    except ValueError as exc:
        raise _NoShaking from exc
    for i, p in enumerate(live):
        p.info["consensus_rejected_fraction"] = round(float(bad[:, i].mean()), 4)
        p.outvoted_share = float(bad[window.start : window.end, i].mean())
    return _Stage(grid_t0, acc, usable, floors, noise_var, fused, floor_acc, bridge_reports, window)


def _apply_consensus(acc, usable, floors, noise_var, fs, cfg) -> np.ndarray:
    """Drop samples where a phone disagrees with its floor mates (in place on ``usable``);
    the (n, phones) mask of those samples."""
    params = consensus.ConsensusParams(**cfg["consensus"])
    bad = np.zeros(usable.shape, dtype=bool)
    for f in np.unique(floors):
        on = np.flatnonzero(floors == f)
        bad[:, on] = consensus.disagreeing(
            acc[:, on], usable[:, on], np.sqrt(noise_var[on]), fs, params
        )
    usable &= ~bad
    return bad


def _fuse_and_bridge(acc, usable, floors, noise_var, n_floors, fs, cfg, heights):
    """Steps 4 and the bridge: fused floor records, bridged, and the bridge reports."""
    fused = fusion.fuse_floors(
        acc,
        usable,
        floors,
        noise_var,
        n_floors,
        process_noise_m2_s4=cfg["fuse"]["process_noise_m2_s4"],
    )
    floor_acc, reports = _bridge_floors(fused, acc, usable, floors, n_floors, fs, cfg, heights)
    return fused, floor_acc, reports


def _bridge_floors(fused, acc, usable, floors, n_floors, fs, cfg, heights):
    """Bridge every floor's unobserved runs, shaped by its neighbours' motion."""
    out = np.array(fused.acc_m_s2)
    reports = {}
    elevation = drift.floor_elevations_m(heights)
    for f in range(n_floors):
        on = floors == f
        if not on.any():
            continue
        base = _height_base(fused.acc_m_s2, fused.observed, elevation, f)
        out[:, f], reports[f] = bridge.bridge_floor(
            fused.acc_m_s2[:, f],
            fused.observed[:, f],
            acc[:, on],
            usable[:, on],
            fs,
            max_bridge_s=cfg["bridge"]["max_bridge_s"],
            base_m_s2=base,
        )
    return out, reports


def _height_base(acc, observed, elevation, f) -> np.ndarray:
    """Floor ``f``'s acceleration guessed from the nearest observed floors at each instant.

    Linear in elevation between the nearest observed floor below and above
    (floors move in a smooth shape over height), or extrapolated from the two
    nearest on one side for the top or bottom floor; NaN where neither is
    possible. The bridge corrects it to the ends and the velocity constraint.
    """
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


def _floor_coverage(fused, reports, has_data, window, fs, cfg):
    """Per floor: is it measured well enough to integrate? (and why not)."""
    info, measured = [], np.zeros(has_data.size, dtype=bool)
    w = slice(window.start, window.end)
    for f in range(has_data.size):
        entry = {"floor": f}
        if not has_data[f]:
            entry["status"] = "no phones"
        else:
            observed = float(fused.observed[w, f].mean())
            rep = reports[f]
            unbridged = _unbridged_in_window(rep, window)
            entry.update(
                {
                    "observed_fraction": round(observed, 4),
                    **rep.as_dict(),
                    "unbridged_s_in_window": round(unbridged, 3),
                }
            )
            ok = _covered(observed, unbridged, cfg)
            measured[f] = ok
            entry["status"] = (
                "measured"
                if ok
                else (
                    "too few sticking samples"
                    if observed < cfg["drift"]["min_observed_fraction"]
                    else "gaps too long to bridge"
                )
            )
        info.append(entry)
    return info, measured


def _covered(observed_fraction: float, unbridged_s: float, cfg: dict) -> bool:
    """A floor is measured if enough of the window was observed and the rest bridged."""
    return (
        observed_fraction >= cfg["drift"]["min_observed_fraction"]
        and unbridged_s <= cfg["drift"]["max_unbridged_s"]
    )


def _unbridged_in_window(report: bridge.BridgeReport, window) -> float:
    """Seconds of the shaking window the bridge had to fill without a velocity constraint."""
    total = 0
    for start, end in report.unbridged:
        total += max(0, min(end, window.end) - max(start, window.start))
    return total / window.fs


def _floor_displacements(
    floor_acc, ok, window, fs, corner, heights, cfg, floor_info=None, like=None, height=None
):
    """Steps 5-6 on the floors in ``ok``: every floor's displacement over the window.

    The high-passed ZUPT integration (step 5), smoothed over height by ``height`` (a
    :class:`~pipeline.height_filter.HeightFilter` of the floors in ``ok``, step 6a,
    :func:`_height_filter`) when given, the band under the high-pass restored
    from the story shear where ``drift.restore_low_band`` is on (step 5b,
    :mod:`pipeline.shear`; each story's restored drift is carried up to the floors
    above it), and floors without data filled over height (step 6, seed §5.2.4).
    Returns the :class:`drift.FloorDisplacements` and the :class:`shear.Restored`
    (None when nothing was restored). With ``floor_info`` each measured floor's
    entry gets the velocity the ZUPT removed. With ``like`` (the estimate's
    restoration) the band's recomputations make the estimate's choices per story.
    """
    cols = np.flatnonzero(ok)
    n = window.end - window.start
    disp = np.full((n, ok.size), np.nan)
    vel = np.full((n, ok.size), np.nan)
    if cols.size:
        result = integrate.integrate_zupt(floor_acc[:, cols], fs, window, highpass_hz=corner)
        disp[:, cols], vel[:, cols] = result.disp_m, result.vel_m_s
        if height is not None and height.floors == tuple(cols):
            disp[:, cols], vel[:, cols] = height.apply(result.disp_m), height.apply(result.vel_m_s)
        if floor_info is not None:
            for c, v in zip(cols, np.atleast_1d(result.terminal_velocity_m_s), strict=True):
                floor_info[c]["zupt_terminal_velocity_m_s"] = round(float(v), 5)
    filled = drift.fill_missing_floors(disp, ok, heights)
    params = cfg["drift"]
    if corner is None or not params["restore_low_band"] or cols.size < 2:
        return filled, None
    # the same spline over height fills the accelerations and velocities of empty floors
    acc = drift.fill_missing_floors(floor_acc[window.start : window.end], ok, heights).disp_m
    vel = drift.fill_missing_floors(vel, ok, heights).disp_m
    story = np.diff(filled.disp_m, axis=1)
    restored = shear.restore_low_band(
        story,
        np.diff(vel, axis=1),
        acc,
        fs,
        corner,
        flow_fraction=params["flow_fraction"],
        min_r2=params["restore_min_r2"],
        min_plastic_cut=params["restore_min_plastic_cut"],
        min_ductility=params["restore_min_ductility"],
        like=like,
    )
    added = np.nan_to_num(restored.drift_m - story)
    moved = filled.disp_m.copy()
    moved[:, 1:] += np.cumsum(added, axis=1)
    return drift.FloorDisplacements(disp_m=moved, floor_source=filled.floor_source), restored


def _rounded(x: float, digits: int = 4) -> float | None:
    return None if np.isnan(x) else round(float(x), digits)


def _restoration_provenance(restored: shear.Restored | None) -> list[dict] | None:
    if restored is None:
        return None
    return [
        {
            "story": k + 1,
            "applied": bool(restored.applied[k]),
            "r2": _rounded(restored.r2[k]),
            "flow_intervals": int(restored.flow_intervals[k]),
            "apparent_ductility": _rounded(restored.apparent_ductility[k]),
        }
        for k in range(restored.applied.size)
    ]


def _highpass_corner(floor_acc, window, fs, cfg) -> float | None:
    """The building's high-pass corner (Hz) per the config: "snr", a number, or None.

    With "snr" the corner comes from the story DRIFT accelerations
    a_k - a_(k-1) of adjacent measured floors: the ground motion's long
    periods, common to all floors, cancel there, and what is left is the
    structure's response and the floors' independent noise, whose density is
    measured in the pre-event stillness. The corner is capped at
    ``corner_cap_f1_fraction`` (default a half) of the first-mode frequency
    (from the top-over-bottom transfer function), so that mode is never
    filtered.
    """
    setting = cfg["integrate"]["highpass"]
    if setting is None:
        return None
    if setting != "snr":
        return float(setting)
    if floor_acc.shape[1] < 2:
        return integrate.CORNER_BOUNDS_HZ[0]
    drift_acc = np.diff(floor_acc, axis=1)
    pre = slice(0, max(2, window.start - round(integrate.WINDOW_PAD_S[0] * fs)))
    psd = integrate.low_band_noise_psd(drift_acc[pre], fs)
    corner = integrate.snr_corner_hz(drift_acc, fs, window, psd)
    w = slice(window.start, window.end)
    f1 = integrate.first_mode_hz(floor_acc[w, 0], floor_acc[w, -1], fs)
    return float(min(corner, cfg["integrate"]["corner_cap_f1_fraction"] * f1))


def _bootstrap_band(
    live,
    acc,
    usable,
    floors,
    noise_var,
    measured,
    window,
    fs,
    heights,
    cfg,
    corner,
    like=None,
    height=None,
):
    """Per-story (low, high) of the peak drift over phone resamples and clock jitter.

    Each replicate draws every measured floor's phones with replacement (those
    the consensus outvoted on over ``drift.max_outvoted_fraction`` of the window
    are left out, unless that leaves none), jitters every phone's clock by its
    offset sd, fuses by the inverse-variance
    mean (seed Eq. 5-7; the Kalman filter's weighting without its smoothing,
    cheap enough to repeat), bridges (without the neighbours' shape), drops a
    floor the draw left short of the estimate's coverage rule (:func:`_covered`),
    and integrates as the estimate does (with its height filter; a draw that lost a
    floor is integrated unfiltered, the wider way). The band is the replicate quantiles
    re-centred on the replicates' median, so the fusion difference does not
    shift it.
    """
    params = cfg["drift"]
    n_rep = int(params["band_replicates"])
    n_stories = heights.size
    if n_rep < 2 or measured.sum() < 2:
        return None
    rng = np.random.default_rng(params["band_seed"])
    sd = np.array([p.offset_sd_s for p in live])
    w = slice(window.start, window.end)
    # Resample the phones the fusion leaned on: one that its floor mates outvoted
    # through much of the shaking would otherwise be drawn as often as an honest one,
    # and a few fakes would widen the band to another tag (bench/sybil.py).
    disputed = np.array([p.outvoted_share for p in live])
    kept = {}
    for f in np.flatnonzero(measured):
        members = np.flatnonzero(floors == f)
        leaned_on = members[disputed[members] <= params["max_outvoted_fraction"]]
        kept[f] = leaned_on if leaned_on.size else members
    peaks = np.full((n_rep, n_stories), np.nan)
    for b in range(n_rep):
        floor_acc = np.zeros((acc.shape[0], heights.size + 1))
        ok = measured.copy()
        for f in np.flatnonzero(measured):
            members = kept[f]
            pick = rng.choice(members, size=members.size, replace=True)
            shift_samples = rng.standard_normal(pick.size) * sd[pick] * fs
            a = np.column_stack(
                [_shift(acc[:, i], s) for i, s in zip(pick, shift_samples, strict=True)]
            )
            u = np.column_stack(
                [_shift_mask(usable[:, i], s) for i, s in zip(pick, shift_samples, strict=True)]
            )
            u &= np.isfinite(a)  # a shift next to a gap interpolates into it
            wts = np.where(u, 1.0 / noise_var[pick], 0.0)
            total = wts.sum(axis=1)
            observed = total > 0
            mean = np.where(
                observed, (wts * np.nan_to_num(a)).sum(axis=1) / np.maximum(total, 1e-300), 0.0
            )
            floor_acc[:, f], report = bridge.bridge_floor(
                mean, observed, a, u, fs, max_bridge_s=cfg["bridge"]["max_bridge_s"]
            )
            # a draw that left the floor too little (say, one sliding phone three
            # times) is a floor without data, as it would be for the estimate
            unbridged = _unbridged_in_window(report, window)
            if not _covered(float(observed[w].mean()), unbridged, cfg):
                ok[f] = False
        if ok.sum() < 2:
            continue
        filled, _ = _floor_displacements(
            floor_acc, ok, window, fs, corner, heights, cfg, like=like, height=height
        )
        peaks[b] = drift.peak_abs(drift.story_drift_ratios(filled.disp_m, heights))
    level = params["band_level"]
    lo_q, hi_q = (1 - level) / 2, 1 - (1 - level) / 2
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: unknown stories
        med = np.nanmedian(peaks, axis=0)
        low = np.nanquantile(peaks, lo_q, axis=0) - med
        high = np.nanquantile(peaks, hi_q, axis=0) - med
    return low, high


def _widen_for_corner(
    band, peak, floor_acc, measured, window, fs, heights, corner, cfg, like=None, height=None
):
    """Add the high-pass's own uncertainty to the band (offsets from the estimate).

    The corner trades noise against low-frequency drift (a yielded story's
    residual drift sits there). The peaks recomputed with a lower corner
    (``band_corner_fraction`` of it) bound how much the filter may be hiding,
    and the band reaches out to them where the rise is more than the phones'
    noise alone gives (:func:`_noise_only_rise`): the extra band's noise grows as
    f^-4 in displacement, and on its own it doubled the bands of a tall green
    building's stories (b10-green-0 in bench/assess.py).
    """
    if corner is None or band is None or measured.sum() < 2:
        return band
    softer_corner = max(
        cfg["integrate"]["band_corner_fraction"] * corner, integrate.CORNER_BOUNDS_HZ[0]
    )
    filled, _ = _floor_displacements(
        floor_acc, measured, window, fs, softer_corner, heights, cfg, like=like, height=height
    )
    softer = drift.peak_abs(drift.story_drift_ratios(filled.disp_m, heights)) - peak
    noise = _noise_only_rise(
        floor_acc, measured, window, fs, heights, corner, softer_corner, cfg, height
    )
    softer = np.where(softer > noise, softer, 0.0)
    low, high = band
    with np.errstate(invalid="ignore"):
        return np.fmin(low, softer), np.fmax(high, softer)


NOISE_DRAWS = 40
NOISE_RISE_QUANTILE = 0.95
NOISE_DRAWS_FS_HZ = 20.0
"""The noise draws' rate: double integration leaves nothing of white noise above a few
hertz, so the draws are made at this rate, not the grid's (ten times cheaper at 200 Hz)."""


def _noise_disp_draws(floor_acc, measured, window, fs, corners, cfg) -> np.ndarray:
    """(draws, corners, samples, measured floors): displacements of the phones' noise alone.

    Each of ``NOISE_DRAWS`` draws gives every measured floor white noise of the
    density its fused record has in the pre-event stillness (the corner's own noise
    model, :func:`_highpass_corner`), over the window's length at
    ``NOISE_DRAWS_FS_HZ``, and integrates it with each of ``corners`` as the estimate
    is integrated. Seeded by ``drift.band_seed``.
    """
    cols = np.flatnonzero(measured)
    pre = slice(0, max(2, window.start - round(integrate.WINDOW_PAD_S[0] * fs)))
    psd = integrate.low_band_noise_psd(floor_acc[pre][:, cols], fs)
    rate = min(fs, NOISE_DRAWS_FS_HZ)
    sigma = np.sqrt(psd * rate / 2.0)  # white noise of one-sided density psd at this rate
    rng = np.random.default_rng(cfg["drift"]["band_seed"])
    n = max(2, round(window.duration_s * rate))
    whole = integrate.ShakingWindow(0, n, rate)
    out = np.empty((NOISE_DRAWS, len(corners), n, cols.size))
    for b in range(NOISE_DRAWS):
        noise = rng.standard_normal((n, cols.size)) * sigma
        for c, f_c in enumerate(corners):
            out[b, c] = integrate.integrate_zupt(noise, rate, whole, highpass_hz=f_c).disp_m
    return out


def _noise_drift_draws(
    floor_acc, measured, window, fs, heights, corners, cfg, height=None
) -> np.ndarray:
    """(draws, corners, samples, stories): drift ratios of the phones' noise alone.

    :func:`_noise_disp_draws` through the estimate's height filter (``height``, when
    given), floors without data filled over height.
    """
    draws = _noise_disp_draws(floor_acc, measured, window, fs, corners, cfg)
    if height is not None:
        draws = height.apply(draws)
    disp = np.full((*draws.shape[:3], measured.size), np.nan)
    disp[..., np.flatnonzero(measured)] = draws
    out = np.empty((*draws.shape[:3], heights.size))
    for b in range(draws.shape[0]):
        for c in range(draws.shape[1]):
            filled = drift.fill_missing_floors(disp[b, c], measured, heights)
            out[b, c] = drift.story_drift_ratios(filled.disp_m, heights)
    return out


def _height_filter(floor_acc, measured, window, fs, corner, cfg) -> HeightFilter | None:
    """Step 6a: the :class:`~pipeline.height_filter.HeightFilter` of the measured floors.

    Fitted on their integrated displacements (step 5, without 5b) against noise
    draws at the same corner (:func:`_noise_disp_draws`); None where
    ``drift.height_filter`` is off, there is no corner, or fewer than
    ``height_filter.MIN_FLOORS`` floors are measured (the filter would be the identity).
    """
    cols = np.flatnonzero(measured)
    if corner is None or not cfg["drift"]["height_filter"] or cols.size < MIN_FLOORS:
        return None
    disp = integrate.integrate_zupt(floor_acc[:, cols], fs, window, highpass_hz=corner).disp_m
    noise = _noise_disp_draws(floor_acc, measured, window, fs, (corner,), cfg)[:, 0]
    return fit_height_filter(disp, noise, floors=tuple(int(c) for c in cols))


def _noise_only_rise(
    floor_acc, measured, window, fs, heights, corner, softer_corner, cfg, height=None
):
    """Per story, the ``NOISE_RISE_QUANTILE`` over noise draws (:func:`_noise_drift_draws`)
    of how much the softer corner raises the peak drift ratio of noise alone."""
    draws = _noise_drift_draws(
        floor_acc, measured, window, fs, heights, (corner, softer_corner), cfg, height
    )
    peaks = np.max(np.abs(draws), axis=2)
    return np.quantile(peaks[:, 1] - peaks[:, 0], NOISE_RISE_QUANTILE, axis=0)


def _noise_peak_bias(idr, floor_acc, measured, window, fs, heights, corner, cfg, height=None):
    """Per story, how far the phones' noise lifts the peak drift ratio (>= 0).

    A peak of |signal + noise| sits above the signal's peak on average: in a tall
    green building the drift noise is 10-20 % of a story's peak and the estimates
    came out 10-30 % high (b10-green-0 in bench/assess.py). The bias is estimated
    the bootstrap's way, with the estimate standing in for the truth: the mean over
    noise draws (:func:`_noise_drift_draws`, at the estimate's corner) of
    peak(estimate + noise) less peak(estimate), both at the draws' rate. Zero where
    ``drift.noise_bias_correction`` is off or there is no corner.
    """
    if corner is None or not cfg["drift"]["noise_bias_correction"] or measured.sum() < 2:
        return np.zeros(heights.size)
    draws = _noise_drift_draws(floor_acc, measured, window, fs, heights, (corner,), cfg, height)
    draws = draws[:, 0]
    at = np.minimum(np.rint(np.arange(draws.shape[1]) * fs / NOISE_DRAWS_FS_HZ), len(idr) - 1)
    estimate = idr[at.astype(int)]
    lifted = np.max(np.abs(estimate[None] + draws), axis=1).mean(axis=0)
    with np.errstate(invalid="ignore"):
        return np.maximum(lifted - drift.peak_abs(estimate), 0.0)


def _with_model_error(band, peak, cfg):
    """Add, in quadrature, the error that resampling the phones cannot see.

    The bootstrap draws phones and clocks; it cannot see what every phone of a floor
    shares, nor the model's own error: the floor's time base against the others
    (the cross-floor sync is a model fit), the floor average of the phones' scale
    errors (0.8-2.2 % each, seed Eq. 3-11), the equal floor masses of step 5b, the
    shapes the bridges guess. ``drift.model_error_fraction`` is that error's
    relative sd, calibrated on bench/assess.py: 0.10 made the 90 % band hold 89.8 %
    of its 177 stories' true peaks (75.7 % without) without changing a building's
    placard there.
    """
    fraction = cfg["drift"]["model_error_fraction"]
    if band is None or not fraction:
        return band
    z = float(stats.norm.ppf(0.5 + cfg["drift"]["band_level"] / 2))
    extra = z * fraction * peak
    low, high = band
    return -np.hypot(low, extra), np.hypot(high, extra)


def _with_restoration_error(band, peak, restored, yellow_limit, cfg):
    """Add step 5b's own error to the bands of the stories it restored, once the building
    has been shaken past damage onset (its largest estimated story drift at or over the
    structure type's yellow limit).

    bench/restore_error.py measures that error with perfect floor records (OpenSees,
    the other component of each of bench/assess.py's records, so none of its phones or
    records): where the building's largest restored drift passes the yellow limit, the
    restored story peaks are one-sided, 5 % / 95 % quantiles of the relative error
    -37.4 % / +7.4 % (414 stories; a story that yielded a little keeps no permanent drift,
    see :mod:`pipeline.shear`); below it, -6.8 % / +0.4 % (186 stories, within
    ``drift.model_error_fraction``). Those quantiles (``drift.restore_error_quantiles``,
    for the 90 % band) bound the truth at peak / (1 + q): the band's high edge reaches
    out by peak (1 / (1 + q05) - 1) and its low edge by peak (1 - 1 / (1 + q95)), each in
    quadrature with what the band holds already.
    """
    q05, q95 = cfg["drift"]["restore_error_quantiles"]
    if band is None or restored is None or not np.any(np.isfinite(peak)):
        return band
    if np.nanmax(peak) < yellow_limit:
        return band
    up = np.where(restored.applied, (1.0 / (1.0 + q05) - 1.0) * peak, 0.0)
    down = np.where(restored.applied, (1.0 - 1.0 / (1.0 + q95)) * peak, 0.0)
    low, high = band
    return -np.hypot(low, down), np.hypot(high, up)


def _shift(x: np.ndarray, samples: float) -> np.ndarray:
    """x moved later by ``samples`` (fractional), NaN-propagating linear interpolation.

    ``out[i] = (1 - f) x[lo] + f x[hi]`` with ``lo = clip(i + m)``, ``hi = clip(lo + 1)``,
    ``m = floor(-samples)`` and ``f = -samples - m`` the same for every sample: built from
    slices (the band's bootstrap shifts a thousand records per building).
    """
    n = x.size
    m = math.floor(-samples)
    frac = -samples - m
    if n < 2 or abs(m) >= n - 1:
        k = np.clip(np.arange(n) + m, 0, n - 1)
        return (1 - frac) * x[k] + frac * x[np.minimum(k + 1, n - 1)]
    lo = np.empty_like(x, dtype=float)
    hi = np.empty_like(lo)
    if m >= 0:
        lo[: n - m], lo[n - m :] = x[m:], x[-1]
        hi[: n - m - 1], hi[n - m - 1 :] = x[m + 1 :], x[-1]
    else:
        lo[:-m], lo[-m:] = x[0], x[: n + m]
        hi[:-m], hi[-m:] = x[1], x[1 : n + m + 1]
    return (1 - frac) * lo + frac * hi


def _shift_mask(m: np.ndarray, samples: float) -> np.ndarray:
    k = np.clip(np.rint(np.arange(m.size) - samples).astype(int), 0, m.size - 1)
    return m[k]


def _stories(peak, band, sources) -> list[dict]:
    out = []
    for k, src in enumerate(sources):
        entry = {"story": k + 1, "source": src}
        if src == drift.UNKNOWN or np.isnan(peak[k]):
            entry.update(source=drift.UNKNOWN, peak_idr=None)
        else:
            entry["peak_idr"] = round(float(peak[k]), 6)
            if band is not None and np.isfinite(band[0][k]) and np.isfinite(band[1][k]):
                entry["peak_idr_low"] = round(max(0.0, float(peak[k] + band[0][k])), 6)
                entry["peak_idr_high"] = round(float(peak[k] + band[1][k]), 6)
        out.append(entry)
    return out


def _outvoted(live, cfg) -> dict[int, float]:
    """Index in ``live`` -> outvoted share of the shaking, for the phones to reject.

    A phone that its floor mates outvoted (:mod:`pipeline.consensus`) on more than
    ``drift.max_outvoted_fraction`` of the shaking is not measuring the floor: a
    slide the detector missed, a table sliding under it, or a fake. The consensus
    already drops its disagreeing samples, but the rest are suspect too: a fake sine
    sits inside the tolerance near its zero crossings and would bias the fusion its
    way, sample after sample (bench/sybil.py). It is rejected only where at least
    two of its floor mates stay within the share, so a floor is never emptied by
    its own disagreement (that floor is *contested* instead, :func:`_tag`).
    """
    limit = cfg["drift"]["max_outvoted_fraction"]
    out: dict[int, float] = {}
    for f in {p.floor for p in live}:
        members = [i for i, p in enumerate(live) if p.floor == f]
        bad = [i for i in members if live[i].outvoted_share > limit]
        if bad and len(members) - len(bad) >= 2:
            out.update({i: live[i].outvoted_share for i in bad})
    return out


def _contested_floors(phones, cfg) -> dict[int, int]:
    """Floor -> phones its floor mates outvoted on over ``contested_fraction`` of the
    shaking (those rejected for it included), for floors with at least
    ``contested_min_phones`` of them."""
    params = cfg["tag"]
    counts: dict[int, int] = {}
    for p in phones:
        if p.outvoted_share is not None and p.outvoted_share > params["contested_fraction"]:
            counts[p.floor] = counts.get(p.floor, 0) + 1
    return {f: k for f, k in counts.items() if k >= params["contested_min_phones"]}


def _tag(
    stories: list[dict], structure_type: str, cfg: dict, contested: dict[int, int] | None = None
) -> tuple[str, float | None, str]:
    """The placard, never more definite than the data.

    ``unknown`` when no story could be estimated, when some could not and the
    others' bands do not reach red (a story the data cannot see can only make the
    placard more severe, and red is the most severe), when the 90 % band spans
    green to red, or when the story that sets a non-green placard touches a
    *contested* floor (one where ``contested_min_phones`` phones were outvoted by
    their floor mates on over ``contested_fraction`` of the shaking,
    :func:`_contested_floors`): honest phones on a floor agree, so a floor split
    into camps cannot carry a restrictive placard. A lone dissenter is not a camp:
    it is rejected (:func:`_outvoted`) and the majority measures the floor. So a
    few fake phones can force ``unknown`` but not red (bench/sybil.py).
    Otherwise the most severe tag the 90 % band reaches: a green placard is
    posted only when the whole band is green (the point estimate's tag is in
    the reason). Erring to the more restrictive placard is ATC-20's practice.
    """
    limits = cfg["tag"]["limits"]
    known = [s for s in stories if s["peak_idr"] is not None]
    if not known:
        return "unknown", None, "no story could be estimated"
    max_peak = max(s["peak_idr"] for s in known)
    point = tag_for_drift(max_peak, structure_type, limits)
    lows = [s.get("peak_idr_low", s["peak_idr"]) for s in known]
    highs = [s.get("peak_idr_high", s["peak_idr"]) for s in known]
    tag_low = tag_for_drift(max(lows), structure_type, limits)
    tag_high = tag_for_drift(max(highs), structure_type, limits)
    if len(known) < len(stories) and tag_high != "red":
        return (
            "unknown",
            max_peak,
            "some stories could not be estimated and the others' 90 % bands do not reach red",
        )
    rank = {t: i for i, t in enumerate(TAGS)}
    if rank[tag_high] - rank[tag_low] >= 2:
        return "unknown", max_peak, f"the 90 % band spans {tag_low} to {tag_high}"
    for s, high in zip(known, highs, strict=True):
        floors = {s["story"] - 1, s["story"]} & set(contested or {})
        drives = tag_for_drift(high, structure_type, limits) == tag_high
        if tag_high != "green" and floors and drives:
            f = min(floors)
            return (
                "unknown",
                max_peak,
                f"story {s['story']} would make it {tag_high}, but floor {f} is contested: "
                f"{contested[f]} of its phones disagree with the others through much of the "
                "shaking",
            )
    return (
        tag_high,
        max_peak,
        (
            f"max peak drift {max_peak:.4f} ({point}); 90 % band {tag_low}..{tag_high}; "
            f"placard {tag_high}"
        ),
    )


def _rejections(phones, unreadable):
    out = list(unreadable)
    for p in phones:
        if p.reject_reason is not None:
            out.append((p.floor, p.rec.device_id, p.reject_reason))
    return out


def _phone_provenance(p: _Phone) -> dict:
    entry = {
        "device_id": p.rec.device_id,
        "floor": p.floor,
        "model": p.rec.metadata.model,
        "used": p.reject_reason is None,
        "reason": p.reject_reason,
        "stamps": list(p.stamp_notes),
        "calibration": p.rec.calibration_source,
        "clock_offset_s": round(p.offset_s, 5),
        "clock_offset_sd_s": round(p.offset_sd_s, 5),
        "clock_trusted": p.clock_trusted,
    }
    if p.slip is not None:
        entry["slip"] = {
            "method": p.slip.method,
            "mu_k_estimate": p.slip.mu_k_estimate,
            "slip_fraction": round(float(p.slip.mask.mean()), 4),
        }
    entry.update({k: v for k, v in p.info.items() if not isinstance(v, np.ndarray)})
    return entry


def _unknown_result(building: io.Building, cfg: dict, rejected, reason: str) -> dict:
    n = len(building.story_heights_m)
    return {
        "building_id": building.building_id,
        "event": None,
        "tag": "unknown",
        "max_peak_idr": None,
        "stories": [{"story": k + 1, "peak_idr": None, "source": "unknown"} for k in range(n)],
        "floors": [
            {
                "floor": f,
                "devices_used": [],
                "devices_rejected": [
                    {"device_id": d, "reason": r} for fl, d, r in rejected if fl == f
                ],
                "peak_displacement_m": None,
            }
            for f in range(n + 1)
        ],
        "provenance": {"config": cfg, "tag_reason": reason},
    }


@dataclass(frozen=True)
class OwnRecord:
    """One recording on its own clock, denoised like step 1, ready for a slip method.

    ``own``: the gap-aware uniform record at the nominal rate (t = 0 at the first kept stamp);
    ``denoised_m_s2`` (m, 3): x and y denoised (MODWPT), z as resampled; ``pre_event``: the
    still window's slice; ``row_index`` (n,): every input row's nearest grid sample;
    ``kept_rows`` / ``kept_time_s``: the rows the stamp cleaning kept and their own-clock
    times (s, increasing).
    """

    own: resample.UniformRecord
    denoised_m_s2: np.ndarray
    pre_event: slice
    row_index: np.ndarray
    kept_rows: np.ndarray
    kept_time_s: np.ndarray


def own_record(recording: io.PhoneRecording) -> OwnRecord:
    """Clean, resample on the phone's own clock and denoise x, y (chain steps 0-1, one phone).

    Raises ValueError, naming the device, when the first seconds hold no stillness to
    measure the noise (CONTRACT §1) or the sensor is stuck.
    """
    cfg = merge_config()
    fs = float(recording.metadata.nominal_rate_hz)
    clean = resample.clean_stamps(recording.time_s, fs)
    t0 = float(clean.time_s[0])
    own = resample.resample_uniform(
        clean.time_s - t0,
        np.asarray(recording.acc_m_s2)[clean.kept],
        fs,
        t0_s=0.0,
        max_gap_periods=cfg["stamps"]["max_gap_periods"],
    )
    pre = _pre_event_slice(own, cfg)
    acc = np.array(own.acc_m_s2)
    if acc[pre].shape[0] < 2 or np.mean(own.valid[pre]) < 0.8:
        raise ValueError(
            f"{recording.device_id}: no pre-event stillness in the first "
            f"{cfg['pre_event']['end_s']} s to measure the noise (CONTRACT §1 asks for >= 10 s)"
        )
    sigma = np.nanstd(acc[pre], axis=0)
    if not np.all(sigma[:2] > 0):
        raise ValueError(f"{recording.device_id}: pre-event record is constant (sensor stuck)")
    for axis in (0, 1):
        acc[:, axis] = denoise_modwpt(acc[:, axis], fs, noise_sigma_m_s2=float(sigma[axis]))
    row_index = resample.grid_index(own, clean.row_time_s - t0)
    return OwnRecord(own, acc, pre, row_index, np.asarray(clean.kept), clean.time_s - t0)


def slip_mask_rows(
    recording: io.PhoneRecording, *, method: str = "lstm", **params: object
) -> np.ndarray:
    """CONTRACT §6: one 0/1 sliding flag per input row, in input order.

    The recording goes through :func:`own_record`, the slip method (``params`` are its
    parameters, e.g. ``mu_k`` for ``"threshold"``) runs on that grid, and
    every input row takes the flag of its nearest grid sample (rows inside gaps, where no
    grid sample holds data, are 0).
    """
    rec = own_record(recording)
    result = slip.detect_slip(
        rec.denoised_m_s2,
        rec.own.fs,
        method=method,
        pre_event=rec.pre_event,
        denoise=_identity,
        **params,
    )
    index = rec.row_index
    return (result.mask[index] & rec.own.valid[index]).astype(np.int8)
