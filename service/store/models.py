"""The database schema: SQLAlchemy 2.x typed ORM models.

Tables (Alembic creates and evolves them, :mod:`service.migrations`; a model
change needs a new migration, and ``tests/service/test_migrations.py`` fails
when the two disagree):

``buildings``       a registered CONTRACT §2 document plus its searchable columns;
``devices``         a registered phone (CONTRACT §1 metadata), its floor and the
                    SHA-256 of its ingest token (the token itself is never stored);
``noise_profiles``  pre-event stationary noise windows a device sent, with per-axis
                    mean and standard deviation and the raw window;
``chunks``          every accepted chunk, keyed by ``(device_id, seq)``, the payload
                    in the wire's stored layout (:func:`protocol.wire.decode_payload`);
``events``          detected events of a building (start, end, status);
``assessments``     CONTRACT §3 results of an event, with the chain's provenance;
``floor_records``   the fused floor records of an assessment, compressed, one row each
                    (:mod:`service.store.records`);
``building_leases`` which worker owns a building (``quaketag worker``), until when.

Times are timezone-aware UTC (:class:`UTCDateTime`); sample stamps are int64
UNIX epoch nanoseconds, as on the wire.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    CheckConstraint,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
)
from sqlalchemy.dialects.postgresql import JSONB
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship
from sqlalchemy.types import TypeDecorator

from pipeline.tagging import TAGS

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}
"""Constraint names fixed by convention, so migrations (and SQLite batch moves) can name them."""

ID_LENGTH = 64
"""Device and building ids are ``[A-Za-z0-9._-]{1,64}`` (CONTRACT §1)."""

EVENT_STATUSES = ("open", "closed", "assessed", "failed")
"""``open``: triggered, still shaking or within the quiet time; ``closed``: ended, not yet
assessed; ``assessed``: at least one assessment row; ``failed``: the chain could not run."""

JSONDoc = JSON().with_variant(JSONB(), "postgresql")
"""A JSON document column: JSONB on PostgreSQL, JSON text elsewhere."""


class UTCDateTime(TypeDecorator[datetime]):
    """A timezone-aware UTC timestamp on every backend.

    PostgreSQL stores ``timestamptz``; SQLite has no time zones, so the value
    is stored as naive UTC and made aware again when read. Naive input is
    refused: a time without a zone is a bug waiting for a daylight-saving day.
    """

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError(f"datetime {value!r} has no time zone; pass an aware UTC time")
        value = value.astimezone(UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def utc_now() -> datetime:
    """The current time, aware UTC."""
    return datetime.now(UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)


class Building(Base):
    """A registered building: the CONTRACT §2 document as sent, and columns to query."""

    __tablename__ = "buildings"

    building_id: Mapped[str] = mapped_column(String(ID_LENGTH), primary_key=True)
    name: Mapped[str | None] = mapped_column(String(200))
    structure_type: Mapped[str] = mapped_column(String(64))
    n_stories: Mapped[int] = mapped_column(Integer)
    doc: Mapped[dict[str, Any]] = mapped_column(JSONDoc)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)

    devices: Mapped[list[Device]] = relationship(back_populates="building", passive_deletes=True)


class Device(Base):
    """A registered phone; ``token_hash`` is the SHA-256 hex of its ingest token."""

    __tablename__ = "devices"

    device_id: Mapped[str] = mapped_column(String(ID_LENGTH), primary_key=True)
    building_id: Mapped[str] = mapped_column(
        ForeignKey("buildings.building_id", ondelete="CASCADE"), index=True
    )
    floor: Mapped[int] = mapped_column(Integer)
    model: Mapped[str] = mapped_column(String(200))
    nominal_rate_hz: Mapped[float] = mapped_column(Float)
    doc: Mapped[dict[str, Any]] = mapped_column(JSONDoc)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)
    token_issued_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)
    placed_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)
    """When it was registered on its current building and floor: its probation starts here
    (:func:`service.workers.assessment.devices_on_probation`)."""

    building: Mapped[Building] = relationship(back_populates="devices")

    __table_args__ = (CheckConstraint("floor >= 0", name="floor_non_negative"),)


class NoiseProfile(Base):
    """One pre-event stationary noise window of a device (seed §5.2.1).

    ``mean_*``/``std_*`` (m/s^2) per phone axis; the standard deviation uses
    ``ddof=1``. ``fs_hz`` is the window's effective rate, (n - 1) / span.
    ``payload`` holds the raw window in the wire's stored layout.
    """

    __tablename__ = "noise_profiles"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    device_id: Mapped[str] = mapped_column(ForeignKey("devices.device_id", ondelete="CASCADE"))
    received_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)
    t_first_ns: Mapped[int] = mapped_column(BigInteger)
    t_last_ns: Mapped[int] = mapped_column(BigInteger)
    n_samples: Mapped[int] = mapped_column(Integer)
    fs_hz: Mapped[float] = mapped_column(Float)
    mean_x_m_s2: Mapped[float] = mapped_column(Float)
    mean_y_m_s2: Mapped[float] = mapped_column(Float)
    mean_z_m_s2: Mapped[float] = mapped_column(Float)
    std_x_m_s2: Mapped[float] = mapped_column(Float)
    std_y_m_s2: Mapped[float] = mapped_column(Float)
    std_z_m_s2: Mapped[float] = mapped_column(Float)
    payload: Mapped[bytes] = mapped_column(LargeBinary)

    __table_args__ = (Index("ix_noise_profiles_device_received", "device_id", "received_at"),)


class Chunk(Base):
    """An accepted chunk: ``(device_id, seq)`` once, payload never overwritten."""

    __tablename__ = "chunks"

    device_id: Mapped[str] = mapped_column(
        ForeignKey("devices.device_id", ondelete="CASCADE"), primary_key=True
    )
    seq: Mapped[int] = mapped_column(BigInteger, primary_key=True, autoincrement=False)
    t_first_ns: Mapped[int] = mapped_column(BigInteger)
    t_last_ns: Mapped[int] = mapped_column(BigInteger)
    n_samples: Mapped[int] = mapped_column(Integer)
    payload_sha256: Mapped[str] = mapped_column(String(64))
    payload: Mapped[bytes] = mapped_column(LargeBinary)
    received_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)

    __table_args__ = (
        Index("ix_chunks_device_t_first", "device_id", "t_first_ns"),
        Index("ix_chunks_received_at", "received_at"),
    )


class Event(Base):
    """A detected event of one building; ``end_time`` is null while it is open."""

    __tablename__ = "events"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    building_id: Mapped[str] = mapped_column(
        ForeignKey("buildings.building_id", ondelete="CASCADE")
    )
    start_time: Mapped[datetime] = mapped_column(UTCDateTime)
    end_time: Mapped[datetime | None] = mapped_column(UTCDateTime)
    status: Mapped[str] = mapped_column(String(16))
    detected_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)

    __table_args__ = (
        Index("ix_events_building_start", "building_id", "start_time"),
        Index("ix_events_start_time", "start_time"),
        CheckConstraint(
            "status IN (" + ", ".join(f"'{s}'" for s in EVENT_STATUSES) + ")", name="status"
        ),
    )


class Assessment(Base):
    """One run of the chain on an event: the CONTRACT §3 ``result`` and its ``provenance``."""

    __tablename__ = "assessments"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    building_id: Mapped[str] = mapped_column(
        ForeignKey("buildings.building_id", ondelete="CASCADE")
    )
    event_id: Mapped[int] = mapped_column(ForeignKey("events.id", ondelete="CASCADE"), index=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)
    tag: Mapped[str] = mapped_column(String(8))
    max_peak_idr: Mapped[float | None] = mapped_column(Float)
    result: Mapped[dict[str, Any]] = mapped_column(JSONDoc)
    provenance: Mapped[dict[str, Any]] = mapped_column(JSONDoc)

    event: Mapped[Event] = relationship()

    __table_args__ = (
        Index("ix_assessments_building_created", "building_id", "created_at"),
        CheckConstraint("tag IN (" + ", ".join(f"'{t}'" for t in TAGS) + ")", name="tag"),
    )


class FloorRecordsRow(Base):
    """The chain's fused floor records of one assessment (``keep_records``), written with it.

    ``payload`` is ``encoding``'s bytes (:mod:`service.store.records`); one row per
    assessment, gone with it.
    """

    __tablename__ = "floor_records"

    assessment_id: Mapped[int] = mapped_column(
        ForeignKey("assessments.id", ondelete="CASCADE"), primary_key=True
    )
    encoding: Mapped[str] = mapped_column(String(32))
    payload: Mapped[bytes] = mapped_column(LargeBinary)


class BuildingLease(Base):
    """Which worker owns a building's detection and assessment, until when (``quaketag worker``).

    A worker owns a building while ``owner`` is its name; it renews
    ``lease_expires_at`` every poll. Another worker takes the building over
    only once the lease has expired (:mod:`service.store.leases`). ``owner``
    null: released, free to take.
    """

    __tablename__ = "building_leases"

    building_id: Mapped[str] = mapped_column(
        ForeignKey("buildings.building_id", ondelete="CASCADE"), primary_key=True
    )
    owner: Mapped[str | None] = mapped_column(String(128))
    lease_expires_at: Mapped[datetime] = mapped_column(UTCDateTime)
    heartbeat_at: Mapped[datetime] = mapped_column(UTCDateTime)
    acquired_at: Mapped[datetime] = mapped_column(UTCDateTime)

    __table_args__ = (Index("ix_building_leases_owner", "owner"),)
