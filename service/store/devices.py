"""Devices: registration (token rotation, placement) and the lookups by id, token and building.

A device's token is kept as its SHA-256 (:func:`hash_token`); the token itself is
returned once, by :func:`register_device`. Nothing here commits: the caller's unit of
work does (:func:`service.store.transactions.unit_of_work`).
"""

from __future__ import annotations

import hashlib
import secrets
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from pipeline import contract
from protocol.errors import InvalidInput
from service.errors import Conflict, NotFound
from service.store import sql
from service.store.models import Building, Device, utc_now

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


def register_device(session: Session, doc: dict[str, Any]) -> tuple[Device, str, bool]:
    """Register a phone (CONTRACT §1 metadata); ``(device, token, created)``.

    The building must be registered and the floor inside it. Registering an
    existing ``device_id`` again updates its metadata and rotates its token:
    the old token stops working; on another building or floor its ``placed_at``
    (the start of its probation) moves to now. The token is returned here only.
    A concurrent registration of the same device (or token) is a :class:`Conflict`,
    raised at the flush here, before the caller commits.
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
    device.doc = sql.json_safe(doc)
    device.token_hash = hash_token(token)
    device.token_issued_at = now
    try:
        session.flush()
    except IntegrityError:  # the caller's unit of work rolls back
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
    conn, mark = session.connection(), sql.placeholder(session)
    rows: list[tuple] = []
    for i in range(0, len(hashes), sql.STORED_LOOKUP_BATCH):
        part = hashes[i : i + sql.STORED_LOOKUP_BATCH]
        statement = (
            f"SELECT {', '.join(names)} FROM {Device.__tablename__} "
            f"WHERE token_hash IN {sql.marks(mark, len(part))}"
        )
        rows.extend(tuple(row) for row in conn.exec_driver_sql(statement, tuple(part)))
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


def devices_by_id(session: Session, device_ids: Iterable[str]) -> list[Device]:
    """The stored devices among ``device_ids``, sorted by id (Python's order of the ids)."""
    rows = session.scalars(select(Device).where(Device.device_id.in_(list(device_ids))))
    return sorted(rows, key=lambda d: d.device_id)
