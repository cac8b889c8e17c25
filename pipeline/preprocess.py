"""One phone's preprocessing: stamps, its own grid, its still noise, step 1's denoising.

The same steps, with the same settings, serve the chain (every phone of a building,
on the building's grid rate), the command line's row-level slip masks and the slip
classifiers' training data (:mod:`pipeline.sliplearn.dataset`, at the phone's nominal
rate), so a classifier is trained on the input it meets in the chain.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline import io, resample, slip
from pipeline.config import ChainConfig, default_config
from pipeline.denoise import denoise_modwpt


class PhoneRejected(ValueError):
    """A phone the chain cannot use; the message is the reason in its provenance."""


@dataclass(frozen=True)
class OwnGrid:
    """One phone's record on its own clock, before denoising.

    ``own``: the gap-aware uniform record (t in s after the caller's epoch, on a grid of the
    caller's rate aligned to multiples of its period); ``still_m_s2`` (m, 3): the phone
    lying still (CONTRACT §1) on the same grid rate, either ``own``'s first seconds
    (``pre_event``, its slice of ``own``) or, where the record starts shaking (a phone that
    uploads around its trigger, CONTRACT §7), its noise window (``pre_event`` None;
    ``still_source`` names which); ``pre_mean_m_s2`` and ``noise_sigma_m_s2`` (3,): their
    mean and sd; ``stamp_notes``: what the stamp cleaning did; ``kept_rows`` /
    ``kept_time_s``: the input rows it kept and their times after the epoch;
    ``row_time_s``: every input row's time after the epoch, as cleaned.
    """

    recording: io.PhoneRecording
    own: resample.UniformRecord
    pre_event: slice | None
    still_m_s2: np.ndarray
    still_source: str
    pre_mean_m_s2: np.ndarray
    noise_sigma_m_s2: np.ndarray
    stamp_notes: tuple[str, ...]
    kept_rows: np.ndarray
    kept_time_s: np.ndarray
    row_time_s: np.ndarray


@dataclass(frozen=True)
class PreparedPhone:
    """:class:`OwnGrid` plus step 1: ``denoised_m_s2`` (m, 3), x and y denoised by MODWPT
    with the phone's own noise, z as resampled."""

    grid: OwnGrid
    denoised_m_s2: np.ndarray
    still_denoised_m_s2: np.ndarray
    """(m, 3) the still samples through step 1 alike."""

    @property
    def own(self) -> resample.UniformRecord:
        return self.grid.own

    @property
    def pre_event(self) -> slice | np.ndarray:
        """What a slip method takes as the pre-event window: the slice of the record, or
        the noise window's denoised means (x, y) when the stillness came from it."""
        if self.grid.pre_event is not None:
            return self.grid.pre_event
        return np.nanmean(self.still_denoised_m_s2[:, :2], axis=0)


STILL_SIGMA_RATIO = 3.0
"""A record's first seconds stand for its stillness unless an axis's sd there exceeds its
noise window's by this factor: the record then starts shaking (an upload from its trigger)."""


def pre_event_slice(own: resample.UniformRecord, cfg: ChainConfig) -> slice:
    """The samples of ``own`` inside the config's pre-event window."""
    fs = own.fs
    return slice(round(cfg.pre_event.start_s * fs), round(cfg.pre_event.end_s * fs))


def own_grid(
    recording: io.PhoneRecording, *, fs_hz: float, epoch_s: float | None, cfg: ChainConfig
) -> OwnGrid:
    """Clean the stamps, resample on the phone's own clock at ``fs_hz``, measure the noise.

    Times are s after ``epoch_s`` (UNIX s; None: the first kept stamp).

    Gaps are judged in the phone's own periods whatever the grid rate
    (``stamps.max_gap_periods``). The stillness is the record's first seconds
    (``pre_event``) unless the recording's noise window shows them shaking
    (:data:`STILL_SIGMA_RATIO`), or holds them too sparsely; then the noise window,
    resampled alike. Raises :class:`PhoneRejected` for stamps that cannot be cleaned, no
    stillness either way (under 80 % of the window holds data) and a stuck sensor (an
    axis constant through it).
    """
    nominal = recording.metadata.nominal_rate_hz
    try:
        clean = resample.clean_stamps(recording.time_s, nominal)
        if epoch_s is None:
            epoch_s = float(clean.time_s[0])
        t = clean.time_s - epoch_s
        acc = np.asarray(recording.acc_m_s2)[clean.kept]
        gap = cfg.stamps.max_gap_periods * max(1.0, fs_hz / nominal)
        t0 = math.ceil(t[0] * fs_hz) / fs_hz
        own = resample.resample_uniform(t, acc, fs_hz, t0_s=t0, max_gap_periods=gap)
    except ValueError as exc:
        raise PhoneRejected(f"bad timestamps: {exc}") from exc
    pre = pre_event_slice(own, cfg)
    window = own.acc_m_s2[pre]
    stream_still = window.shape[0] >= 2 and np.mean(own.valid[pre]) >= 0.8
    noise = _noise_grid(recording.noise, nominal, fs_hz, gap)
    if noise is not None and stream_still:
        stream_still = bool(
            np.all(np.nanstd(window, axis=0) <= STILL_SIGMA_RATIO * np.nanstd(noise, axis=0))
        )
    if noise is None and stream_still and _starts_shaking(own, pre):
        raise PhoneRejected(
            "its record starts shaking (an axis's sd in its first seconds is over "
            f"{STILL_SIGMA_RATIO:g}x its quietest stretch's) and it sent no noise window "
            "(CONTRACT §1, §7): no stillness to measure its noise"
        )
    if stream_still:
        still, source = window, "record"
    elif noise is not None:
        still, source, pre = noise, recording.noise.source, None
    else:
        raise PhoneRejected("no pre-event stillness to measure noise")
    sigma = np.nanstd(still, axis=0)
    if not np.all(sigma > 0):
        raise PhoneRejected("pre-event record is constant (sensor stuck)")
    return OwnGrid(
        recording=recording,
        own=own,
        pre_event=pre,
        still_m_s2=still,
        still_source=source,
        pre_mean_m_s2=np.nanmean(still, axis=0),
        noise_sigma_m_s2=sigma,
        stamp_notes=tuple(clean.notes),
        kept_rows=np.asarray(clean.kept),
        kept_time_s=t,
        row_time_s=clean.row_time_s - epoch_s,
    )


def _starts_shaking(own: resample.UniformRecord, pre: slice) -> bool:
    """Whether the record's pre-event window is shaking: an axis's sd there over
    :data:`STILL_SIGMA_RATIO` times its sd in the record's quietest stretch of the same
    length (windows a second apart, each at least 80 % held)."""
    n = pre.stop - pre.start
    acc = own.acc_m_s2
    if n < 2 or acc.shape[0] < 2 * n:
        return False
    held = own.valid & np.isfinite(acc).all(axis=1)
    x = np.where(held[:, None], acc, 0.0)
    cum = np.vstack([np.zeros((1, 3)), np.cumsum(x, axis=0)])
    cum2 = np.vstack([np.zeros((1, 3)), np.cumsum(x**2, axis=0)])
    count = np.concatenate([[0], np.cumsum(held)])
    starts = np.arange(0, acc.shape[0] - n + 1, max(1, round(own.fs)))
    k = (count[starts + n] - count[starts]).astype(float)
    ok = k >= 0.8 * n
    if not ok.any():
        return False
    k = np.maximum(k[ok], 1.0)[:, None]
    s1 = cum[starts[ok] + n] - cum[starts[ok]]
    s2 = cum2[starts[ok] + n] - cum2[starts[ok]]
    quietest = np.sqrt(np.maximum(s2 / k - (s1 / k) ** 2, 0.0)).min(axis=0)
    first = np.nanstd(acc[pre], axis=0)
    return bool(np.any(first > STILL_SIGMA_RATIO * np.maximum(quietest, 1e-12)))


def _noise_grid(
    noise: io.NoiseWindow | None, nominal_hz: float, fs_hz: float, gap: float
) -> np.ndarray | None:
    """A noise window resampled at ``fs_hz`` on its own clock, (m, 3), its gaps left out;
    None without a window, or one whose stamps cannot be cleaned."""
    if noise is None:
        return None
    try:
        clean = resample.clean_stamps(noise.time_s, nominal_hz)
        t = clean.time_s - clean.time_s[0]
        grid = resample.resample_uniform(
            t, np.asarray(noise.acc_m_s2)[clean.kept], fs_hz, t0_s=0.0, max_gap_periods=gap
        )
    except ValueError:
        return None
    still = grid.acc_m_s2[grid.valid]
    return still if still.shape[0] >= 2 else None


def denoise_phone(grid: OwnGrid, cfg: ChainConfig) -> PreparedPhone:
    """Step 1 (seed §3.3.2) on x and y with the phone's own noise; its still samples too."""
    acc = _denoised(grid.own.acc_m_s2, grid, cfg)
    if grid.pre_event is not None:
        still = acc[grid.pre_event]
    else:
        still = _denoised(grid.still_m_s2, grid, cfg)
    return PreparedPhone(grid=grid, denoised_m_s2=acc, still_denoised_m_s2=still)


def _denoised(acc_m_s2: np.ndarray, grid: OwnGrid, cfg: ChainConfig) -> np.ndarray:
    settings = cfg.denoise
    acc = np.array(acc_m_s2)
    for axis in (0, 1):
        acc[:, axis] = denoise_modwpt(
            acc[:, axis],
            grid.own.fs,
            wavelet=settings.wavelet,
            level=settings.level,
            noise_sigma_m_s2=float(grid.noise_sigma_m_s2[axis]),
        )
    return acc


def prepare_phone(
    recording: io.PhoneRecording, *, fs_hz: float | None = None, cfg: ChainConfig | None = None
) -> PreparedPhone:
    """One phone alone: :func:`own_grid` then :func:`denoise_phone`, at ``fs_hz`` (default
    the phone's nominal rate), t = 0 at its first kept stamp.

    Raises ValueError naming the device when the phone cannot be used.
    """
    cfg = default_config() if cfg is None else cfg
    fs = float(recording.metadata.nominal_rate_hz if fs_hz is None else fs_hz)
    try:
        return denoise_phone(own_grid(recording, fs_hz=fs, epoch_s=None, cfg=cfg), cfg)
    except ValueError as exc:
        raise ValueError(
            f"{recording.device_id}: {exc} (CONTRACT §1 asks for >= 10 s of stillness first)"
            if "pre-event" in str(exc)
            else f"{recording.device_id}: {exc}"
        ) from exc


def row_index(phone: PreparedPhone) -> np.ndarray:
    """Every input row's nearest sample of the phone's own grid."""
    return resample.grid_index(phone.own, phone.grid.row_time_s)


def slip_mask_rows(
    recording: io.PhoneRecording, *, method: str = "lstm", **params: object
) -> np.ndarray:
    """CONTRACT §6: one 0/1 sliding flag per input row, in input order.

    The recording goes through :func:`prepare_phone`, the slip method (``params`` are its
    parameters, e.g. ``mu_k`` for ``"threshold"``) runs on that grid, and every input row
    takes the flag of its nearest grid sample (rows inside gaps, where no grid sample
    holds data, are 0).
    """
    phone = prepare_phone(recording)
    result = slip.detect_slip(
        phone.denoised_m_s2,
        phone.own.fs,
        method=method,
        pre_event=phone.pre_event,
        denoise=already_denoised,
        **params,
    )
    index = row_index(phone)
    return (result.mask[index] & phone.own.valid[index]).astype(np.int8)


def already_denoised(x: np.ndarray, fs: float) -> np.ndarray:
    """The denoiser a slip method is given for a record step 1 has denoised: none."""
    return x
