"""Gaps and overlaps of a device's stored stream (RELIABILITY_TESTS B4/B5, SeisComP-style).

Computed from ``chunks`` alone, on demand (``GET /v1/devices/{device_id}/gaps``):

- a **gap** is a run of seqs missing between the lowest and the highest stored
  seq, ``(from_seq, to_seq)`` inclusive, with the time it leaves without data,
  from the last stamp before it to the first stamp after it;
- an **overlap** is a pair of stored chunks adjacent in seq order whose stamps
  overlap: the later chunk's first stamp is not after the earlier chunk's last
  one (a phone clock that stepped back, or a chunk resent under a new seq with
  other stamps). ``overlap_s`` is the earlier chunk's last stamp minus the
  later chunk's first one, so a repeated boundary stamp counts with 0 s.

What the assessment does with them (stated here, tested in
``tests/service/test_faults.py``): the chunks of an event go to the chain in
seq order, rows as the phone wrote them (CONTRACT §1). A gap is missing data:
:func:`pipeline.resample.resample_uniform` marks the grid samples inside it
invalid (NaN), never invented. Overlapping rows are the clock stepping back:
:func:`pipeline.resample.clean_stamps` keeps the rows of the chunk earlier in
seq order and drops the later chunk's rows that do not advance past them, so
the resolution is deterministic (first seq wins) whatever order the chunks
arrived in. The same ``(device_id, seq)`` with another payload is never an
overlap: it is refused at ingest and the first stored payload is kept.

Cost: one indexed scan of the device's ``(seq, t_first_ns, t_last_ns)``, no
payload read; the answer is capped at ``limit`` gaps and overlaps each.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from sqlalchemy import select
from sqlalchemy.orm import Session

from pipeline.units import NS_PER_S
from service.store.models import Chunk

REPORT_LIMIT = 1000
"""Gaps (and overlaps) listed at most per report; the counts are always complete."""


@dataclass(frozen=True)
class Gap:
    from_seq: int
    to_seq: int
    after_t_ns: int
    """Last stamp of the chunk before the gap."""
    before_t_ns: int
    """First stamp of the chunk after the gap."""

    @property
    def n_missing(self) -> int:
        return self.to_seq - self.from_seq + 1

    @property
    def duration_s(self) -> float:
        return (self.before_t_ns - self.after_t_ns) / NS_PER_S


@dataclass(frozen=True)
class Overlap:
    seq: int
    """The earlier chunk (seq order)."""
    next_seq: int
    overlap_s: float


@dataclass
class StreamReport:
    device_id: str
    n_stored: int = 0
    first_seq: int | None = None
    last_seq: int | None = None
    n_missing: int = 0
    n_gaps: int = 0
    n_overlaps: int = 0
    gaps: list[Gap] = field(default_factory=list)
    overlaps: list[Overlap] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        """No seq missing between the first and the last stored one."""
        return self.n_missing == 0


def stream_report(session: Session, device_id: str, *, limit: int = REPORT_LIMIT) -> StreamReport:
    """The device's gaps and overlaps (module docstring); read only."""
    rows = session.execute(
        select(Chunk.seq, Chunk.t_first_ns, Chunk.t_last_ns)
        .where(Chunk.device_id == device_id)
        .order_by(Chunk.seq)
    )
    report = StreamReport(device_id=device_id)
    prev = None
    for seq, t_first, t_last in rows:
        report.n_stored += 1
        if prev is None:
            report.first_seq = seq
        else:
            p_seq, _, p_last = prev
            if seq > p_seq + 1:
                report.n_gaps += 1
                report.n_missing += seq - p_seq - 1
                if len(report.gaps) < limit:
                    report.gaps.append(Gap(p_seq + 1, seq - 1, p_last, t_first))
            if t_first <= p_last:
                report.n_overlaps += 1
                if len(report.overlaps) < limit:
                    report.overlaps.append(Overlap(p_seq, seq, (p_last - t_first) / NS_PER_S))
        report.last_seq = seq
        prev = (seq, t_first, t_last)
    return report
