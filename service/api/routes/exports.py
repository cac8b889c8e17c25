"""Exports: GeoJSON of the assessments, QuakeML of the events, miniSEED and StationXML of a
building's fused floor records (:mod:`service.exports` does the formats).

The floor records are the ones the worker stored with the latest assessment
(:mod:`service.store.records`): the records of the run whose tag was posted, read, never
recomputed here."""

from __future__ import annotations

from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query
from fastapi.responses import JSONResponse, Response
from sqlalchemy.orm import Session

from pipeline.times import iso_utc
from protocol.errors import InvalidInput
from service import exports
from service.api.deps import SessionDep
from service.api.routes.buildings import (
    BuildingFilter,
    BuildingId,
    EndTime,
    Limit,
    StartTime,
    time_window,
)
from service.api.schemas import Tag
from service.errors import NotFound
from service.store import records as stored_records
from service.store.assessments import latest_assessment, newest_of_events
from service.store.buildings import building_docs, get_building, list_buildings
from service.store.events import list_events
from service.store.models import Building

router = APIRouter(tags=["exports"])


def _xml(body: bytes, media_type: str, filename: str) -> Response:
    return Response(
        body,
        media_type=media_type,
        headers={"Content-Disposition": f'attachment; filename="{filename}"'},
    )


@router.get(
    "/v1/exports/assessments.geojson",
    summary="Latest tag and max peak drift of every located building, as GeoJSON (RFC 7946)",
    description="A FeatureCollection of Points `[lon, lat]`, one per building with a "
    "location; properties `building_id`, `name`, `structure_type`, `tag` (null while "
    "unassessed), `max_peak_idr`, `event_start`, `event_end`, `updated`.",
    response_class=JSONResponse,
    responses={200: {"content": {exports.GEOJSON_MEDIA_TYPE: {}}}},
)
def assessments_geojson(
    session: SessionDep,
    tag: Annotated[Tag | None, Query(description="keep buildings whose latest tag is this")] = None,
) -> JSONResponse:
    rows = list_buildings(session, tag=tag)
    doc = exports.assessments_geojson(
        exports.AssessedBuilding(
            building=b.doc,
            result=None if a is None else a.result,
            updated=None if a is None else a.created_at,
        )
        for b, a in rows
    )
    return JSONResponse(doc, media_type=exports.GEOJSON_MEDIA_TYPE)


@router.get(
    "/v1/exports/events.quakeml",
    summary="Detected events as QuakeML 1.2",
    description="One QuakeML event per detected building event (type `earthquake`, "
    "certainty `suspected`). Its origin, when the building has a location, is NOT a "
    "hypocentre: time = start of the shaking at the building, latitude/longitude = the "
    "building's, no depth. End of shaking, tag and max peak drift are in the event's "
    "comment. Filters as `GET /v1/events`.",
    response_class=Response,
    responses={200: {"content": {exports.QUAKEML_MEDIA_TYPE: {}}}},
)
def events_quakeml(
    session: SessionDep,
    starttime: StartTime = None,
    endtime: EndTime = None,
    building_id: BuildingFilter = None,
    limit: Limit = 100,
) -> Response:
    start, end = time_window(starttime, endtime)
    events = list_events(
        session, starttime=start, endtime=end, building_id=building_id, limit=limit
    )
    newest = newest_of_events(session, [e.id for e in events])
    docs = building_docs(session, (e.building_id for e in events))
    body = exports.events_quakeml(
        [
            exports.DetectedEvent(
                event_id=e.id,
                building=docs[e.building_id],
                start=e.start_time,
                end=e.end_time,
                status=e.status,
                detected_at=e.detected_at,
                result=None if e.id not in newest else newest[e.id].result,
            )
            for e in events
        ]
    )
    return _xml(body, exports.QUAKEML_MEDIA_TYPE, "events.quakeml")


def _records(session: Session, building_id: str) -> tuple[Building, exports.FloorRecords]:
    building = get_building(session, building_id)
    if building is None:
        raise NotFound(f"building {building_id!r} is not registered", code="unknown_building")
    assessment = latest_assessment(session, building_id)
    if assessment is None:
        raise NotFound(f"building {building_id!r} has no assessment yet", code="no_assessment")
    records = stored_records.floor_records(session, assessment.id, building_id)
    if records is None or not records.has_samples:
        raise NotFound(
            f"the latest assessment ({assessment.id}) of building {building_id!r} has no fused "
            "floor records stored: the chain fused no floor (no usable phones or no shaking), "
            "or the assessment was written before the service stored records",
            code="no_floor_records",
        )
    return building, records


_RECORD_ERRORS = {404: {"description": "no such building, no assessment, or no floor records"}}

MAX_HISTORY_POINTS = 2000
"""Samples per floor in ``/assessment/floors`` (decimated by an integer step: a plot's worth)."""


@router.get(
    "/v1/buildings/{building_id}/assessment/floors",
    summary="Floor displacement histories of the latest assessment (for plots)",
    description="Each floor's displacement over the shaking window as the chain's step 6 "
    "computed it (m; `source` measured, interpolated over height, or unknown: all null), "
    f"decimated by a whole step to at most {MAX_HISTORY_POINTS} points, from the records the "
    "worker stored with the assessment.",
    responses=_RECORD_ERRORS,
)
def floor_histories(building_id: BuildingId, session: SessionDep) -> dict:
    _, records = _records(session, building_id)
    if records.disp_starttime_s is None or not records.disp_m:
        raise NotFound(
            f"the latest assessment of building {building_id!r} has no displacement histories",
            code="no_floor_records",
        )
    n = max(len(d) for d in records.disp_m.values())
    step = max(1, -(-n // MAX_HISTORY_POINTS))
    floors = []
    for floor in sorted(records.disp_m):
        d = np.asarray(records.disp_m[floor], dtype=float)[::step]
        floors.append(
            {
                "floor": floor,
                "source": records.disp_source.get(floor, "unknown"),
                "displacement_m": [None if not np.isfinite(v) else round(float(v), 6) for v in d],
            }
        )
    return {
        "building_id": building_id,
        "starttime": iso_utc(records.disp_starttime_s),
        "sampling_rate_hz": records.fs / step,
        "floors": floors,
    }


@router.get(
    "/v1/buildings/{building_id}/export.mseed",
    summary="The latest assessment's fused floor records as miniSEED",
    description="Horizontal acceleration along the building axis, m/s^2, FLOAT64; SEED ids "
    "`QT.<station>.<floor, 2 digits>.HN1` (band code from the sampling rate). A floor's "
    "gaps split it into several records. The station code is the building id upper-cased "
    "when it fits five letters/digits, else a hashed code; the StationXML names the id.",
    response_class=Response,
    responses={200: {"content": {exports.MSEED_MEDIA_TYPE: {}}}, **_RECORD_ERRORS},
)
def floor_records_mseed(building_id: BuildingId, session: SessionDep) -> Response:
    _, records = _records(session, building_id)
    try:
        body = exports.floor_records_mseed(records)
    except ValueError as exc:
        raise InvalidInput(str(exc), code="unexportable") from exc
    return _xml(body, exports.MSEED_MEDIA_TYPE, f"{building_id}.mseed")


@router.get(
    "/v1/buildings/{building_id}/export.stationxml",
    summary="StationXML of the channels of `export.mseed`",
    description="Network QT, the building as station (its location; ground elevation 0 m "
    "as a placeholder), one channel per floor record at the floor's height, units M/S**2.",
    response_class=Response,
    responses={200: {"content": {exports.STATIONXML_MEDIA_TYPE: {}}}, **_RECORD_ERRORS},
)
def floor_records_stationxml(building_id: BuildingId, session: SessionDep) -> Response:
    building, records = _records(session, building_id)
    if exports.building_location(building.doc) is None:
        raise NotFound(
            f"building {building_id!r} has no location; StationXML needs one",
            code="no_location",
        )
    try:
        body = exports.floor_records_stationxml(records, building.doc)
    except ValueError as exc:
        raise InvalidInput(str(exc), code="unexportable") from exc
    return _xml(body, exports.STATIONXML_MEDIA_TYPE, f"{building_id}.xml")
