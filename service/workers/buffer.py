"""One device's stream inside a building worker: a bounded reorder buffer, the detector, triggers.

Memory per device is bounded, whatever the phone sends:

- the reorder buffer holds chunks that arrived ahead of a missing seq, at
  most ``max_pending_samples`` samples (``reorder_s`` of the phone's nominal
  rate, 5 s x 200 Hz = 1000 samples = 20 kB) and at most
  :data:`MAX_PENDING_CHUNKS` chunks. When either bound, or ``reorder_s`` of
  the phone's clock (or wall time) past the gap, is reached the gap is given
  up: the detector goes on from the oldest held chunk;
- the trigger history keeps at most ``max_triggers`` triggers, and none that
  ended more than ``buffer_s`` (phone clock) before the device's newest
  stamp;
- the detector itself is a few numbers (:class:`~pipeline.trigger.StaLta`).

The samples themselves are not kept here: they are in the store, committed
before the worker hears of them, and the assessment reads them from there.

A chunk with a seq below the next expected one (a resend of something lost,
or data a phone uploads after an outage), or whose stamps all lie before the
newest one the detector has seen, does not go through the detector, whose
state has moved on; it is *late* and may re-assess an event
(:mod:`service.workers.building`).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from pipeline.trigger import StaLta, Trigger, process_many
from pipeline.units import NS_PER_S
from protocol.wire import Frame
from service.transport.base import DeviceInfo

MAX_PENDING_CHUNKS = 64
"""Chunks the reorder buffer holds at most (on top of the sample bound)."""


@dataclass
class _Pending:
    frame: Frame
    arrived_wall_s: float


@dataclass
class DeviceStream:
    """The worker's view of one device (module docstring for the bounds)."""

    info: DeviceInfo
    detector: StaLta
    reorder_s: float
    buffer_s: float
    max_triggers: int = 64
    next_seq: int | None = None
    latest_ns: int | None = None
    """Newest stamp the detector has seen (the device's data time)."""
    last_wall_s: float = -math.inf
    """Wall-clock (monotonic) time the device's last data arrived."""
    pending: dict[int, _Pending] = field(default_factory=dict)
    triggers: deque[Trigger] = field(default_factory=deque)
    late_chunks: int = 0
    skipped_seqs: int = 0

    @property
    def max_pending_samples(self) -> int:
        return max(1, math.ceil(self.reorder_s * self.info.nominal_rate_hz))

    @property
    def pending_samples(self) -> int:
        return sum(p.frame.n for p in self.pending.values())

    @property
    def triggered(self) -> bool:
        return self.detector.trigger is not None

    def add(
        self, frame: Frame, now_wall_s: float, batch: DetectionBatch | None = None
    ) -> tuple[list[Frame], bool]:
        """Take one chunk; ``(frames run through the detector now, whether it was late)``.

        With ``batch`` the frames are held in it and run by :meth:`DetectionBatch.run`
        (which must come before the stream's triggers are read) instead of now.
        """
        self.last_wall_s = now_wall_s
        if self.next_seq is None:
            self.next_seq = frame.seq
        stale = self.latest_ns is not None and frame.t_last_ns <= self.latest_ns
        if frame.seq < self.next_seq or frame.seq in self.pending or stale:
            self.late_chunks += 1
            return [], True
        if frame.seq == self.next_seq and not self.pending:  # in order, nothing held
            self._advance(frame, batch)
            return [frame], False
        self.pending[frame.seq] = _Pending(frame, now_wall_s)
        ran = self._run_ready(batch)
        if self._over_bounds():
            ran += self.flush(batch=batch)
        return ran, False

    def _over_bounds(self) -> bool:
        if not self.pending:
            return False
        if len(self.pending) > MAX_PENDING_CHUNKS:
            return True
        if self.pending_samples > self.max_pending_samples:
            return True
        held = [p.frame for p in self.pending.values()]
        span_ns = max(f.t_last_ns for f in held) - min(f.t_first_ns for f in held)
        return span_ns > self.reorder_s * NS_PER_S

    def flush(
        self, now_wall_s: float | None = None, batch: DetectionBatch | None = None
    ) -> list[Frame]:
        """Give up the gap before the held chunks (all of them, or those older than reorder_s)."""
        ran: list[Frame] = []
        while self.pending:
            oldest = min(self.pending)
            if now_wall_s is not None and not self._over_bounds():
                if now_wall_s - self.pending[oldest].arrived_wall_s < self.reorder_s:
                    break
            assert self.next_seq is not None
            self.skipped_seqs += oldest - self.next_seq
            self.next_seq = oldest
            ran += self._run_ready(batch)
        return ran

    def _run_ready(self, batch: DetectionBatch | None) -> list[Frame]:
        ran = []
        while self.next_seq in self.pending:
            frame = self.pending.pop(self.next_seq).frame
            self._advance(frame, batch)
            ran.append(frame)
        return ran

    def _advance(self, frame: Frame, batch: DetectionBatch | None) -> None:
        """``frame``, the next seq, through the detector (now, or held in ``batch``)."""
        # the detector does not read latest_ns: it may run later, in a batch
        self.latest_ns = (
            frame.t_last_ns if self.latest_ns is None else max(self.latest_ns, frame.t_last_ns)
        )
        if batch is None:
            self.detected(self.detector.process(frame.time_ns, frame.acc_m_s2))
        else:
            batch.hold(self, frame)
        self.next_seq = frame.seq + 1

    def detected(self, touched: list[Trigger]) -> None:
        """Record the triggers the detector started or ended in a chunk (its ``process``)."""
        for trigger in touched:
            if not self.triggers or self.triggers[-1] is not trigger:
                self.triggers.append(trigger)
        self.expire()

    def expire(self) -> None:
        """Drop triggers beyond the history bounds."""
        while len(self.triggers) > self.max_triggers:
            self.triggers.popleft()
        if self.latest_ns is None:
            return
        horizon = self.latest_ns - int(self.buffer_s * NS_PER_S)
        while self.triggers and self.triggers[0].end_ns(self.latest_ns) < horizon:
            self.triggers.popleft()

    def set_noise(self, frame_or_stats: Frame | tuple[np.ndarray, np.ndarray]) -> None:
        """A noise window (frame) or its ``(mean, std)`` (m/s^2 per axis) for the detector."""
        if isinstance(frame_or_stats, Frame):
            acc = frame_or_stats.acc_m_s2.astype(float)
            mean, std = acc.mean(axis=0), acc.std(axis=0, ddof=1)
        else:
            mean, std = frame_or_stats
        self.detector.set_noise(mean, std)


class DetectionBatch:
    """Chunks of many device streams, held for their detectors and run together.

    The building workers take a burst of queued chunks (one per phone and zenoh batch,
    say a thousand phones; or a hundred per phone and HTTP request) through the
    streams with a batch, then :meth:`run` it: each stream's held chunks, in the order
    they were released, go through its detector as one piece (the detector's result
    on a stream does not depend on where it is cut into chunks,
    :func:`~pipeline.trigger._ema`), the pieces of all streams in one
    :func:`~pipeline.trigger.process_many` call. The streams' trigger
    histories are complete once :meth:`run` returns.
    """

    def __init__(self) -> None:
        self._held: dict[int, tuple[DeviceStream, list[Frame]]] = {}

    def __len__(self) -> int:
        return sum(len(frames) for _, frames in self._held.values())

    def hold(self, stream: DeviceStream, frame: Frame) -> None:
        """Queue ``frame`` for ``stream``'s detector, after the stream's chunks held before."""
        entry = self._held.get(id(stream))
        if entry is None:
            entry = self._held[id(stream)] = (stream, [])
        entry[1].append(frame)

    def run(self) -> None:
        """Run every held chunk through its detector; the batch is empty afterwards."""
        held = list(self._held.values())
        self._held = {}
        pieces = [
            (stream.detector, f[0].time_ns, f[0].acc_m_s2)
            if len(f) == 1
            else (
                stream.detector,
                np.concatenate([frame.time_ns for frame in f]),
                np.concatenate([frame.acc_m_s2 for frame in f]),
            )
            for stream, f in held
        ]
        for (stream, _), touched in zip(held, process_many(pieces), strict=True):
            stream.detected(touched)
