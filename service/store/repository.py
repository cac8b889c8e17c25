"""Store operations: everything the API, the transports and the workers read and write.

Each write function is one transaction: it commits on success and rolls back
on error, so a caller that got a return value knows the data is durable
(the HTTP ingest answers 2xx only after :func:`store_chunks` returned).
Read functions never commit. Problems the caller caused raise the
:mod:`service.errors` classes (``NotFound``, ``Conflict``, ``InvalidInput``).
"""

from __future__ import annotations

import hashlib
import math
import secrets
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import numpy as np
from sqlalchemy import (
    BigInteger,
    DateTime,
    Integer,
    LargeBinary,
    String,
    delete,
    func,
    select,
    text,
)
from sqlalchemy.exc import DBAPIError, IntegrityError
from sqlalchemy.orm import Session

from pipeline import contract
from pipeline.tagging import TAGS
from pipeline.times import iso_utc
from service.errors import Conflict, Forbidden, InvalidInput, NotFound, ServiceUnavailable
from service.store import records
from service.store.models import (
    EVENT_STATUSES,
    Assessment,
    Base,
    Building,
    Chunk,
    Device,
    Event,
    NoiseProfile,
    utc_now,
)
from service.wire import Frame, FrameKind, WireError

STORED_LOOKUP_BATCH = 500
"""Pairs (or token hashes) per query when a batch looks up what is stored."""

INGEST_DEVICE_COLUMNS = (
    Device.device_id,
    Device.building_id,
    Device.floor,
    Device.model,
    Device.nominal_rate_hz,
    Device.token_hash,
)
"""What :func:`devices_for_tokens` loads of a device."""

TOKEN_BYTES = 32
"""Entropy of a device token (``secrets.token_urlsafe(32)``: 43 characters)."""


def hash_token(token: str) -> str:
    """SHA-256 hex of a device token: what the store keeps instead of the token."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def ping(session: Session) -> None:
    """Raise unless the database answers a trivial query."""
    session.execute(text("SELECT 1"))


# --------------------------------------------------------------------------- buildings


def get_building(session: Session, building_id: str) -> Building | None:
    return session.get(Building, building_id)


def register_building(session: Session, doc: dict[str, Any]) -> tuple[Building, bool]:
    """Store a CONTRACT §2 document; ``(building, created)``.

    The same document again is a no-op (``created`` False); a different
    document for a stored ``building_id`` raises :class:`Conflict`, as a
    building's stories do not change under its stored assessments.
    """
    report = contract.validate_building(doc, "building")
    if not report.ok:
        raise InvalidInput("; ".join(report.problems), code="invalid_building")
    building_id = doc["building_id"]
    for _ in range(2):
        existing = session.get(Building, building_id)
        if existing is not None:
            if existing.doc != doc:
                raise Conflict(
                    f"building {building_id!r} is registered with a different document; "
                    "a changed building needs a new building_id",
                    code="building_conflict",
                )
            return existing, False
        building = Building(
            building_id=building_id,
            name=doc.get("name"),
            structure_type=doc["structure_type"],
            n_stories=len(doc["story_heights_m"]),
            doc=_json_safe(doc),
        )
        session.add(building)
        try:
            session.commit()
        except IntegrityError:  # registered concurrently: compare with that one
            session.rollback()
            continue
        return building, True
    raise ServiceUnavailable(f"building {building_id!r} is being registered concurrently")


def list_buildings(
    session: Session, *, tag: str | None = None
) -> list[tuple[Building, Assessment | None]]:
    """Every building with its latest assessment (``None`` if never assessed), by id.

    ``tag`` keeps the buildings whose latest assessment has that tag.
    """
    latest = latest_assessments(session)
    rows = session.scalars(select(Building).order_by(Building.building_id)).all()
    out = [(b, latest.get(b.building_id)) for b in rows]
    if tag is not None:
        out = [(b, a) for b, a in out if a is not None and a.tag == tag]
    return out


# --------------------------------------------------------------------------- devices


def register_device(session: Session, doc: dict[str, Any]) -> tuple[Device, str, bool]:
    """Register a phone (CONTRACT §1 metadata); ``(device, token, created)``.

    The building must be registered and the floor inside it. Registering an
    existing ``device_id`` again updates its metadata and rotates its token:
    the old token stops working; on another building or floor its ``placed_at``
    (the start of its probation) moves to now. The token is returned here only.
    """
    building_id = doc.get("building_id") if isinstance(doc, dict) else None
    building = session.get(Building, building_id) if isinstance(building_id, str) else None
    report = contract.validate_metadata(
        doc,
        "device",
        n_stories=None if building is None else building.n_stories,
        building_id=None if building is None else building.building_id,
    )
    if not report.ok:
        raise InvalidInput("; ".join(report.problems), code="invalid_device")
    if building is None:
        raise NotFound(
            f"building {building_id!r} is not registered; POST /v1/buildings first",
            code="unknown_building",
        )
    token = secrets.token_urlsafe(TOKEN_BYTES)
    now = utc_now()
    device = session.get(Device, doc["device_id"])
    created = device is None
    if device is None:
        device = Device(device_id=doc["device_id"], created_at=now)
        session.add(device)
    if created or (device.building_id, device.floor) != (building.building_id, int(doc["floor"])):
        device.placed_at = now  # a new place: its probation starts again
    device.building_id = building.building_id
    device.floor = int(doc["floor"])
    device.model = doc["model"]
    device.nominal_rate_hz = float(doc["nominal_rate_hz"])
    device.doc = _json_safe(doc)
    device.token_hash = hash_token(token)
    device.token_issued_at = now
    try:
        session.commit()
    except IntegrityError:
        session.rollback()
        raise Conflict(
            f"device {doc['device_id']!r} is being registered concurrently; retry",
            code="device_conflict",
        ) from None
    return device, token, created


def get_device(session: Session, device_id: str) -> Device | None:
    return session.get(Device, device_id)


def device_for_token(session: Session, token: str) -> Device | None:
    """The device a token was issued to, or ``None`` (unknown or rotated)."""
    return session.scalars(select(Device).where(Device.token_hash == hash_token(token))).first()


@dataclass(frozen=True)
class TokenDevice:
    """A device as the ingest path checks it, from :func:`devices_for_tokens`.

    The key fields as plain values (a message's checks read them without the ORM's
    attribute machinery) and ``device``, the detached ORM object the ingest listeners
    get, holding just :data:`INGEST_DEVICE_COLUMNS` (``doc`` and the times are not set).
    """

    device_id: str
    building_id: str
    floor: int
    token_hash: str
    device: Device
    row: tuple
    """The stored values it was built from: it is reused while the store still has them."""


def devices_for_tokens(
    session: Session,
    tokens: Iterable[str],
    known: dict[str, TokenDevice] | None = None,
) -> dict[str, TokenDevice]:
    """:func:`device_for_token` for many tokens in one query: ``{token: device}`` of the known.

    ``known`` (``{token_hash: device}``, the caller's, kept between calls) reuses an
    entry while the stored row still has the same values: the query runs every call,
    so a rotated token or a moved device is seen at once, but no ORM object is built
    per message (their construction, and the garbage collection it drives, was most of
    the cost of a batch). The query goes to the driver as it is: SQLAlchemy's expansion of
    a thousand ``IN`` parameters and its per-row result processing cost more than the
    query (the values are strings and numbers, which need no conversion).
    """
    known = {} if known is None else known
    by_hash = {hash_token(t): t for t in set(tokens)}
    found: dict[str, TokenDevice] = {}
    names = [column.key for column in INGEST_DEVICE_COLUMNS]
    hash_at = names.index("token_hash")
    hashes = sorted(by_hash)
    conn, mark = session.connection(), _placeholder(session)
    rows: list[tuple] = []
    for i in range(0, len(hashes), STORED_LOOKUP_BATCH):
        part = hashes[i : i + STORED_LOOKUP_BATCH]
        sql = (
            f"SELECT {', '.join(names)} FROM {Device.__tablename__} "
            f"WHERE token_hash IN {_marks(mark, len(part))}"
        )
        rows.extend(tuple(row) for row in conn.exec_driver_sql(sql, tuple(part)))
    for values in rows:
        token_hash = values[hash_at]
        entry = known.get(token_hash)
        if entry is None or entry.row != values:
            device = Device(**dict(zip(names, values, strict=True)))
            entry = known[token_hash] = TokenDevice(
                device.device_id, device.building_id, device.floor, token_hash, device, values
            )
        found[by_hash[token_hash]] = entry
    return found


def devices_of_building(session: Session, building_id: str) -> list[Device]:
    """The building's devices by floor, then id."""
    return list(
        session.scalars(
            select(Device)
            .where(Device.building_id == building_id)
            .order_by(Device.floor, Device.device_id)
        )
    )


# --------------------------------------------------------------------------- ingest


@dataclass(frozen=True)
class RejectedChunk:
    seq: int
    reason: str


@dataclass
class IngestReport:
    """What :func:`store_chunks` did with each chunk of one request."""

    device_id: str
    accepted: list[int] = field(default_factory=list)
    duplicate: list[int] = field(default_factory=list)
    rejected: list[RejectedChunk] = field(default_factory=list)
    accepted_frames: list[Frame] = field(default_factory=list, repr=False)
    outcomes: list[str] = field(default_factory=list, repr=False)
    """Per frame, in the order given: ``accepted``, ``duplicate`` or ``rejected``."""


def store_chunks(
    session: Session,
    device_id: str,
    frames: Sequence[Frame],
    *,
    received_at: datetime | None = None,
    attempts: int = 3,
) -> IngestReport:
    """Store a device's chunks once each, keyed by ``(device_id, seq)``; commits.

    A chunk whose seq is stored with the same payload is a *duplicate*
    (acknowledged, not stored again); with a different payload it is
    *rejected* and reported, never overwritten. Order does not matter: a
    late seq is stored like any other. Every frame must be a chunk of
    ``device_id``. A concurrent insert of the same seq is resolved by
    retrying the classification.
    """
    return store_chunks_of_devices(
        session, {device_id: frames}, received_at=received_at, attempts=attempts
    )[device_id]


def store_chunks_of_devices(
    session: Session,
    frames_by_device: Mapping[str, Sequence[Frame]],
    *,
    received_at: datetime | None = None,
    attempts: int = 3,
) -> dict[str, IngestReport]:
    """:func:`store_chunks` for several devices in ONE transaction; a report per device.

    What a message transport uses for the chunks it received together (one
    commit, one fsync, for all of them instead of one each); the rules per
    chunk are :func:`store_chunks`'. Nothing is committed unless all is.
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
    for attempt in range(attempts):
        try:
            return _store_chunks_once(session, frames_by_device, received_at)
        except IntegrityError:
            session.rollback()
            if attempt == attempts - 1:
                names = ", ".join(repr(d) for d in sorted(frames_by_device)[:3])
                raise ServiceUnavailable(
                    f"chunks of {names} are being stored concurrently; retry"
                ) from None
    raise AssertionError("unreachable")


def _store_chunks_once(
    session: Session, frames_by_device: Mapping[str, Sequence[Frame]], received_at: datetime
) -> dict[str, IngestReport]:
    keys = {(d, f.seq) for d, frames in frames_by_device.items() for f in frames}
    stored: dict[tuple[str, int], str] = {
        (d, seq): digest
        for d, seq, digest in _chunk_rows(session, "payload_sha256", keys)
        if (d, seq) in keys
    }
    received = _bind_value(session, Chunk.__table__.c.received_at, received_at)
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
    _insert_rows(session, Chunk.__tablename__, CHUNK_COLUMNS, new_rows)
    session.commit()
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
    conn, mark = session.connection(), _placeholder(session)
    for i in range(0, len(devices), STORED_LOOKUP_BATCH):
        for j in range(0, len(seqs), STORED_LOOKUP_BATCH):
            some_devices = devices[i : i + STORED_LOOKUP_BATCH]
            some_seqs = seqs[j : j + STORED_LOOKUP_BATCH]
            sql = (
                f"SELECT device_id, seq, {column} FROM {Chunk.__tablename__} "
                f"WHERE device_id IN {_marks(mark, len(some_devices))} "
                f"AND seq IN {_marks(mark, len(some_seqs))}"
            )
            yield from conn.exec_driver_sql(sql, (*some_devices, *some_seqs))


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
"""The columns of a stored chunk, in the order of :func:`_store_chunks_once`'s rows."""

ROWS_PER_INSERT = 500
"""Rows per multi-row ``INSERT`` (8 parameters each: well under SQLite's 32,766)."""

_PLACEHOLDERS = {"qmark": "?", "format": "%s", "pyformat": "%s"}
"""The positional parameter marker of each DBAPI paramstyle the store's drivers use
(sqlite3: ``qmark``; psycopg: ``pyformat``, which takes ``%s`` for positional values)."""


def _placeholder(session: Session) -> str:
    dialect = session.get_bind().dialect
    try:
        return _PLACEHOLDERS[dialect.paramstyle]
    except KeyError:
        raise ValueError(
            f"the {dialect.name} driver's paramstyle {dialect.paramstyle!r} is not one of "
            f"{sorted(_PLACEHOLDERS)}"
        ) from None


def _bind_value(session: Session, column, value: Any) -> Any:
    """``value`` as the column's type hands it to the driver (a SQLite ``DATETIME`` is text):
    what SQLAlchemy would send, computed once for a value every row of a batch shares."""
    dialect = session.get_bind().dialect
    process = column.type.dialect_impl(dialect).bind_processor(dialect)
    return value if process is None else process(value)


def _marks(mark: str, n: int) -> str:
    """``(?, ?, ?)``: ``n`` parameter markers in parentheses."""
    return f"({', '.join([mark] * n)})"


def _insert_rows(session: Session, table: str, columns: Sequence[str], rows: list[tuple]) -> None:
    """``rows`` into ``table`` in the session's transaction.

    On SQLite a multi-row ``INSERT ... VALUES (...), (...)``, :data:`ROWS_PER_INSERT` a
    statement, with the driver's own parameters, not an ``executemany``: SQLite steps (and
    releases the GIL) once per statement instead of once per row, and a thread that gives
    the GIL up a thousand times a batch waits for it as often while the workers run. On
    PostgreSQL (psycopg) a binary ``COPY`` (:func:`_copy_rows`). The values must be what
    the driver takes as they are (:func:`_bind_value` for the others).
    """
    if not rows:
        return
    if session.get_bind().dialect.driver == "psycopg":
        _copy_rows(session, table, columns, rows)
        return
    conn, one = session.connection(), _marks(_placeholder(session), len(columns))
    for i in range(0, len(rows), ROWS_PER_INSERT):
        part = rows[i : i + ROWS_PER_INSERT]
        sql = f"INSERT INTO {table} ({', '.join(columns)}) VALUES {', '.join([one] * len(part))}"
        conn.exec_driver_sql(sql, tuple(v for row in part for v in row))


_COPY_TYPES = {
    BigInteger: "int8",
    Integer: "int4",
    String: "text",  # varchar(n) shares text's binary form; the column's limit still applies
    LargeBinary: "bytea",
}
"""PostgreSQL's name for each column type a binary ``COPY`` writes (SQLAlchemy type classes)."""


def _copy_type(column) -> str:
    impl = getattr(column.type, "impl", column.type)  # a TypeDecorator's underlying type
    if isinstance(impl, DateTime):
        return "timestamptz" if impl.timezone else "timestamp"
    for kind, name in _COPY_TYPES.items():
        if isinstance(impl, kind):
            return name
    raise ValueError(f"column {column.name} of type {column.type!r} has no binary COPY type here")


def _copy_rows(session: Session, table: str, columns: Sequence[str], rows: list[tuple]) -> None:
    """``rows`` into ``table`` with one binary ``COPY ... FROM STDIN`` on the session's
    connection, inside its transaction.

    Measured on this machine's PostgreSQL (1000 rows of a 4 KB payload, one commit): 26-44 ms
    and 3 ms of client CPU, against 54-65 ms and 17-27 ms for the multi-row ``INSERT``. A
    driver error becomes SQLAlchemy's exception (``IntegrityError`` for a key stored
    meanwhile, which :func:`store_chunks_of_devices` retries; ``OperationalError`` for a
    server that went away, which the callers answer 503), as if SQLAlchemy had run it; a
    lost connection is invalidated so that the pool does not hand it out again.
    """
    table_columns = Base.metadata.tables[table].c
    types = [_copy_type(table_columns[name]) for name in columns]
    sql = f"COPY {table} ({', '.join(columns)}) FROM STDIN (FORMAT BINARY)"
    conn = session.connection()
    dialect = conn.dialect
    raw = conn.connection.driver_connection
    try:
        with raw.cursor() as cursor, cursor.copy(sql) as copy:
            copy.set_types(types)
            for row in rows:
                copy.write_row(row)
    except dialect.loaded_dbapi.Error as exc:
        lost = dialect.is_disconnect(exc, raw, None)
        if lost:
            conn.invalidate(exc)
        raise DBAPIError.instance(
            sql,
            None,
            exc,
            dialect.loaded_dbapi.Error,
            connection_invalidated=lost,
            dialect=dialect,
        ) from exc


def store_noise(
    session: Session, device_id: str, frame: Frame, *, received_at: datetime | None = None
) -> NoiseProfile:
    """Store a device's pre-event noise window with its per-axis statistics; commits."""
    if frame.kind is not FrameKind.NOISE:
        raise WireError(f"frame {frame.seq} is a {frame.kind.name.lower()}, not a noise window")
    if frame.device_id != device_id:
        raise Forbidden(
            f"noise names device {frame.device_id!r}; the token is for {device_id!r}",
            code="device_mismatch",
        )
    if frame.n < 2:
        raise WireError(
            f"a noise window needs at least 2 samples, got {frame.n}", code="noise_too_short"
        )
    acc = frame.acc_m_s2.astype(np.float64)
    mean = acc.mean(axis=0)
    std = acc.std(axis=0, ddof=1)
    span_s = (frame.t_last_ns - frame.t_first_ns) / 1e9
    profile = NoiseProfile(
        device_id=device_id,
        received_at=received_at or utc_now(),
        t_first_ns=frame.t_first_ns,
        t_last_ns=frame.t_last_ns,
        n_samples=frame.n,
        fs_hz=(frame.n - 1) / span_s,
        mean_x_m_s2=float(mean[0]),
        mean_y_m_s2=float(mean[1]),
        mean_z_m_s2=float(mean[2]),
        std_x_m_s2=float(std[0]),
        std_y_m_s2=float(std[1]),
        std_z_m_s2=float(std[2]),
        payload=frame.payload(),
    )
    session.add(profile)
    session.commit()
    return profile


def latest_noise_profile(session: Session, device_id: str) -> NoiseProfile | None:
    """The device's most recently received noise window, or ``None``."""
    return session.scalars(
        select(NoiseProfile)
        .where(NoiseProfile.device_id == device_id)
        .order_by(NoiseProfile.received_at.desc(), NoiseProfile.id.desc())
        .limit(1)
    ).first()


NoiseStats = tuple[tuple[float, float, float], tuple[float, float, float]]
"""A noise window's per-axis ``(mean, std)`` (m/s^2), what the detector takes."""


def latest_noise_stats(session: Session, device_ids: Iterable[str]) -> dict[str, NoiseStats]:
    """:func:`latest_noise_profile`'s mean and std for many devices, in one query per
    :data:`STORED_LOOKUP_BATCH` devices: ``{device_id: (mean, std)}`` of those with a window.

    For the workers, which look up every device new to them: one query per device was
    most of their cost on a fresh batch of phones (the payload is not read).
    """
    ids = sorted(set(device_ids))
    columns = (
        NoiseProfile.device_id,
        NoiseProfile.mean_x_m_s2,
        NoiseProfile.mean_y_m_s2,
        NoiseProfile.mean_z_m_s2,
        NoiseProfile.std_x_m_s2,
        NoiseProfile.std_y_m_s2,
        NoiseProfile.std_z_m_s2,
    )
    found: dict[str, NoiseStats] = {}
    for i in range(0, len(ids), STORED_LOOKUP_BATCH):
        rows = session.execute(
            select(*columns)
            .where(NoiseProfile.device_id.in_(ids[i : i + STORED_LOOKUP_BATCH]))
            # newest first, as latest_noise_profile: the first row of a device is its latest
            .order_by(NoiseProfile.received_at.desc(), NoiseProfile.id.desc())
        )
        for device_id, mx, my, mz, sx, sy, sz in rows:
            found.setdefault(device_id, ((mx, my, mz), (sx, sy, sz)))
    return found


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
    payload with :func:`service.wire.decode_payload`.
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
    (:meth:`~service.wire.Frame.of_stored`), without an ORM object per chunk, which was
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
    """Expire chunks whose last stamp is before ``t_last_before_ns``; commits; count deleted."""
    query = delete(Chunk).where(Chunk.t_last_ns < t_last_before_ns)
    if device_id is not None:
        query = query.where(Chunk.device_id == device_id)
    result = session.execute(query)
    session.commit()
    return int(result.rowcount or 0)


# --------------------------------------------------------------------------- events, assessments


def open_event(
    session: Session,
    building_id: str,
    start_time: datetime,
    *,
    end_time: datetime | None = None,
    status: str = "open",
    detected_at: datetime | None = None,
) -> Event:
    """Record a detected event of a building; commits."""
    _check_status(status)
    if session.get(Building, building_id) is None:
        raise NotFound(f"building {building_id!r} is not registered", code="unknown_building")
    now = utc_now()
    event = Event(
        building_id=building_id,
        start_time=start_time,
        end_time=end_time,
        status=status,
        detected_at=detected_at or now,
        updated_at=now,
    )
    session.add(event)
    session.commit()
    return event


def update_event(
    session: Session,
    event_id: int,
    *,
    end_time: datetime | None = None,
    status: str | None = None,
) -> Event:
    """Set an event's end and/or status; commits."""
    event = session.get(Event, event_id)
    if event is None:
        raise NotFound(f"event {event_id} does not exist", code="unknown_event")
    if status is not None:
        _check_status(status)
        event.status = status
    if end_time is not None:
        event.end_time = end_time
    event.updated_at = utc_now()
    session.commit()
    return event


def _check_status(status: str) -> None:
    if status not in EVENT_STATUSES:
        raise ValueError(f"event status {status!r} is not one of {EVENT_STATUSES}")


def save_assessment(
    session: Session,
    building_id: str,
    result: dict[str, Any],
    *,
    event_id: int | None = None,
    created_at: datetime | None = None,
) -> tuple[Event, Assessment]:
    """Store one assessment (CONTRACT §3, plus ``provenance``) and its event in ONE transaction.

    ``result`` is what :func:`pipeline.chain.assess` returns; its
    ``provenance`` (effective config included) goes to its own column, its
    ``records`` (``keep_records``), when present, to ``floor_records``
    (:func:`service.store.records.add_floor_records`), in the same transaction. With
    ``event_id`` the assessment joins that event (a re-assessment after late
    data, or the detector's event), which becomes ``assessed``; without it
    a new event is made from ``result["event"]``. Non-finite floats are
    stored as null (JSON has no NaN).
    """
    if result.get("building_id") != building_id:
        raise ValueError(
            f"result is for building {result.get('building_id')!r}, not {building_id!r}"
        )
    tag = result.get("tag")
    if tag not in TAGS:
        raise ValueError(f"result tag {tag!r} is not one of {TAGS}")
    max_peak = result.get("max_peak_idr")
    if max_peak is not None and not (math.isfinite(max_peak) and max_peak >= 0):
        raise ValueError(f"result max_peak_idr {max_peak!r} is not a non-negative number")
    now = created_at or utc_now()
    try:
        if event_id is None:
            window = result.get("event") or {}
            if not window.get("start"):
                raise ValueError("result has no event start and no event_id was given")
            event = Event(
                building_id=building_id,
                start_time=parse_iso_utc(window["start"]),
                end_time=parse_iso_utc(window["end"]) if window.get("end") else None,
                status="assessed",
                detected_at=now,
                updated_at=now,
            )
            session.add(event)
            session.flush()
        else:
            event = session.get(Event, event_id)
            if event is None or event.building_id != building_id:
                raise NotFound(
                    f"event {event_id} of building {building_id!r} does not exist",
                    code="unknown_event",
                )
            event.status = "assessed"
            event.updated_at = now
        doc = {k: v for k, v in result.items() if k not in ("provenance", "records")}
        if not doc.get("event") and event.start_time and event.end_time:
            # the chain found no shaking in the data (an "unknown" result without its own
            # window): the stored document carries the detector's event, as CONTRACT §3 asks
            doc["event"] = {
                "start": iso_utc(event.start_time.timestamp()),
                "end": iso_utc(event.end_time.timestamp()),
            }
        assessment = Assessment(
            building_id=building_id,
            event_id=event.id,
            created_at=now,
            tag=tag,
            max_peak_idr=None if max_peak is None else float(max_peak),
            result=_json_safe(doc),
            provenance=_json_safe(result.get("provenance") or {}),
        )
        session.add(assessment)
        if result.get("records") is not None:
            session.flush()
            records.add_floor_records(session, assessment.id, result["records"])
        session.commit()
    except BaseException:
        session.rollback()
        raise
    return event, assessment


def _latest_ranked():
    """Assessments ranked per building: 1 = latest event, newest assessment of it."""
    return (
        select(
            Assessment.id.label("assessment_id"),
            func.row_number()
            .over(
                partition_by=Assessment.building_id,
                order_by=(Event.start_time.desc(), Assessment.id.desc()),
            )
            .label("rank"),
        )
        .join(Event, Event.id == Assessment.event_id)
        .subquery()
    )


def latest_assessments(session: Session) -> dict[str, Assessment]:
    """Per building, the newest assessment of its latest event."""
    ranked = _latest_ranked()
    rows = session.scalars(
        select(Assessment)
        .join(ranked, ranked.c.assessment_id == Assessment.id)
        .where(ranked.c.rank == 1)
    )
    return {a.building_id: a for a in rows}


def latest_assessment(session: Session, building_id: str) -> Assessment | None:
    """The newest assessment of the building's latest event (CONTRACT §5), or ``None``."""
    return session.scalars(
        select(Assessment)
        .join(Event, Event.id == Assessment.event_id)
        .where(Assessment.building_id == building_id)
        .order_by(Event.start_time.desc(), Assessment.id.desc())
        .limit(1)
    ).first()


def assessments_of_building(
    session: Session,
    building_id: str,
    *,
    starttime: datetime | None = None,
    endtime: datetime | None = None,
    limit: int = 100,
) -> list[Assessment]:
    """A building's assessments, newest first (latest event first, then newest run).

    ``starttime``/``endtime`` keep assessments of events that started in
    ``[starttime, endtime]`` (FDSN event-service semantics).
    """
    query = (
        select(Assessment)
        .join(Event, Event.id == Assessment.event_id)
        .where(Assessment.building_id == building_id)
    )
    query = _time_filter(query, starttime, endtime)
    return list(
        session.scalars(query.order_by(Event.start_time.desc(), Assessment.id.desc()).limit(limit))
    )


def list_events(
    session: Session,
    *,
    starttime: datetime | None = None,
    endtime: datetime | None = None,
    building_id: str | None = None,
    limit: int = 100,
) -> list[Event]:
    """Events that started in ``[starttime, endtime]``, latest first."""
    query = select(Event)
    if building_id is not None:
        query = query.where(Event.building_id == building_id)
    query = _time_filter(query, starttime, endtime)
    return list(
        session.scalars(query.order_by(Event.start_time.desc(), Event.id.desc()).limit(limit))
    )


def _time_filter(query, starttime: datetime | None, endtime: datetime | None):
    if starttime is not None:
        query = query.where(Event.start_time >= starttime)
    if endtime is not None:
        query = query.where(Event.start_time <= endtime)
    return query


# --------------------------------------------------------------------------- helpers


def parse_iso_utc(stamp: str) -> datetime:
    """``2027-01-01T00:00:30.000Z`` (CONTRACT §3) to an aware UTC datetime."""
    try:
        value = datetime.fromisoformat(stamp.replace("Z", "+00:00"))
    except (AttributeError, ValueError):
        raise ValueError(f"time {stamp!r} is not ISO-8601") from None
    if value.tzinfo is None:
        raise ValueError(f"time {stamp!r} has no zone; CONTRACT times end in Z")
    return value.astimezone(UTC)


def _json_safe(value: Any) -> Any:
    """Plain JSON: numpy scalars to Python, tuples to lists, non-finite floats to None."""
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_safe(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return value if math.isfinite(value) else None
    return value
