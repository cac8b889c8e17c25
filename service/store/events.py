"""Events: a building's detected shaking: ``open``, ``closed``, then ``assessed`` or ``failed``.

Nothing here commits: the caller's unit of work does
(:func:`service.store.transactions.unit_of_work`).
"""

from __future__ import annotations

from collections.abc import Sequence
from datetime import datetime, timedelta

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from service.errors import NotFound
from service.store.models import EVENT_STATUSES, Building, Event, utc_now


def open_event(
    session: Session,
    building_id: str,
    start_time: datetime,
    *,
    end_time: datetime | None = None,
    status: str = "open",
    detected_at: datetime | None = None,
) -> Event:
    """Record a detected event of a building (flushed: the event has its id)."""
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
    session.flush()
    return event


def update_event(
    session: Session,
    event_id: int,
    *,
    end_time: datetime | None = None,
    status: str | None = None,
) -> Event:
    """Set an event's end and/or status."""
    event = session.get(Event, event_id)
    if event is None:
        raise NotFound(f"event {event_id} does not exist", code="unknown_event")
    if status is not None:
        _check_status(status)
        event.status = status
    if end_time is not None:
        event.end_time = end_time
    event.updated_at = utc_now()
    return event


def _check_status(status: str) -> None:
    if status not in EVENT_STATUSES:
        raise ValueError(f"event status {status!r} is not one of {EVENT_STATUSES}")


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
    query = started_within(query, starttime, endtime)
    return list(
        session.scalars(query.order_by(Event.start_time.desc(), Event.id.desc()).limit(limit))
    )


def started_within(query, starttime: datetime | None, endtime: datetime | None):
    """``query`` kept to events that started in ``[starttime, endtime]`` (either open)."""
    if starttime is not None:
        query = query.where(Event.start_time >= starttime)
    if endtime is not None:
        query = query.where(Event.start_time <= endtime)
    return query


def get_event(session: Session, event_id: int) -> Event | None:
    return session.get(Event, event_id)


def events_of_building(session: Session, building_id: str) -> list[Event]:
    """Every event of the building, oldest start first."""
    return list(
        session.scalars(
            select(Event)
            .where(Event.building_id == building_id)
            .order_by(Event.start_time, Event.id)
        )
    )


def buildings_with_status(session: Session, statuses: Sequence[str]) -> list[str]:
    """The buildings with an event in one of ``statuses`` (any order)."""
    return list(
        session.scalars(select(Event.building_id).where(Event.status.in_(statuses)).distinct())
    )


def event_near(
    session: Session, building_id: str, start_time: datetime, tolerance: timedelta
) -> Event | None:
    """The building's first stored event (by id) that started within ``tolerance`` of
    ``start_time``: the same shaking detected again."""
    return session.scalars(
        select(Event)
        .where(
            Event.building_id == building_id,
            Event.start_time >= start_time - tolerance,
            Event.start_time <= start_time + tolerance,
        )
        .order_by(Event.id)
        .limit(1)
    ).first()


def claim_first_assessment(session: Session, event_id: int) -> bool:
    """``UPDATE events SET status='assessed' WHERE id=? AND status<>'assessed'``: whether
    this transaction is the one that assesses the event first (service/DURABILITY.md §2)."""
    claimed = session.execute(
        update(Event)
        .where(Event.id == event_id, Event.status != "assessed")
        .values(status="assessed", updated_at=utc_now())
        .execution_options(synchronize_session=False)
    )
    return claimed.rowcount == 1
