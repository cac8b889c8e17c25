"""The assessment's result (CONTRACT §3) and its ``provenance``, assembled in one place."""

from __future__ import annotations

import contextlib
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


def floors(
    phones: list[PhoneState],
    rejected: list[Rejection],
    floor_disp_m: np.ndarray | None,
    n_floors: int,
) -> list[dict]:
    """CONTRACT §3 floor entries: devices used and rejected, peak displacement."""
    out = []
    for f in range(n_floors):
        peak = None
        if floor_disp_m is not None:
            pk = drift.peak_abs(floor_disp_m[:, f])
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
