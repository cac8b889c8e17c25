"""Buildings: registration of a CONTRACT §2 document, and the lookups.

Nothing here commits: the caller's unit of work does
(:func:`service.store.transactions.unit_of_work`).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from pipeline import contract
from protocol.errors import InvalidInput
from service.errors import Conflict
from service.store import sql
from service.store.assessments import latest_assessments
from service.store.models import Assessment, Building


def get_building(session: Session, building_id: str) -> Building | None:
    return session.get(Building, building_id)


def building_docs(session: Session, building_ids: Iterable[str]) -> dict[str, dict[str, Any]]:
    """Building id -> its ``building.json`` document, for the ids that are registered."""
    ids = sorted(set(building_ids))
    rows = session.scalars(select(Building).where(Building.building_id.in_(ids)))
    return {b.building_id: b.doc for b in rows}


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
    existing = session.get(Building, building_id)
    created = False
    if existing is None:
        # ON CONFLICT DO NOTHING: a concurrent registration of the same id is compared below
        inserted = session.execute(
            sql.dialect_insert(session, Building)
            .values(
                building_id=building_id,
                name=doc.get("name"),
                structure_type=doc["structure_type"],
                n_stories=len(doc["story_heights_m"]),
                doc=sql.json_safe(doc),
            )
            .on_conflict_do_nothing(index_elements=["building_id"])
            .returning(Building.building_id)
        )
        created = inserted.first() is not None
        existing = session.get(Building, building_id)
    if not created and existing.doc != doc:
        raise Conflict(
            f"building {building_id!r} is registered with a different document; "
            "a changed building needs a new building_id",
            code="building_conflict",
        )
    return existing, created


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
