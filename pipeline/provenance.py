"""The assessment's result (CONTRACT §3) and its ``provenance``, assembled in one place."""

from __future__ import annotations

import contextlib
import math
import time

import numpy as np

from pipeline import drift, io, shear
from pipeline.state import PhoneState
from pipeline.uncertainty import Band


class StepClock:
    """Wall seconds spent per step (``provenance.timings_s``; bench/chain reads them)."""

    def __init__(self) -> None:
        self._totals: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, step: str):
        started = time.perf_counter()
        try:
            yield
        finally:
            self._totals[step] = self._totals.get(step, 0.0) + time.perf_counter() - started

    def totals(self) -> dict[str, float]:
        return {step: round(s, 4) for step, s in self._totals.items()}


Rejection = tuple[int, str, str]
"""(floor, device id, reason) of a phone the chain did not use."""


def rejections(phones: list[PhoneState], unreadable: list[Rejection]) -> list[Rejection]:
    """Every phone not used: the reader's rejections, then the chain's."""
    return list(unreadable) + [
        (p.floor, p.device_id, p.reject_reason) for p in phones if not p.live
    ]


def stories(peak: np.ndarray, band: Band | None, sources: tuple[str, ...]) -> list[dict]:
    """CONTRACT §3 story entries: peak IDR and the band's edges where known."""
    out = []
    for k, src in enumerate(sources):
        entry: dict = {"story": k + 1, "source": src}
        if src == drift.UNKNOWN or np.isnan(peak[k]):
            entry.update(source=drift.UNKNOWN, peak_idr=None)
        else:
            entry["peak_idr"] = round(float(peak[k]), 6)
            if band is not None and np.isfinite(band.low[k]) and np.isfinite(band.high[k]):
                entry["peak_idr_low"] = round(max(0.0, float(peak[k] + band.low[k])), 6)
                entry["peak_idr_high"] = round(float(peak[k] + band.high[k]), 6)
        out.append(entry)
    return out


def add_axes(stories: list[dict], peaks: list[np.ndarray]) -> None:
    """CONTRACT §3's optional ``peak_idr_axes`` of each estimated story: the peaks along
    the building's x and y axes (``peaks``, (stories,) each)."""
    for k, entry in enumerate(stories):
        if entry.get("peak_idr") is not None and all(np.isfinite(p[k]) for p in peaks):
            entry["peak_idr_axes"] = {
                name: round(float(p[k]), 6) for name, p in zip("xy", peaks, strict=False)
            }


def per_axis(plans: list, restored: list[shear.Restored | None]) -> dict:
    """Steps 5-6's choices (high-pass corner, step 6a's filter, step 5b's restoration):
    for one axis as they are; for the building's two axes the x axis's under the same keys
    and both under ``axes``."""

    def one(plan, rest) -> dict:
        return {
            "highpass_corner_hz": None if plan.corner_hz is None else round(plan.corner_hz, 4),
            "height_filter": None if plan.height is None else plan.height.provenance(),
            "low_band_restored": restoration(rest),
        }

    entries = [one(p, r) for p, r in zip(plans, restored, strict=True)]
    out = dict(entries[0])
    if len(entries) > 1:
        out["axes"] = dict(zip("xy", entries, strict=False))
    return out


def floors(
    phones: list[PhoneState],
    rejected: list[Rejection],
    floor_disp_m: list[np.ndarray] | None,
    n_floors: int,
) -> list[dict]:
    """CONTRACT §3 floor entries: devices used and rejected, peak displacement (the length
    of the horizontal vector whose components ``floor_disp_m`` holds)."""
    out = []
    for f in range(n_floors):
        peak = None
        if floor_disp_m is not None:
            pk = drift.peak_length([d[:, f] for d in floor_disp_m])
            peak = None if np.isnan(pk) else round(float(pk), 5)
        out.append(
            {
                "floor": f,
                "devices_used": [p.device_id for p in phones if p.floor == f and p.live],
                "devices_rejected": [
                    {"device_id": d, "reason": r} for fl, d, r in rejected if fl == f
                ],
                "peak_displacement_m": peak,
            }
        )
    return out


def phone(p: PhoneState) -> dict:
    """One phone's provenance: used or why not, stamps, calibration, clock, slip, noise."""
    clock = p.clock
    entry: dict = {
        "device_id": p.device_id,
        "floor": p.floor,
        "model": p.recording.metadata.model,
        "used": p.live,
        "reason": p.reject_reason,
        "stamps": [] if p.grid is None else list(p.grid.stamp_notes),
        "calibration": p.recording.calibration_source,
        "clock_offset_s": round(clock.offset_s, 5),
        "clock_offset_sd_s": round(clock.offset_sd_s, 5),
        "clock_trusted": clock.trusted,
    }
    if p.slip is not None:
        entry["slip"] = {
            "method": p.slip.method,
            "mu_k_estimate": p.slip.mu_k_estimate,
            "slip_fraction": round(float(p.slip.mask.mean()), 4),
        }
    entry.update(orientation(p))
    if p.grid is not None:
        entry["noise_rms_m_s2"] = [round(float(s), 5) for s in p.grid.noise_sigma_m_s2]
        if p.grid.pre_event is None:  # its record starts shaking: an upload from its trigger
            entry["stillness_from"] = p.grid.still_source
    optional = {
        "sync": clock.note,
        "sync_reanchored_s": clock.reanchored_s,
        "modal_delay_s": clock.modal_delay_s,
        "consensus_rejected_fraction": p.consensus_rejected_fraction,
        "usable_fraction_in_window": p.usable_fraction_in_window,
    }
    entry.update({k: v for k, v in optional.items() if v is not None})
    return entry


def orientation(p: PhoneState) -> dict:
    """The phone's tilt and heading in the building frame with their sd, degrees, and
    where the heading came from (empty along x alone, CONTRACT v1's world)."""
    if p.leveling is None:
        return {}
    lev = p.leveling
    entry = {
        "tilt_deg": round(math.degrees(lev.tilt_rad), 3),
        "tilt_sd_deg": round(math.degrees(lev.tilt_sd_rad), 4),
        "heading_deg": None,
        "heading_sd_deg": None,
    }
    if p.moved is not None:
        entry["moved"] = p.moved
    o = p.orientation
    if o is not None and o.heading_rad is not None:
        entry["heading_deg"] = round(math.degrees(o.heading_rad) % 360.0, 3)
        if o.heading_sd_rad is not None:
            entry["heading_sd_deg"] = round(math.degrees(o.heading_sd_rad), 3)
        entry["heading_source"] = o.source
    return entry


def restoration(restored: shear.Restored | None) -> list[dict] | None:
    """Step 5b per story: applied or not, the fit's r2, flow intervals, apparent ductility."""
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


def _rounded(x: float, digits: int = 4) -> float | None:
    return None if np.isnan(x) else round(float(x), digits)


def unknown_result(
    building: io.Building, config: dict, rejected: list[Rejection], reason: str
) -> dict:
    """The result when the chain cannot reach a story estimate at all."""
    n = len(building.story_heights_m)
    return {
        "building_id": building.building_id,
        "event": None,
        "tag": "unknown",
        "max_peak_idr": None,
        "stories": [{"story": k + 1, "peak_idr": None, "source": "unknown"} for k in range(n)],
        "floors": floors([], rejected, None, n + 1),
        "provenance": {"config": config, "tag_reason": reason},
    }
