"""``/v1/events``: the events the workers detected (CONTRACT §5)."""

from __future__ import annotations

from fastapi import APIRouter

from service.api.deps import SessionDep
from service.api.routes.buildings import BuildingFilter, EndTime, Limit, StartTime, time_window
from service.api.schemas import EventOut
from service.store import events as event_store

router = APIRouter(prefix="/v1/events", tags=["events"])


@router.get(
    "",
    response_model=list[EventOut],
    summary="Detected events, latest first",
    description="`starttime`/`endtime` keep events that started in that window "
    "(FDSN event-service semantics); `building_id` keeps one building's.",
)
def list_events(
    session: SessionDep,
    starttime: StartTime = None,
    endtime: EndTime = None,
    building_id: BuildingFilter = None,
    limit: Limit = 100,
) -> list[EventOut]:
    start, end = time_window(starttime, endtime)
    events = event_store.list_events(
        session, starttime=start, endtime=end, building_id=building_id, limit=limit
    )
    return [
        EventOut(
            id=e.id,
            building_id=e.building_id,
            start=e.start_time,
            end=e.end_time,
            status=e.status,
            detected_at=e.detected_at,
        )
        for e in events
    ]
