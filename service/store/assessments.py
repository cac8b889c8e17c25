"""Assessments: a building's CONTRACT §3 results, per event, and which one is the latest.

The latest assessment of a building is the newest assessment of its latest event
(CONTRACT §5): a late re-assessment of an older event does not replace it. Nothing here
commits: the caller's unit of work does (:func:`service.store.transactions.unit_of_work`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from pipeline.tagging import TAGS
from pipeline.times import iso_utc
from service.errors import NotFound
from service.store import events, records, sql
from service.store.models import Assessment, Event, utc_now


def save_assessment(
    session: Session,
    building_id: str,
    result: dict[str, Any],
    *,
    event_id: int | None = None,
    created_at: datetime | None = None,
) -> tuple[Event, Assessment]:
    """Store one assessment (CONTRACT §3, plus ``provenance``) and set its event ``assessed``.

    ``result`` is what :func:`pipeline.chain.assess` returns; its
    ``provenance`` (effective config included) goes to its own column, its
    ``records`` (``keep_records``), when present, to ``floor_records``
    (:func:`service.store.records.add_floor_records`). With
    ``event_id`` the assessment joins that event (a re-assessment after late
    data, or the detector's event), which becomes ``assessed``; without it
    a new event is made from ``result["event"]``. Non-finite floats are
    stored as null (JSON has no NaN). Both rows are written in the caller's transaction,
    which commits them together (the result transaction, service/DURABILITY.md §3).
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
        result=sql.json_safe(doc),
        provenance=sql.json_safe(result.get("provenance") or {}),
    )
    session.add(assessment)
    session.flush()
    if result.get("records") is not None:
        records.add_floor_records(session, assessment.id, result["records"])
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
    query = events.started_within(query, starttime, endtime)
    return list(
        session.scalars(query.order_by(Event.start_time.desc(), Assessment.id.desc()).limit(limit))
    )


def newest_of_events(session: Session, event_ids: Sequence[int]) -> dict[int, Assessment]:
    """Event id -> its newest assessment, for the events of ``event_ids`` that have one."""
    if not event_ids:
        return {}
    query = select(Assessment).where(Assessment.event_id.in_(event_ids)).order_by(Assessment.id)
    return {a.event_id: a for a in session.scalars(query)}


def parse_iso_utc(stamp: str) -> datetime:
    """``2027-01-01T00:00:30.000Z`` (CONTRACT §3) to an aware UTC datetime."""
    try:
        value = datetime.fromisoformat(stamp.replace("Z", "+00:00"))
    except (AttributeError, ValueError):
        raise ValueError(f"time {stamp!r} is not ISO-8601") from None
    if value.tzinfo is None:
        raise ValueError(f"time {stamp!r} has no zone; CONTRACT times end in Z")
    return value.astimezone(UTC)
