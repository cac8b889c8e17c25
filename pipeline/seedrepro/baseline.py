"""The conventional baseline: what a strong-motion analyst would do with the phones.

This is the yardstick the assessment chain is measured against (bench/assess.py),
not a step of the chain. It treats the phones as a strong-motion analyst treats a
set of accelerographs, with none of the chain's phone-specific care (no clock
correction, no denoising, no slip detection, no Kalman fusion, no ZUPT):

1. every phone is put on one common epoch grid *on its own stamps* (cleaned of
   repeats and bursts by :func:`pipeline.resample.clean_stamps`, interpolated
   by :func:`pipeline.resample.resample_uniform`; gaps stay missing);
2. per floor, the x axes of all its phones, each less its own mean, are
   averaged (NaN-aware). Removing each phone's mean first is the analyst's
   per-instrument baseline correction; without it a phone's bias (about
   0.1 m/s^2) would step the average wherever another phone has a gap;
3. the mean is removed again, the record padded with zeros and an acausal
   4th-order Butterworth high-pass at 0.1 Hz applied (``sosfiltfilt``, the
   usual strong-motion processing; Boore 2005, Boore and Bommer 2005);
4. the padded acceleration is integrated twice (cumulative trapezoid) to
   displacement;
5. story k's drift ratio is (u_k - u_{k-1}) / h_k (CONTRACT §2), its peak the
   largest |drift| over the record; a story touching a floor without phones is
   ``unknown``.

The result has the JSON shape of the chain's (CONTRACT §3), tagged by
:func:`pipeline.tagging.tag_for_drift`, with the chain's rule that a missing
story is never read as 0: with an unknown story the tag is ``unknown`` unless
the known stories already reach red.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import cumulative_trapezoid
from scipy.signal import butter, sosfiltfilt

from pipeline import io, resample
from pipeline.arrays import fill_gaps
from pipeline.tagging import tag_for_drift
from pipeline.times import iso_utc

__all__ = [
    "BUTTERWORTH_ORDER",
    "DEFAULT_HIGHPASS_HZ",
    "acc_to_displacement",
    "assess_baseline",
    "highpass_acausal",
    "zero_pad_s",
]

DEFAULT_HIGHPASS_HZ = 0.1
"""High-pass corner, Hz: a common choice for records of moderate events."""

BUTTERWORTH_ORDER = 4
"""Order of the Butterworth high-pass (run forward and backward: zero phase)."""

MAX_GAP_PERIODS = 2.0
"""Gaps longer than this many of the phone's own periods stay missing."""

ARIAS_BOUNDS = (0.05, 0.95)
"""The event is the 5-95 % span of the Arias intensity summed over the instrumented floors."""


def _butterworth_highpass(fs: float, highpass_hz: float, order: int) -> np.ndarray:
    if not (math.isfinite(fs) and fs > 0):
        raise ValueError(f"fs must be a positive rate in Hz, got {fs}.")
    if not (math.isfinite(highpass_hz) and 0 < highpass_hz < fs / 2):
        raise ValueError(
            f"highpass_hz must lie between 0 and the Nyquist frequency {fs / 2} Hz, "
            f"got {highpass_hz}."
        )
    if int(order) != order or order < 1:
        raise ValueError(f"order must be a whole number >= 1, got {order!r}.")
    return butter(int(order), highpass_hz, btype="highpass", fs=fs, output="sos")


def highpass_acausal(
    x: np.ndarray,
    fs: float,
    *,
    highpass_hz: float = DEFAULT_HIGHPASS_HZ,
    order: int = BUTTERWORTH_ORDER,
) -> np.ndarray:
    """Zero-phase Butterworth high-pass of ``x`` along axis 0 (``sosfiltfilt``).

    ``fs`` and ``highpass_hz`` in Hz; ``order`` is the order of the filter run
    once in each direction. The edges get scipy's default odd extension, which
    suits a series that does not start and end at rest (a displacement);
    :func:`acc_to_displacement` zero-pads instead. Returns a new array in the
    units of ``x``.
    """
    sos = _butterworth_highpass(fs, highpass_hz, order)
    return sosfiltfilt(sos, np.asarray(x, dtype=float), axis=0)


def zero_pad_s(highpass_hz: float, order: int = BUTTERWORTH_ORDER) -> float:
    """Zeros added at each end before an acausal high-pass, s: 1.5 order / corner.

    Boore (2005, BSSA 95(2)) gives 1.5 n / f_c as the total padding an acausal
    Butterworth of order n needs so that its response is not cut off; putting
    that much at each end is on the safe side.
    """
    return 1.5 * order / highpass_hz


def acc_to_displacement(
    acc_m_s2: np.ndarray,
    fs: float,
    *,
    highpass_hz: float = DEFAULT_HIGHPASS_HZ,
    order: int = BUTTERWORTH_ORDER,
) -> np.ndarray:
    """Displacement (m) from a uniformly sampled acceleration (m/s^2), the analyst's way.

    Along axis 0: remove the mean, pad :func:`zero_pad_s` of zeros at each end,
    apply the acausal Butterworth high-pass, integrate the padded record twice
    by the cumulative trapezoid from rest (the filtered record starts before
    the data: Boore 2005), and return the span of the input. Without the pads
    the filter starts from the first noisy sample and its transient, integrated
    twice, adds metres of drift. ``acc_m_s2`` must be finite (fill gaps
    first); it is not modified.
    """
    acc = np.asarray(acc_m_s2, dtype=float)
    if acc.ndim not in (1, 2) or acc.shape[0] < 2:
        raise ValueError(f"acc_m_s2 must be (n,) or (n, c) with n >= 2, got shape {acc.shape}.")
    if not np.all(np.isfinite(acc)):
        raise ValueError("acc_m_s2 holds NaN or infinite samples; fill gaps first.")
    sos = _butterworth_highpass(fs, highpass_hz, order)
    n_pad = math.ceil(zero_pad_s(highpass_hz, order) * fs)
    pad = [(n_pad, n_pad)] + [(0, 0)] * (acc.ndim - 1)
    padded = np.pad(acc - acc.mean(axis=0), pad)
    filtered = sosfiltfilt(sos, padded, axis=0, padtype=None)
    vel = cumulative_trapezoid(filtered, dx=1.0 / fs, axis=0, initial=0.0)
    disp = cumulative_trapezoid(vel, dx=1.0 / fs, axis=0, initial=0.0)
    return disp[n_pad : n_pad + acc.shape[0]]


def _on_common_grid(
    rec: io.PhoneRecording, t0_s: float, n: int, fs: float
) -> tuple[np.ndarray | None, tuple[str, ...], str | None]:
    """The phone's x axis less its mean on ``t0_s + k / fs`` (NaN outside it and in gaps).

    Returns (x or None, the stamp-cleaning notes, the reason it failed or None).
    """
    meta = rec.metadata
    try:
        clean = resample.clean_stamps(rec.time_s, meta.nominal_rate_hz)
        # Relative times: epoch seconds keep only ~0.2 us of resolution.
        t = clean.time_s - t0_s
        gap = MAX_GAP_PERIODS * max(1.0, fs / meta.nominal_rate_hz)
        own = resample.resample_uniform(
            t,
            np.asarray(rec.acc_m_s2)[clean.kept, 0],
            fs,
            t0_s=math.ceil(t[0] * fs) / fs,
            max_gap_periods=gap,
        )
    except ValueError as exc:
        return None, (), f"bad timestamps: {exc}"
    x = np.full(n, np.nan)
    first = round(own.t0_s * fs)
    stop = min(n, first + own.n_samples)
    if stop > first:
        x[first:stop] = own.acc_m_s2[: stop - first]
    if not np.any(np.isfinite(x)):
        return None, clean.notes, "no samples on the common grid"
    return x - np.nanmean(x), clean.notes, None


def _event(acc_m_s2: np.ndarray, t0_s: float, fs: float) -> dict[str, str]:
    """5-95 % of the Arias intensity summed over the floors' accelerations (n, c)."""
    energy = np.cumsum(np.sum(acc_m_s2**2, axis=1))
    if energy[-1] <= 0:
        return {"start": iso_utc(t0_s), "end": iso_utc(t0_s + (acc_m_s2.size - 1) / fs)}
    energy /= energy[-1]
    k0, k1 = np.searchsorted(energy, ARIAS_BOUNDS)
    return {"start": iso_utc(t0_s + k0 / fs), "end": iso_utc(t0_s + k1 / fs)}


def assess_baseline(
    reading: io.FolderReading, *, highpass_hz: float = DEFAULT_HIGHPASS_HZ, fs: float = 200.0
) -> dict:
    """The conventional assessment of one building (CONTRACT §3 plus ``provenance``).

    ``reading`` comes from :func:`pipeline.io.read_folder`; ``fs`` (Hz) is the
    common grid's rate and ``highpass_hz`` (Hz) the Butterworth corner. See the
    module docstring for the steps. A phone whose stamps cannot be cleaned is
    rejected with the reason; a floor left without phones makes its stories
    unknown.
    """
    if not (math.isfinite(fs) and fs > 0):
        raise ValueError(f"fs must be a positive rate in Hz, got {fs}.")
    building = reading.building
    heights = np.asarray(building.story_heights_m, dtype=float)
    n_floors = heights.size + 1
    recs = reading.recordings
    rejected = reading.rejections()
    config = {
        "method": "conventional",
        "fs_hz": fs,
        "highpass_hz": highpass_hz,
        "butterworth_order": BUTTERWORTH_ORDER,
    }

    # The common grid spans every phone's stamps as written (the union), on whole grid steps.
    t0_s = math.floor(min((float(np.min(r.time_s)) for r in recs), default=0.0) * fs) / fs
    t_end = max((float(np.max(r.time_s)) for r in recs), default=t0_s)
    n = math.floor((t_end - t0_s) * fs) + 1

    per_floor: dict[int, list[np.ndarray]] = {f: [] for f in range(n_floors)}
    used: dict[int, list[str]] = {f: [] for f in range(n_floors)}
    phones_prov = []
    for rec in recs:
        x, notes, reason = _on_common_grid(rec, t0_s, n, fs)
        floor = rec.metadata.floor
        phones_prov.append(
            {
                "device_id": rec.device_id,
                "floor": floor,
                "used": reason is None,
                "reason": reason,
                "stamps": list(notes),
            }
        )
        if reason is None:
            per_floor[floor].append(x)
            used[floor].append(rec.device_id)
        else:
            rejected.append((floor, rec.device_id, reason))

    disp = np.full((n, n_floors), np.nan)
    floor_acc = {}
    for f, xs in per_floor.items():
        if not xs:
            continue
        stack = np.column_stack(xs)
        counts = np.isfinite(stack).sum(axis=1)
        mean = np.where(counts > 0, np.nansum(stack, axis=1) / np.maximum(counts, 1), np.nan)
        # Remove the mean of the samples held, then fill: zero outside, lines across gaps.
        mean = fill_gaps(mean - np.nanmean(mean), edges="zero")
        floor_acc[f] = mean
        disp[:, f] = acc_to_displacement(mean, fs, highpass_hz=highpass_hz)

    stories = []
    for k in range(heights.size):
        if np.isnan(disp[0, k]) or np.isnan(disp[0, k + 1]):
            stories.append({"story": k + 1, "peak_idr": None, "source": "unknown"})
            continue
        peak = float(np.max(np.abs(disp[:, k + 1] - disp[:, k]))) / heights[k]
        stories.append({"story": k + 1, "peak_idr": round(float(peak), 6), "source": "measured"})

    known = [s["peak_idr"] for s in stories if s["peak_idr"] is not None]
    max_peak = max(known) if known else None
    tag = tag_for_drift(max_peak, building.structure_type)
    if max_peak is None:
        tag_reason = "no story could be estimated"
    elif len(known) < len(stories) and tag != "red":
        tag, tag_reason = "unknown", "some stories have no phones and the others do not reach red"
    else:
        tag_reason = f"max peak drift {max_peak:.4f} ({tag})"

    floors_out = []
    for f in range(n_floors):
        peak_disp = None if np.isnan(disp[0, f]) else round(float(np.max(np.abs(disp[:, f]))), 5)
        floors_out.append(
            {
                "floor": f,
                "devices_used": used[f],
                "devices_rejected": [
                    {"device_id": d, "reason": r} for fl, d, r in rejected if fl == f
                ],
                "peak_displacement_m": peak_disp,
            }
        )
    event = _event(np.column_stack(list(floor_acc.values())), t0_s, fs) if floor_acc else None
    return {
        "building_id": building.building_id,
        "event": event,
        "tag": tag,
        "max_peak_idr": max_peak,
        "stories": stories,
        "floors": floors_out,
        "provenance": {
            "config": config,
            "tag_reason": tag_reason,
            "phones": phones_prov,
            "unreadable": [{"stem": s, "reason": r} for s, r in reading.failures],
        },
    }
