"""One phone's event trigger: a recursive STA/LTA with a floor from the phone's noise.

The service runs it on every device's stream (:mod:`service.workers.buffer`), and a phone
that uploads around its own trigger (CONTRACT §7, ``quaketag replay --upload triggered``)
runs the same one on itself.

The characteristic function of a phone is the energy of its acceleration
about its resting mean, summed over the three axes,
``cf[n] = |a[n] - m[n-1]|^2`` (m^2/s^4), where ``m`` is the resting mean
(gravity and offsets), started from the device's pre-event noise window
and tracked with an exponential mean of time constant ``lta_s``. STA and
LTA are exponential means of ``cf`` with time constants ``sta_s`` and
``lta_s`` (the recursive STA/LTA of Withers et al. 1998, ObsPy's
``recursive_sta_lta``), one sample per step at the phone's nominal rate.

The phone's noise sets the threshold: the ratio is
``STA / max(LTA, noise_energy)``, ``noise_energy`` being the sum of the
noise window's per-axis variances (seed §5.2.1: the pre-event stationary
noise), so a phone in a very still room does not trigger on a footstep just
because its LTA has decayed to nothing. A device without a noise window
uses its own first ``lta_s`` of data as warm-up and triggers only after it.

A trigger starts where the ratio reaches ``trigger_ratio`` and ends where it
falls below ``detrigger_ratio``. While triggered the resting mean and the LTA
are frozen (Earthworm's carlstatrig does the same), so long strong shaking
does not raise the LTA and end its own trigger. A trigger longer than
``max_trigger_s`` is ended there and the baselines restart from the current
data (a phone knocked over must not stay triggered for ever).

Times are the phone's own stamps (data time, int64 UNIX epoch ns). The
result on a stream does not depend on how it is cut into chunks, to the
last bit (:func:`_ema`): the workers run a device's queued chunks as one
piece, and many devices' pieces together (:func:`process_many`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from pipeline.units import NS_PER_S

BATCH_SAMPLES = 2**16
"""Samples (of all stacked chunks together) per vectorised step of :func:`process_many`: its
float64 temporaries stay near 1.5 MiB each, so a burst of many phones does not leave the
allocator holding tens of MiB (the cost of a call is amortised well before that size)."""

NOISE_ENERGY_MIN_M2_S4 = 1e-12
"""Floor of the noise energy (m^2/s^4): keeps the ratio finite for a perfectly quiet input."""


@dataclass
class Trigger:
    """One device trigger: ``on_ns`` to ``off_ns`` (``None`` while still on), phone clock."""

    on_ns: int
    off_ns: int | None = None
    peak_ratio: float = 0.0

    def end_ns(self, latest_ns: int) -> int:
        """The trigger's end, or ``latest_ns`` (the device's newest stamp) while it is on."""
        return latest_ns if self.off_ns is None else self.off_ns


def _ema(x: np.ndarray, alpha: float, state: float | np.ndarray) -> np.ndarray:
    """``y[n] = (1 - alpha) y[n-1] + alpha x[n]`` along axis 0, from ``y[-1] = state``.

    The state carried from one call to the next is an output ``y[n]`` itself, and
    ``(1 - alpha) * y[n]`` is exactly the filter's own internal state after ``n``
    (``lfilter``'s transposed direct form II with ``b = [alpha]``, ``a = [1, alpha - 1]``):
    a stream filtered chunk by chunk is filtered bit for bit as in one piece.
    """
    zi = ((1.0 - alpha) * np.asarray(state, dtype=float))[None, ...]
    y, _ = lfilter([alpha], [1.0, alpha - 1.0], x, axis=0, zi=zi)
    return y


class StaLta:
    """The recursive STA/LTA trigger of one device (module docstring)."""

    def __init__(
        self,
        *,
        fs_hz: float,
        sta_s: float,
        lta_s: float,
        trigger_ratio: float,
        detrigger_ratio: float,
        max_trigger_s: float = 120.0,
    ) -> None:
        if not (fs_hz > 0 and 0 < sta_s < lta_s):
            raise ValueError(f"need fs_hz > 0 and 0 < sta_s < lta_s, got {fs_hz}, {sta_s}, {lta_s}")
        if not 0 < detrigger_ratio < trigger_ratio:
            raise ValueError(
                f"need 0 < detrigger_ratio < trigger_ratio, got {detrigger_ratio}, {trigger_ratio}"
            )
        self.fs_hz = float(fs_hz)
        self.alpha_sta = 1.0 / (sta_s * fs_hz)
        self.alpha_lta = 1.0 / (lta_s * fs_hz)
        self.warmup_samples = math.ceil(lta_s * fs_hz)
        self.trigger_ratio = float(trigger_ratio)
        self.detrigger_ratio = float(detrigger_ratio)
        self.max_trigger_ns = int(max_trigger_s * NS_PER_S)
        self.noise_energy: float | None = None
        self.mean: np.ndarray | None = None  # (3,) resting mean, m/s^2
        self.sta = 0.0
        self.lta = 0.0
        self.seen = 0
        self.trigger: Trigger | None = None

    @property
    def ready(self) -> bool:
        """Whether triggers can fire: a noise window is known, or the warm-up is done."""
        return self.noise_energy is not None or self.seen >= self.warmup_samples

    def set_noise(self, mean_m_s2: np.ndarray, std_m_s2: np.ndarray) -> None:
        """Take a pre-event noise window's per-axis mean and standard deviation (m/s^2)."""
        mean = np.asarray(mean_m_s2, dtype=float).reshape(3)
        std = np.asarray(std_m_s2, dtype=float).reshape(3)
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std >= 0)):
            raise ValueError(f"noise mean {mean} / std {std} must be finite, std >= 0")
        self.noise_energy = max(float(np.sum(std**2)), NOISE_ENERGY_MIN_M2_S4)
        if self.trigger is None:
            self.mean = mean
            if self.seen == 0:
                self.sta = self.lta = self.noise_energy

    def _floor(self) -> float:
        return self.noise_energy if self.noise_energy is not None else NOISE_ENERGY_MIN_M2_S4

    def process(self, time_ns: np.ndarray, acc_m_s2: np.ndarray) -> list[Trigger]:
        """Run a chunk through the trigger; the triggers that started or ended in it.

        ``time_ns`` (n,) int64 stamps, ``acc_m_s2`` (n, 3). A trigger still on
        at the end of the chunk is returned with ``off_ns`` ``None`` and the
        same object is completed by a later call.
        """
        t = np.asarray(time_ns, dtype=np.int64)
        acc = np.asarray(acc_m_s2, dtype=float)
        if acc.shape != (t.size, 3):
            raise ValueError(f"acc_m_s2 has shape {acc.shape}, expected ({t.size}, 3)")
        if t.size == 0:
            return []
        if self.mean is None:
            self.mean = acc[0].copy()
        touched: list[Trigger] = []
        i = 0
        while i < t.size:
            if self.trigger is None:
                i = self._quiet_segment(t, acc, i, touched)
            else:
                i = self._triggered_segment(t, acc, i, touched)
        return touched

    def _quiet_segment(self, t, acc, i, touched) -> int:
        """Baselines track the data until the ratio reaches the trigger; returns the next index."""
        x = acc[i:]
        m = _ema(x, self.alpha_lta, self.mean)  # m[j]: the resting mean after sample j
        mean_prev = np.empty_like(x)
        mean_prev[0] = self.mean
        mean_prev[1:] = m[:-1]
        cf = np.sum((x - mean_prev) ** 2, axis=1)
        sta = _ema(cf, self.alpha_sta, self.sta)
        lta = _ema(cf, self.alpha_lta, self.lta)
        ratio = sta / np.maximum(lta, self._floor())
        seen = self.seen + np.arange(1, x.shape[0] + 1)
        armed = (seen >= self.warmup_samples) | (self.noise_energy is not None)
        hits = np.flatnonzero(armed & (ratio >= self.trigger_ratio))
        k = x.shape[0] - 1 if hits.size == 0 else int(hits[0])
        # state after sample k (the trigger sample belongs to the quiet baselines)
        self.mean = m[k].copy()  # not a view: it would keep all of m alive
        self.sta, self.lta = float(sta[k]), float(lta[k])
        self.seen += k + 1
        if hits.size:
            self.trigger = Trigger(on_ns=int(t[i + k]), peak_ratio=float(ratio[k]))
            touched.append(self.trigger)
        return i + k + 1

    def _triggered_segment(self, t, acc, i, touched) -> int:
        """Baselines frozen; STA runs until the ratio falls below the detrigger level."""
        trigger = self.trigger
        assert trigger is not None
        x = acc[i:]
        cf = np.sum((x - self.mean) ** 2, axis=1)
        sta = _ema(cf, self.alpha_sta, self.sta)
        ratio = sta / max(self.lta, self._floor())
        too_long = t[i:] - trigger.on_ns > self.max_trigger_ns
        ends = np.flatnonzero((ratio < self.detrigger_ratio) | too_long)
        k = x.shape[0] - 1 if ends.size == 0 else int(ends[0])
        trigger.peak_ratio = max(trigger.peak_ratio, float(np.max(ratio[: k + 1])))
        self.sta = float(sta[k])
        self.seen += k + 1
        if trigger not in touched:
            touched.append(trigger)
        if ends.size:
            trigger.off_ns = int(t[i + k])
            self.trigger = None
            if too_long[k]:
                # restart the baselines from the present: the phone's resting state changed
                self.mean = x[k].copy()
                self.lta = self.sta = max(float(sta[k]), self._floor())
        return i + k + 1


def process_many(chunks: Sequence[tuple[StaLta, np.ndarray, np.ndarray]]) -> list[list[Trigger]]:
    """:meth:`StaLta.process` of many detectors' chunks at once, one chunk per detector.

    ``chunks`` holds ``(detector, time_ns, acc_m_s2)``; the result is each
    chunk's :meth:`~StaLta.process` result, in order. Quiet detectors whose
    chunks have the same length and time constants are stacked and run with
    one ``lfilter`` call per recursion (the resting mean, the STA, the LTA),
    the rows filtered independently with the arithmetic of
    :meth:`~StaLta._quiet_segment`; the one ``process`` per chunk and device,
    whose fixed cost (the ``lfilter`` calls on 200 samples) was most of the
    workers' time per chunk, is then one per batch. A stacked chunk that
    reaches its trigger, a triggered detector, and any other chunk are handed
    to :meth:`~StaLta.process` itself, so the results are the same, bit for
    bit (tests/service/test_detector.py checks it against ``process``).
    """
    if len({id(c[0]) for c in chunks}) != len(chunks):
        raise ValueError("process_many takes at most one chunk per detector")
    out: list[list[Trigger] | None] = [None] * len(chunks)
    groups: dict[tuple[float, float, int], list[int]] = {}
    for i, (det, t, acc) in enumerate(chunks):
        shape = np.shape(t)
        n = shape[0] if len(shape) == 1 else -1
        if det.trigger is None and n > 0 and np.shape(acc) == (n, 3):
            if det.mean is None:  # as process does on a detector's first chunk
                det.mean = np.asarray(acc[0], dtype=float).copy()
            groups.setdefault((det.alpha_sta, det.alpha_lta, n), []).append(i)
        else:
            out[i] = det.process(t, acc)
    for (alpha_sta, alpha_lta, n), same in groups.items():
        step = max(1, BATCH_SAMPLES // n)
        for first in range(0, len(same), step):
            _stacked(chunks, same[first : first + step], alpha_sta, alpha_lta, n, out)
    return out  # type: ignore[return-value]  # every slot is filled above


def _stacked(
    chunks: Sequence[tuple[StaLta, np.ndarray, np.ndarray]],
    members: list[int],
    alpha_sta: float,
    alpha_lta: float,
    n: int,
    out: list[list[Trigger] | None],
) -> None:
    """:func:`process_many` for ``chunks[members]``: quiet detectors, chunks of ``n`` samples."""
    dets = [chunks[i][0] for i in members]
    k = len(members)
    # (k, n, 3) float64 in one call: each chunk converted as it is copied in
    x = np.concatenate([chunks[i][2] for i in members], dtype=float).reshape(k, n, 3)
    mean = np.array([d.mean for d in dets])
    m, _ = lfilter(  # as _ema, along axis 1
        [alpha_lta], [1.0, alpha_lta - 1.0], x, axis=1, zi=((1.0 - alpha_lta) * mean)[:, None]
    )
    # x - (the mean before each sample), squared in place: _quiet_segment's cf, element for
    # element, without its mean_prev copy and temporaries
    dev = np.empty_like(x)
    np.subtract(x[:, :1], mean[:, None], out=dev[:, :1])
    np.subtract(x[:, 1:], m[:, :-1], out=dev[:, 1:])
    np.square(dev, out=dev)
    cf = np.sum(dev, axis=2)
    sta = _ema_rows(cf, alpha_sta, np.array([d.sta for d in dets]))
    lta = _ema_rows(cf, alpha_lta, np.array([d.lta for d in dets]))
    floor = np.array([d._floor() for d in dets])[:, None]
    level = np.array([d.trigger_ratio for d in dets])[:, None]
    above = sta / np.maximum(lta, floor) >= level
    # sample j of a row is armed once the detector has seen warmup_samples (or has noise)
    first_armed = np.array(
        [0 if d.noise_energy is not None else d.warmup_samples - d.seen - 1 for d in dets]
    )
    if (first_armed > 0).any():
        above &= np.arange(n) >= first_armed[:, None]
    hit = above.any(axis=1).tolist()
    new_mean = m[:, -1].copy()  # not a view: it would keep all of m alive
    sta_end, lta_end = sta[:, -1].tolist(), lta[:, -1].tolist()
    for row, i in enumerate(members):
        det = dets[row]
        if hit[row]:
            out[i] = det.process(chunks[i][1], chunks[i][2])  # only det's mean was set above
            continue
        det.mean = new_mean[row]
        det.sta, det.lta = sta_end[row], lta_end[row]
        det.seen += n
        out[i] = []


def _ema_rows(x: np.ndarray, alpha: float, state: np.ndarray) -> np.ndarray:
    """:func:`_ema` of each row of ``x`` (k, n) from its own ``state[k]``, along axis 1."""
    zi = ((1.0 - alpha) * state)[:, None]
    y, _ = lfilter([alpha], [1.0, alpha - 1.0], x, axis=1, zi=zi)
    return y
