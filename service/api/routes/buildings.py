"""``/v1/buildings``: registration (admin, throttled as in :mod:`.devices`) and the read paths
of CONTRACT §5."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated

from fastapi import APIRouter, Path, Query, Response

from pipeline.contract import ID_PATTERN
from protocol.errors import InvalidInput
from service.api.deps import SessionDep, SettingsDep
from service.api.routes.devices import THROTTLED, EnrollmentDep
from service.api.schemas import AssessmentDoc, AssessmentRecord, BuildingIn, BuildingOut, Tag
from service.errors import NotFound
from service.store import assessments, buildings
from service.store.models import Assessment, Building
from service.store.transactions import unit_of_work

router = APIRouter(prefix="/v1/buildings", tags=["buildings"])

BuildingId = Annotated[str, Path(pattern=ID_PATTERN.pattern, description="building id")]
StartTime = Annotated[
    datetime | None,
    Query(description="keep events that started at or after this time (ISO-8601; UTC if no zone)"),
]
EndTime = Annotated[
    datetime | None,
    Query(description="keep events that started at or before this time (ISO-8601; UTC if no zone)"),
]
Limit = Annotated[int, Query(ge=1, le=1000, description="most rows returned")]
BuildingFilter = Annotated[
    str | None, Query(pattern=ID_PATTERN.pattern, description="only this building")
]


def as_utc(value: datetime | None) -> datetime | None:
    """A query time as aware UTC; a time without a zone is UTC (FDSN web services)."""
    if value is None:
        return None
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def time_window(
    starttime: datetime | None, endtime: datetime | None
) -> tuple[datetime | None, datetime | None]:
    start, end = as_utc(starttime), as_utc(endtime)
    if start is not None and end is not None and start > end:
        raise InvalidInput(
            f"starttime {start.isoformat()} is after endtime {end.isoformat()}",
            code="bad_time_window",
        )
    return start, end


def building_out(building: Building, assessment: Assessment | None) -> BuildingOut:
    return BuildingOut(
        building=building.doc,
        tag=None if assessment is None else assessment.tag,
        max_peak_idr=None if assessment is None else assessment.max_peak_idr,
        assessed_at=None if assessment is None else assessment.created_at,
        event=None if assessment is None else assessment.result.get("event"),
    )


def assessment_doc(assessment: Assessment, *, provenance: bool = False) -> AssessmentDoc:
    doc = dict(assessment.result)
    if provenance:
        doc["provenance"] = assessment.provenance
    return AssessmentDoc.model_validate(doc)


def _require_building(session, building_id: str) -> Building:
    building = buildings.get_building(session, building_id)
    if building is None:
        raise NotFound(f"building {building_id!r} is not registered", code="unknown_building")
    return building


@router.post(
    "",
    dependencies=[EnrollmentDep],
    response_model=BuildingOut,
    status_code=201,
    summary="Register a building (CONTRACT §2); the same document again is a no-op",
    responses={
        200: {"model": BuildingOut, "description": "already registered with this document"},
        401: {"description": "X-Admin-Key missing or wrong"},
        409: {"description": "already registered with a different document"},
        422: {"description": "not a valid CONTRACT §2 building"},
        429: THROTTLED,
    },
)
def register_building(
    body: BuildingIn, response: Response, session: SessionDep, settings: SettingsDep
) -> BuildingOut:
    if body.structure_type not in settings.drift_limits:
        raise InvalidInput(
            f"structure_type {body.structure_type!r} has no drift limits; "
            f"known: {sorted(settings.drift_limits)}",
            code="unknown_structure_type",
        )
    with unit_of_work(session):
        building, created = buildings.register_building(session, body.model_dump(exclude_none=True))
    response.status_code = 201 if created else 200
    return building_out(building, assessments.latest_assessment(session, building.building_id))


@router.get(
    "",
    response_model=list[BuildingOut],
    summary="Buildings with their latest tag (CONTRACT §5)",
)
def list_buildings(
    session: SessionDep,
    tag: Annotated[Tag | None, Query(description="keep buildings whose latest tag is this")] = None,
) -> list[BuildingOut]:
    return [building_out(b, a) for b, a in buildings.list_buildings(session, tag=tag)]


@router.get(
    "/{building_id}",
    response_model=BuildingOut,
    summary="A building and its latest tag (CONTRACT §5)",
    responses={404: {"description": "no such building"}},
)
def get_building(building_id: BuildingId, session: SessionDep) -> BuildingOut:
    building = _require_building(session, building_id)
    return building_out(building, assessments.latest_assessment(session, building_id))


@router.get(
    "/{building_id}/assessment",
    response_model=AssessmentDoc,
    response_model_exclude_unset=True,
    summary="The latest event's assessment (CONTRACT §3)",
    responses={404: {"description": "no such building, or not assessed yet"}},
)
def get_assessment(
    building_id: BuildingId,
    session: SessionDep,
    provenance: Annotated[
        bool, Query(description="include the chain's provenance and effective config")
    ] = False,
) -> AssessmentDoc:
    _require_building(session, building_id)
    assessment = assessments.latest_assessment(session, building_id)
    if assessment is None:
        raise NotFound(f"building {building_id!r} has no assessment yet", code="no_assessment")
    return assessment_doc(assessment, provenance=provenance)


@router.get(
    "/{building_id}/assessments",
    response_model=list[AssessmentRecord],
    response_model_exclude_unset=True,
    summary="A building's assessment history, newest first (CONTRACT §5)",
    description="Latest event first, and within an event the newest run first, so the first "
    "row is what `/assessment` returns. `starttime`/`endtime` filter on the event's start "
    "(FDSN event-service semantics).",
    responses={404: {"description": "no such building"}},
)
def list_assessments(
    building_id: BuildingId,
    session: SessionDep,
    starttime: StartTime = None,
    endtime: EndTime = None,
    limit: Limit = 100,
) -> list[AssessmentRecord]:
    _require_building(session, building_id)
    start, end = time_window(starttime, endtime)
    rows = assessments.assessments_of_building(
        session, building_id, starttime=start, endtime=end, limit=limit
    )
    return [
        AssessmentRecord(
            id=a.id,
            event_id=a.event_id,
            created_at=a.created_at,
            tag=a.tag,
            max_peak_idr=a.max_peak_idr,
            assessment=assessment_doc(a),
        )
        for a in rows
    ]
