"""Chunks: storing a batch once per ``(device_id, seq)``, and the reads by window, key and device.

The ingest's write (:func:`store_chunks_of_devices`) and the workers' key lookups use the
driver's own statements (:mod:`service.store.sql`); the rest is the ORM. Nothing here
commits: the caller's unit of work does (ingest's is
:func:`service.store.transactions.commit_chunks`).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime

from sqlalchemy import delete, or_, select
from sqlalchemy.orm import Session

from protocol.errors import WireError
from protocol.wire import Frame, FrameKind
from service.errors import Forbidden
from service.store import sql
from service.store.models import Chunk, Device, utc_now


@dataclass(frozen=True)
class RejectedChunk:
    seq: int
    reason: str


@dataclass
class IngestReport:
    """What :func:`store_chunks_of_devices` did with the chunks of one device (or request)."""

    device_id: str
    accepted: list[int] = field(default_factory=list)
    duplicate: list[int] = field(default_factory=list)
    rejected: list[RejectedChunk] = field(default_factory=list)
    accepted_frames: list[Frame] = field(default_factory=list, repr=False)
    outcomes: list[str] = field(default_factory=list, repr=False)
    """Per frame, in the order given: ``accepted``, ``duplicate`` or ``rejected``."""


def store_chunks_of_devices(
    session: Session,
    frames_by_device: Mapping[str, Sequence[Frame]],
    *,
    received_at: datetime | None = None,
) -> dict[str, IngestReport]:
    """Store each device's chunks once each, keyed by ``(device_id, seq)``; a report per
    device. In the caller's transaction (one for all the devices: one commit, one fsync).

    A chunk whose seq is stored with the same payload is a *duplicate*
    (acknowledged, not stored again); with a different payload it is
    *rejected* and reported, never overwritten. Order does not matter: a
    late seq is stored like any other. Every frame must be a chunk of the device it is
    listed under. Frames are classified in the order given, so a seq given twice is
    ``accepted`` the first time. A seq inserted meanwhile by a concurrent transaction
    raises :class:`~sqlalchemy.exc.IntegrityError`, which spoils the transaction:
    :func:`service.store.transactions.commit_chunks` rolls back and classifies again.
    """
    for device_id, frames in frames_by_device.items():
        for frame in frames:
            if frame.kind is not FrameKind.CHUNK:
                raise WireError(f"frame {frame.seq} is a {frame.kind.name.lower()}, not a chunk")
            if frame.device_id != device_id:
                raise Forbidden(
                    f"chunk {frame.seq} names device {frame.device_id!r}; "
                    f"the token is for {device_id!r}",
                    code="device_mismatch",
                )
    received_at = received_at or utc_now()
    keys = {(d, f.seq) for d, frames in frames_by_device.items() for f in frames}
    stored: dict[tuple[str, int], str] = {
        (d, seq): digest
        for d, seq, digest in _chunk_rows(session, "payload_sha256", keys)
        if (d, seq) in keys
    }
    received = sql.bind_value(session, Chunk.__table__.c.received_at, received_at)
    reports: dict[str, IngestReport] = {}
    new_rows: list[tuple] = []
    for device_id, frames in frames_by_device.items():
        report = reports[device_id] = IngestReport(device_id=device_id)
        for frame in frames:
            digest = frame.payload_sha256()
            known = stored.get((device_id, frame.seq))
            if known == digest:
                report.duplicate.append(frame.seq)
                report.outcomes.append("duplicate")
            elif known is not None:
                report.outcomes.append("rejected")
                report.rejected.append(
                    RejectedChunk(
                        frame.seq, f"seq {frame.seq} is stored with a different payload (kept)"
                    )
                )
            else:
                # CHUNK_COLUMNS' order
                new_rows.append(
                    (
                        device_id,
                        frame.seq,
                        frame.t_first_ns,
                        frame.t_last_ns,
                        frame.n,
                        digest,
                        frame.payload(),
                        received,
                    )
                )
                stored[(device_id, frame.seq)] = digest
                report.accepted.append(frame.seq)
                report.accepted_frames.append(frame)
                report.outcomes.append("accepted")
    sql.insert_rows(session, Chunk.__tablename__, CHUNK_COLUMNS, new_rows)
    return reports


def _chunk_rows(session: Session, column: str, keys: set[tuple[str, int]]) -> Iterator[tuple]:
    """``(device_id, seq, <column>)`` of the stored chunks whose device and seq are among
    ``keys``' (a superset of the keys: the caller keeps the pairs it asked for).

    ``device_id IN (...) AND seq IN (...)``: a tenth of the time of a row-value ``IN`` on
    SQLite. A batch's phones send about the same seqs, so the superset stays small; the
    lists are cut to keep under SQLite's 32,766 parameters per statement. The driver's own
    query, as in :func:`devices_for_tokens`.
    """
    devices = sorted({d for d, _ in keys})
    seqs = sorted({seq for _, seq in keys})
    conn, mark = session.connection(), sql.placeholder(session)
    for i in range(0, len(devices), sql.STORED_LOOKUP_BATCH):
        for j in range(0, len(seqs), sql.STORED_LOOKUP_BATCH):
            some_devices = devices[i : i + sql.STORED_LOOKUP_BATCH]
            some_seqs = seqs[j : j + sql.STORED_LOOKUP_BATCH]
            statement = (
                f"SELECT device_id, seq, {column} FROM {Chunk.__tablename__} "
                f"WHERE device_id IN {sql.marks(mark, len(some_devices))} "
                f"AND seq IN {sql.marks(mark, len(some_seqs))}"
            )
            yield from conn.exec_driver_sql(statement, (*some_devices, *some_seqs))


CHUNK_COLUMNS = (
    "device_id",
    "seq",
    "t_first_ns",
    "t_last_ns",
    "n_samples",
    "payload_sha256",
    "payload",
    "received_at",
)
"""The columns of a stored chunk, in the order of :func:`store_chunks_of_devices`' rows."""


def chunks_in_range(
    session: Session,
    device_id: str,
    start_ns: int | None = None,
    end_ns: int | None = None,
) -> list[Chunk]:
    """A device's chunks overlapping ``[start_ns, end_ns]`` (either open), in seq order.

    Seq order is the phone's write order: with a clock that stepped back,
    a later chunk can start before an earlier one ends, and concatenating by
    seq reproduces the recording row for row (CONTRACT §1). Decode each
    payload with :func:`protocol.wire.decode_payload`.
    """
    query = select(Chunk).where(Chunk.device_id == device_id)
    if end_ns is not None:
        query = query.where(Chunk.t_first_ns <= end_ns)
    if start_ns is not None:
        query = query.where(Chunk.t_last_ns >= start_ns)
    return list(session.scalars(query.order_by(Chunk.seq)))


def chunk_frames(session: Session, keys: Iterable[tuple[str, int]]) -> dict[str, list[Frame]]:
    """The stored chunks of ``(device_id, seq)`` keys as frames: ``{device_id: frames}`` in
    seq order, keys not stored left out.

    What a ``quaketag worker`` reads every poll (thousands of chunks under load): the
    ingest's stored-key lookup (:func:`_chunk_rows`) and frames over the stored payloads
    (:meth:`~protocol.wire.Frame.of_stored`), without an ORM object per chunk, which was
    most of a worker's time per chunk.
    """
    wanted = set(keys)
    out: dict[str, list[Frame]] = {}
    for device_id, seq, payload in _chunk_rows(session, "payload", wanted):
        if (device_id, seq) in wanted:
            frame = Frame.of_stored(device_id, seq, bytes(payload))
            out.setdefault(device_id, []).append(frame)
    for frames in out.values():
        frames.sort(key=lambda f: f.seq)
    return out


def stored_seqs(session: Session, device_id: str) -> list[int]:
    """Every stored seq of a device, ascending (for gap reports and resume)."""
    return list(
        session.scalars(select(Chunk.seq).where(Chunk.device_id == device_id).order_by(Chunk.seq))
    )


def delete_chunks_before(
    session: Session, t_last_before_ns: int, *, device_id: str | None = None
) -> int:
    """Expire chunks whose last stamp is before ``t_last_before_ns``; the count deleted."""
    query = delete(Chunk).where(Chunk.t_last_ns < t_last_before_ns)
    if device_id is not None:
        query = query.where(Chunk.device_id == device_id)
    result = session.execute(query)
    return int(result.rowcount or 0)


def received_keys(session: Session, since: datetime) -> list[tuple[str, int, datetime, str]]:
    """``(device_id, seq, received_at, building_id)`` of the chunks received at or after
    ``since``: what a ``quaketag worker`` polls (no payload read)."""
    return [
        tuple(row)
        for row in session.execute(
            select(Chunk.device_id, Chunk.seq, Chunk.received_at, Device.building_id)
            .join(Device, Device.device_id == Chunk.device_id)
            .where(Chunk.received_at >= since)
        )
    ]


def history_keys(
    session: Session, device_ids: Sequence[str], *, received_since: datetime, from_ns: int | None
) -> list[tuple[str, int]]:
    """``(device_id, seq)`` of the devices' chunks received since ``received_since`` or (with
    ``from_ns``) whose last stamp is at or after ``from_ns``: a restart's history."""
    condition = Chunk.received_at >= received_since
    if from_ns is not None:
        condition = or_(condition, Chunk.t_last_ns >= from_ns)
    keys = session.execute(
        select(Chunk.device_id, Chunk.seq).where(Chunk.device_id.in_(list(device_ids)), condition)
    )
    return [tuple(k) for k in keys]


def buildings_received_since(session: Session, since: datetime) -> list[str]:
    """The buildings with chunks received at or after ``since`` (any order)."""
    return list(
        session.scalars(
            select(Device.building_id)
            .join(Chunk, Chunk.device_id == Device.device_id)
            .where(Chunk.received_at >= since)
            .distinct()
        )
    )
