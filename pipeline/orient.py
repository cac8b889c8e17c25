"""The chain's orientation step: every phone leveled and turned into one building frame.

CONTRACT §1 (v2) promises nothing about how a phone lies. Each phone is

1. leveled from its still samples (:func:`level_grid`; any tilt, a phone upright in a
   holder included: :func:`pipeline.orientation.level_from_still`), before step 1, so
   the denoising and the slip detection see the horizontal plane;
2. turned about the vertical into one building frame (:func:`orient_phones`), after
   the slip detection (its sliding samples are left out), at :data:`ORIENT_FS_HZ`. The
   phones' clocks are not yet known here (step 2 comes after), so floor mates are first
   put on one time base by the lag that maximises the magnitude of their complex
   cross-correlation: with ``z = a_x + i a_y`` a phone turned by ``theta`` reads
   ``e^(-i theta) Z`` of the floor's motion ``Z``, so ``|sum z_p(t + tau) conj(z_q(t))|``
   does not depend on either heading and peaks at the clocks' difference (whitened,
   with the NTP clocks as tie-breaker: :func:`_lag`); each floor's time base is its
   phones' median clock. :func:`pipeline.headings.building_headings` then gives the
   headings and their sd on that common time base: floor mates against each other,
   each floor against the next one down, the compasses as priors.

A phone whose heading the data cannot give (no floor mate or neighbouring floor it
agrees with, and no compass to fall back on within ``orient.max_heading_sd_deg``) is
rejected with the reason, never used at a guessed heading.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy import signal
from scipy.ndimage import binary_dilation

from pipeline import integrate
from pipeline.config import ChainConfig
from pipeline.filters import butter_sos
from pipeline.headings import BuildingHeadings, HeadingInput, HeadingSettings, building_headings
from pipeline.orientation import (
    Leveling,
    band_pass_horizontal,
    level_from_still,
    rotate_horizontal,
)
from pipeline.preprocess import OwnGrid, PreparedPhone

__all__ = [
    "Alignment",
    "Leveled",
    "PhoneOrientation",
    "level_grid",
    "orient_phones",
    "turned",
]


@dataclass(frozen=True)
class PhoneOrientation:
    """One phone's pose: its ``leveling``; ``heading_rad`` (building frame) and its sd
    relative to the frame's reference phone, None where not determined; ``source`` of the
    heading (``"data"``, ``"data+compass"``, ``"compass"``); ``reason`` it is not used."""

    leveling: Leveling
    heading_rad: float | None = None
    heading_sd_rad: float | None = None
    source: str | None = None
    reason: str | None = None


@dataclass(frozen=True)
class Alignment:
    """The building frame (``frame``, ``reference_device``, ``offset_sd_rad``,
    ``frame_reason``: :class:`pipeline.headings.BuildingHeadings`), the first mode the
    quasi-static band was set from, and each phone's lag (s) on the common time base."""

    frame: str
    reference_device: str | None
    offset_sd_rad: float
    frame_reason: str | None
    first_mode_hz: float | None
    lags_s: dict[str, float]

    def provenance(self) -> dict:
        return {
            "frame": self.frame,
            "reference_device": self.reference_device,
            "frame_sd_deg": round(math.degrees(self.offset_sd_rad), 2),
            "frame_reason": self.frame_reason,
            "first_mode_hz": None if self.first_mode_hz is None else round(self.first_mode_hz, 3),
        }


# --------------------------------------------------------------------------- leveling


MOVED_DEG = 10.0
"""A phone whose gravity direction, averaged over :data:`MOVED_AVERAGE_S`, leaves its
leveling's by more than this for :data:`MOVED_MIN_S` was picked up or turned over."""
MOVED_AVERAGE_S = 2.0
MOVED_MIN_S = 2.0


@dataclass(frozen=True)
class Leveled:
    """:func:`level_grid`'s result: the leveled ``grid``, its ``leveling`` and, for a phone
    moved during the recording, ``moved`` saying from when its samples are left out."""

    grid: OwnGrid
    leveling: Leveling
    moved: str | None = None


def level_grid(grid: OwnGrid) -> Leveled:
    """The phone's own record and stillness in its leveled frame (x, y horizontal, z up,
    gravity kept), with its still mean and sd measured again; and the leveling.

    A phone picked up, turned over or carried off during the recording (CONTRACT §1)
    is seen in its gravity direction: where its average over :data:`MOVED_AVERAGE_S`
    leaves the leveling's by over :data:`MOVED_DEG` for :data:`MOVED_MIN_S` (shaking
    tilts it by a degree or two at most), its record from then on is left out (marked
    invalid): its heading after being put down is not the one the data gave before.
    A phone turned in its own plane without being lifted keeps its gravity and is not
    seen here."""
    still = grid.still_m_s2[np.isfinite(grid.still_m_s2).all(axis=1)]
    leveling = level_from_still(still)
    own = grid.own
    moved_from = _moved_from(own.acc_m_s2, own.valid, leveling, own.fs)
    note = None
    acc = own.acc_m_s2 @ leveling.rotation.T
    valid = own.valid
    if moved_from is not None:
        valid = valid.copy()
        valid[moved_from:] = False
        acc[moved_from:] = np.nan
        valid.setflags(write=False)
        note = (
            f"moved at {moved_from / own.fs:.1f} s into its record (its gravity turned by "
            f"over {MOVED_DEG:g} deg): the record from then on is left out"
        )
    acc.setflags(write=False)
    still_leveled = grid.still_m_s2 @ leveling.rotation.T
    leveled = replace(
        grid,
        own=replace(own, acc_m_s2=acc, valid=valid),
        still_m_s2=still_leveled,
        pre_mean_m_s2=np.nanmean(still_leveled, axis=0),
        noise_sigma_m_s2=np.nanstd(still_leveled, axis=0),
    )
    return Leveled(leveled, leveling, note)


def _moved_from(acc: np.ndarray, valid: np.ndarray, leveling: Leveling, fs: float) -> int | None:
    """The first sample (less the averaging window) of the first run of
    :data:`MOVED_MIN_S` in which the averaged gravity direction is over :data:`MOVED_DEG`
    from the leveling's; None when there is none."""
    width = max(1, round(MOVED_AVERAGE_S * fs))
    held = valid & np.isfinite(acc).all(axis=1)
    kernel = np.ones(width)
    count = np.convolve(held.astype(float), kernel, mode="same")
    mean = (
        np.column_stack(
            [np.convolve(np.where(held, acc[:, c], 0.0), kernel, mode="same") for c in range(3)]
        )
        / np.maximum(count, 1.0)[:, None]
    )
    up = leveling.rotation[2]  # the phone-frame direction of the leveled vertical
    norm = np.linalg.norm(mean, axis=1)
    cos = np.where(norm > 0, mean @ up / np.maximum(norm, 1e-12), 1.0)
    away = (cos < math.cos(math.radians(MOVED_DEG))) & (count >= 0.8 * width)
    run = max(1, round(MOVED_MIN_S * fs))
    if away.sum() < run:
        return None
    sustained = np.convolve(away.astype(float), np.ones(run), mode="valid") >= run
    if not sustained.any():
        return None
    return max(0, int(np.argmax(sustained)) - width // 2)


# --------------------------------------------------------------------------- turning


def turned(phone: PreparedPhone, angle_rad: float) -> PreparedPhone:
    """``phone`` with its horizontal pair (x, y) turned counterclockwise by ``angle_rad``:
    with the phone's heading, its record along the building's x and y; with the heading
    less pi/2, along y (as column 0) and -x."""
    if angle_rad == 0.0:
        return phone

    def turn(a: np.ndarray) -> np.ndarray:
        out = np.array(a, dtype=float)
        out[..., :2] = rotate_horizontal(np.atleast_2d(a[..., :2]), angle_rad).reshape(
            a[..., :2].shape
        )
        return out

    grid = replace(phone.grid, pre_mean_m_s2=turn(phone.grid.pre_mean_m_s2))
    return PreparedPhone(
        grid=grid,
        denoised_m_s2=turn(phone.denoised_m_s2),
        still_denoised_m_s2=turn(phone.still_denoised_m_s2),
    )


# --------------------------------------------------------------------------- headings


FLOOR_LAG_BAND_HZ = (0.2, 10.0)
"""Where floor mates' records are cross-correlated for their lag (both follow the floor)."""


def orient_phones(
    phones: list[PreparedPhone],
    levelings: list[Leveling],
    device_ids: list[str],
    floors: list[int],
    slip_masks: list[np.ndarray],
    compass_deg: list[float | None],
    axes_azimuth_deg: float | None,
    fs: float,
    cfg: ChainConfig,
) -> tuple[list[PhoneOrientation], Alignment]:
    """Every phone's heading in one building frame (module docstring), with its sd.

    ``phones`` leveled and through step 1, on their own clocks (grid rate ``fs``, times on
    multiples of 1/fs after the building epoch); ``slip_masks`` their step 3 masks;
    ``compass_deg`` their ``heading_deg`` (CONTRACT §1) or None.
    """
    settings = cfg.orient
    start = [round(p.own.t0_s * fs) for p in phones]
    k0 = min(start)
    n = max(s + p.own.n_samples for s, p in zip(start, phones, strict=True)) - k0
    records, weights = [], []
    for p, s, mask in zip(phones, start, slip_masks, strict=True):
        h = p.denoised_m_s2[:, :2] - p.grid.pre_mean_m_s2[:2]
        ok = p.own.valid & np.isfinite(h).all(axis=1)
        ok &= ~binary_dilation(mask, iterations=max(1, round(0.05 * fs)))
        rec = np.zeros((n, 2))
        w = np.zeros(n)
        rec[s - k0 : s - k0 + h.shape[0]] = np.where(ok[:, None], h, 0.0)
        w[s - k0 : s - k0 + h.shape[0]] = ok
        records.append(rec)
        weights.append(w)
    records, weights, fs = _decimated(records, weights, fs)

    max_lag = round(cfg.sync.max_offset_s * fs)
    by_floor: dict[int, list[int]] = {}
    for i, f in enumerate(floors):
        by_floor.setdefault(f, []).append(i)
    floor_band = [
        _complex(band_pass_horizontal(r, fs, FLOOR_LAG_BAND_HZ), w)
        for r, w in zip(records, weights, strict=True)
    ]
    lags = np.zeros(len(phones))  # samples, each phone against its floor's reference
    refs: dict[int, int] = {}
    for f, members in by_floor.items():
        refs[f], floor_lags = _floor_lags(members, floor_band, max_lag, fs, cfg.sync.ntp_sd_s)
        for i, lag in floor_lags.items():
            lags[i] = lag

    first_mode = _first_mode_hz(records, floors, refs, fs)
    heading_settings = HeadingSettings(
        compass_sd_deg=settings.compass_sd_deg, max_sd_deg=settings.max_heading_sd_deg
    )
    # floors on one time base by their phones' own clocks: most are NTP-synced, so a
    # floor's median lag against its reference is where its reference's clock is off
    for members in by_floor.values():
        shift = float(np.median([lags[i] for i in members]))
        for i in members:
            lags[i] -= shift
    inputs = []
    for i in range(len(phones)):
        shifted = np.column_stack([_advance(records[i][:, c], lags[i]) for c in (0, 1)])
        w = np.clip(_advance(weights[i], lags[i]), 0.0, 1.0)
        w[w < 1.0] = 0.0
        inputs.append(
            HeadingInput(
                device_id=device_ids[i],
                floor=floors[i],
                horizontal_m_s2=shifted,
                weights=w,
                heading_deg=compass_deg[i],
                leveling=levelings[i],
            )
        )
    solved = building_headings(
        inputs,
        fs,
        first_mode_hz=first_mode if first_mode is not None else 1.0,
        axes_azimuth_deg=axes_azimuth_deg,
        settings=heading_settings,
        references={f: device_ids[r] for f, r in refs.items()},
    )
    return _orientations(solved, levelings, device_ids), Alignment(
        frame=solved.frame,
        reference_device=solved.reference_device,
        offset_sd_rad=solved.offset_sd_rad,
        frame_reason=solved.frame_reason,
        first_mode_hz=first_mode,
        lags_s={d: round(float(lag / fs), 4) for d, lag in zip(device_ids, lags, strict=True)},
    )


ORIENT_FS_HZ = 50.0
"""The rate the orientation step works at: its bands end at 10 Hz."""


def _decimated(
    records: list[np.ndarray], weights: list[np.ndarray], fs: float
) -> tuple[list[np.ndarray], list[np.ndarray], float]:
    """The records low-passed (zero phase, under 0.4 of the new rate) and kept every
    ``fs / ORIENT_FS_HZ``-th sample, a sample's weight the least over the ones it stands
    for; the new rate."""
    q = max(1, math.floor(fs / ORIENT_FS_HZ))
    if q == 1:
        return records, weights, fs
    rate = fs / q
    sos = butter_sos(4, 0.4 * rate, btype="lowpass", fs=fs)
    m = records[0].shape[0] // q
    out_r = [signal.sosfiltfilt(sos, r, axis=0)[: m * q : q] for r in records]
    out_w = [w[: m * q].reshape(m, q).min(axis=1) for w in weights]
    return out_r, out_w, rate


def _floor_lags(
    members: list[int], records: list[np.ndarray], max_lag: int, fs: float, clock_sd_s: float
) -> tuple[int, dict[int, float]]:
    """A floor's reference phone and every member's lag against it (samples). The reference
    is the phone that agrees best with its floor mates (the sum of its whitened
    correlation peaks, :func:`_lag`), so a phone sliding unnoticed, loud as it is, is not
    the one the others are placed by; each phone is placed through its most confident
    link to the phones already placed, so one bad pair does not misplace it."""
    if len(members) == 1:
        return members[0], {members[0]: 0.0}
    pair: dict[tuple[int, int], tuple[float, float]] = {}
    for a, i in enumerate(members):
        for j in members[a + 1 :]:
            pair[i, j] = _lag(records[i], records[j], max_lag, fs, clock_sd_s)
    score = {i: sum(v[1] for k, v in pair.items() if i in k) for i in members}
    ref = max(members, key=lambda i: score[i])

    def link(i: int, j: int) -> tuple[float, float]:  # i's lag against j, and its score
        return pair[i, j] if (i, j) in pair else (-pair[j, i][0], pair[j, i][1])

    # each phone is placed through its most confident link to a placed one (Prim's tree)
    lags = {ref: 0.0}
    while len(lags) < len(members):
        i, j = max(
            ((i, j) for i in members if i not in lags for j in lags), key=lambda e: link(*e)[1]
        )
        lags[i] = lags[j] + link(i, j)[0]
    return ref, lags


def _orientations(
    solved: BuildingHeadings, levelings: list[Leveling], device_ids: list[str]
) -> list[PhoneOrientation]:
    out = []
    for device, leveling in zip(device_ids, levelings, strict=True):
        h = solved.of(device)
        reason = h.reason
        if h.heading_rad is None and reason is None:
            reason = "heading undetermined"
        out.append(
            PhoneOrientation(
                leveling=leveling,
                heading_rad=h.heading_rad,
                heading_sd_rad=h.sd_rad,
                source=h.source,
                reason=None if reason is None else f"heading not usable: {reason}",
            )
        )
    return out


def _complex(horizontal: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The weighted horizontal record as one complex series ``w (a_x + i a_y)``."""
    return weights * (horizontal[:, 0] + 1j * horizontal[:, 1])


SCOT_SMOOTH_HZ = 0.25
"""Width over which the spectra that whiten the coarse correlation are smoothed, Hz."""
WHITEN_FLOOR = 1e-3
"""Frequencies whose smoothed power is under this share of the highest are left out of the
whitened correlation (:func:`_lag`)."""
PEAK_OVER_FLOOR = 4.5
"""A whitened correlation peak under this many times the correlation's median over all
lags does not place a record (:func:`_lag`). Measured on bench.assess phones: 11-16 for
two phones that follow one floor, 6 for a phone whose clock is 0.7 s off on a floor
swaying mostly in one mode, 3-3.5 for a phone sliding through 7 % of its record."""
REFINE_S = 0.1
"""The complex correlation's peak is sought this close to the whitened one's: within a
quarter of the shortest period that carries the floors' motion, so never half a period
off (:func:`_lag`)."""


CLOCK_PEAK_SHARE = 0.7
"""A correlation peak within 3 clock sds of the lag the phones' own clocks give (zero) is
taken when the whitened correlation there reaches this share of its highest (:func:`_lag`)."""


def _lag(
    z: np.ndarray, ref: np.ndarray, max_lag: int, fs: float, clock_sd_s: float
) -> tuple[float, float]:
    """Samples by which ``z`` is late against ``ref``.

    The magnitude of the complex correlation ``|sum z(t + tau) conj(ref(t))|`` does not
    depend on the headings, but for a floor swaying along one line at one mode it is
    nearly as high half a period off the true lag (the line's sign is lost with the
    angle). Whitened by the smoothed spectra (the SCOT weighting of generalised
    cross-correlation, ``X_z conj(X_ref) / sqrt(<|X_z|^2> <|X_ref|^2>)``) every frequency
    the two records share counts alike, and the peak is as narrow as their common band
    is wide: that fixes the lag to within a fraction of a period, and the plain
    correlation's peak within :data:`REFINE_S` of it, refined by a parabola through its
    three highest points, gives it. The phones' own clocks are NTP-synced in most phones
    (``clock_sd_s`` each): the plain correlation's peak within 3 sds of their difference
    (zero) is taken instead where the whitened correlation there reaches
    :data:`CLOCK_PEAK_SHARE` of its highest, since a record that slides or is partly lost
    can whiten to a wrong peak; half a period off, the whitened correlation is low. So is
    it where its peak stands under :data:`PEAK_OVER_FLOOR` times its median over the lags
    (the records share too little to place one against the other): the clocks' lag then.
    Returns the lag and the whitened correlation there (how well the two records agree at
    it); (0, 0) when either record is empty."""
    if not (np.any(z) and np.any(ref)):
        return 0.0, 0.0
    size = 1 << (2 * z.size - 1).bit_length()
    fz, fr = np.fft.fft(z, size), np.fft.fft(ref, size)
    cross = fz * np.conj(fr)
    width = max(1, round(SCOT_SMOOTH_HZ * size / fs))
    kernel = np.ones(width) / width
    power = np.sqrt(
        _smooth_circular(np.abs(fz) ** 2, kernel) * _smooth_circular(np.abs(fr) ** 2, kernel)
    )
    # frequencies the records hardly hold (outside their band) would whiten to noise
    held = power > WHITEN_FLOOR * power.max()
    whitened = np.abs(_centred(np.fft.ifft(np.where(held, cross / np.where(held, power, 1.0),
                                                    0.0)), max_lag))  # fmt: skip
    k0 = int(np.argmax(whitened)) - max_lag
    mag = np.abs(_centred(np.fft.ifft(cross), max_lag))
    clocks = max(1, round(3.0 * math.sqrt(2.0) * clock_sd_s * fs))
    agree = max_lag - clocks + int(np.argmax(mag[max_lag - clocks : max_lag + clocks + 1]))
    weak = whitened.max() < PEAK_OVER_FLOOR * np.median(whitened)
    if weak or whitened[agree] >= CLOCK_PEAK_SHARE * whitened.max():
        k0 = agree - max_lag
    near = max(1, round(REFINE_S * fs))
    lo, hi = max(0, k0 + max_lag - near), min(mag.size, k0 + max_lag + near + 1)
    k = lo + int(np.argmax(mag[lo:hi]))
    shift = 0.0
    if 0 < k < mag.size - 1:
        a, b, c = mag[k - 1], mag[k], mag[k + 1]
        denom = a - 2 * b + c
        if denom < 0:
            shift = 0.5 * (a - c) / denom
    return float(k - max_lag + shift), float(whitened[k0 + max_lag])


def _smooth_circular(x: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """A moving average of a spectrum around its circle of frequencies."""
    half = kernel.size // 2
    padded = np.concatenate([x[-half:] if half else x[:0], x, x[: kernel.size - 1 - half]])
    return np.convolve(padded, kernel, mode="valid")


def _centred(corr: np.ndarray, max_lag: int) -> np.ndarray:
    """Lags -max_lag..max_lag of a circular correlation."""
    return np.concatenate([corr[corr.size - max_lag :], corr[: max_lag + 1]])


def _advance(x: np.ndarray, samples: float) -> np.ndarray:
    """``x`` moved earlier by ``samples`` (fractional, linear), zeros beyond its ends."""
    n = x.size
    pos = np.arange(n) + samples
    return np.interp(pos, np.arange(n), x, left=0.0, right=0.0)


STRONG_SHARE = 0.25
"""The first mode is sought where the top floor's amplitude is at least this share of its
highest (:func:`_first_mode_hz`)."""


def _first_mode_hz(
    records: list[np.ndarray], floors: list[int], refs: dict[int, int], fs: float
) -> float | None:
    """The building's first mode from its lowest and highest floors' reference phones: the
    peak of the ratio of their horizontal Fourier amplitudes ``sqrt(|X|^2 + |Y|^2)``
    (which no heading changes; :func:`pipeline.integrate.first_mode_hz`'s transfer
    function, smoothed over a sixth of an octave, 0.2-5 Hz) over the shaking (where the
    bottom record's energy is over a tenth of its peak, 5 s either side) and the
    frequencies where the top floor shakes (:data:`STRONG_SHARE`); None with one floor or
    no shaking."""
    if len(refs) < 2:
        return None
    bottom, top = records[refs[min(refs)]], records[refs[max(refs)]]
    # the shaking only: the stillness's noise would flatten the ratio
    energy = np.convolve(np.sum(bottom**2, axis=1), np.ones(round(fs)) / round(fs), mode="same")
    loud = np.flatnonzero(energy > 0.1 * energy.max())
    if loud.size == 0:
        return None
    pad = round(5.0 * fs)
    span = slice(max(0, loud[0] - pad), loud[-1] + pad)
    bottom, top = bottom[span], top[span]
    freqs = np.fft.rfftfreq(bottom.shape[0], 1.0 / fs)
    inside = (freqs >= 0.2) & (freqs <= 5.0)
    if not inside.any():
        return None

    def amplitude(h: np.ndarray) -> np.ndarray:
        spectrum = np.abs(np.fft.rfft(h, axis=0))
        return integrate.octave_smooth(freqs, np.hypot(spectrum[:, 0], spectrum[:, 1]), 1 / 6)

    upper = amplitude(top)[inside]
    ratio = upper / np.maximum(amplitude(bottom)[inside], 1e-12)
    # where the top floor hardly moves the ratio is of noises: only where it shakes
    ratio[upper < STRONG_SHARE * upper.max()] = 0.0
    return float(freqs[inside][np.argmax(ratio)])
