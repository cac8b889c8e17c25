"""CONTRACT §5 read paths over assessments written through the store; time filters; OpenAPI."""

from __future__ import annotations

from datetime import UTC, datetime

import pytest
from sqlalchemy import func, select

from protocol import wire
from service.store.assessments import save_assessment
from service.store.events import open_event, update_event
from service.store.models import Assessment, Event
from service.store.transactions import unit_of_work
from tests.service.helpers import BUILDING, TestClient, admin

OTHER = {**BUILDING, "building_id": "b18", "name": "Annex", "story_heights_m": [3.5, 3.5]}


def result(building: dict, start: str, end: str, peaks: list[float | None], tag: str) -> dict:
    """A CONTRACT §3 assessment, with a provenance block as the chain writes one."""
    known = [p for p in peaks if p is not None]
    return {
        "building_id": building["building_id"],
        "event": {"start": start, "end": end},
        "tag": tag,
        "max_peak_idr": max(known) if known else None,
        "stories": [
            {
                "story": k,
                "peak_idr": p,
                "source": "unknown" if p is None else "measured",
                **({} if p is None else {"peak_idr_low": 0.9 * p, "peak_idr_high": 1.1 * p}),
            }
            for k, p in enumerate(peaks, start=1)
        ],
        "floors": [
            {
                "floor": f,
                "devices_used": [f"{building['building_id']}-f{f}-p01"],
                "devices_rejected": [{"device_id": f"x-f{f}", "reason": "sliding"}]
                if f == 1
                else [],
                "peak_displacement_m": 0.01 * f,
            }
            for f in range(len(peaks) + 1)
        ],
        "provenance": {"config": {"version": 1}, "tag_reason": "band", "nan_stat": float("nan")},
    }


def contract_part(doc: dict) -> dict:
    return {k: v for k, v in doc.items() if k != "provenance"}


@pytest.fixture
def history(client, sessions):
    """b17: a yellow event in January, then a red one in March re-assessed; b18: green."""
    for building in (BUILDING, OTHER):
        assert client.post("/v1/buildings", json=building, headers=admin()).status_code == 201
    docs = {
        "jan": result(
            BUILDING,
            "2026-01-10T08:00:00.000Z",
            "2026-01-10T08:01:00.000Z",
            [0.008, 0.006, None, 0.002],
            "yellow",
        ),
        "mar": result(
            BUILDING,
            "2026-03-05T12:00:00.000Z",
            "2026-03-05T12:00:40.000Z",
            [0.03, 0.02, 0.01, 0.004],
            "red",
        ),
        "mar2": result(
            BUILDING,
            "2026-03-05T12:00:00.000Z",
            "2026-03-05T12:00:40.000Z",
            [0.031, 0.02, 0.01, 0.004],
            "red",
        ),
        "b18": result(
            OTHER, "2026-02-01T00:00:00.000Z", "2026-02-01T00:00:30.000Z", [0.001, 0.002], "green"
        ),
    }
    with sessions() as session, unit_of_work(session):
        jan, _ = save_assessment(session, "b17", docs["jan"])
        mar, _ = save_assessment(session, "b17", docs["mar"])
        save_assessment(session, "b17", docs["mar2"], event_id=mar.id)
        save_assessment(session, "b18", docs["b18"])
        # late data re-assesses the January event after the March one: not the latest event
        save_assessment(session, "b17", docs["jan"], event_id=jan.id)
    return docs


def test_latest_assessment_is_contract_section_3(client, history):
    r = client.get("/v1/buildings/b17/assessment")
    assert r.status_code == 200
    assert r.json() == contract_part(history["mar2"])
    with_provenance = client.get("/v1/buildings/b17/assessment?provenance=true").json()
    assert with_provenance["provenance"] == {
        "config": {"version": 1},
        "tag_reason": "band",
        "nan_stat": None,  # JSON has no NaN
    }


def test_unknown_story_reads_null_not_zero(client, history):
    r = client.get("/v1/buildings/b17/assessments?endtime=2026-01-31T00:00:00Z")
    [jan_newest, jan_first] = r.json()
    story3 = jan_newest["assessment"]["stories"][2]
    assert story3 == {"story": 3, "peak_idr": None, "source": "unknown"}
    assert jan_newest["id"] > jan_first["id"]


def test_buildings_list_with_latest_tag_and_filter(client, history):
    rows = client.get("/v1/buildings").json()
    assert [(b["building"]["building_id"], b["tag"]) for b in rows] == [
        ("b17", "red"),
        ("b18", "green"),
    ]
    assert rows[0]["max_peak_idr"] == 0.031
    assert rows[0]["event"] == history["mar"]["event"]
    red = client.get("/v1/buildings?tag=red").json()
    assert [b["building"]["building_id"] for b in red] == ["b17"]
    assert client.get("/v1/buildings?tag=yellow").json() == []
    assert client.get("/v1/buildings?tag=purple").status_code == 422


def test_one_building_with_its_latest_tag(client, history):
    body = client.get("/v1/buildings/b18").json()
    assert body["building"] == OTHER
    assert body["tag"] == "green"
    assert body["assessed_at"].endswith("Z")


def test_history_newest_first_with_fdsn_filters(client, history):
    rows = client.get("/v1/buildings/b17/assessments").json()
    assert [r["assessment"]["max_peak_idr"] for r in rows] == [0.031, 0.03, 0.008, 0.008]
    assert rows[0]["assessment"] == client.get("/v1/buildings/b17/assessment").json()
    march = client.get(
        "/v1/buildings/b17/assessments", params={"starttime": "2026-03-01T00:00:00Z"}
    ).json()
    assert [r["tag"] for r in march] == ["red", "red"]
    # a time without a zone is UTC; the bounds are inclusive
    exact = client.get(
        "/v1/buildings/b17/assessments",
        params={"starttime": "2026-01-10T08:00:00", "endtime": "2026-01-10T08:00:00"},
    ).json()
    assert [r["tag"] for r in exact] == ["yellow", "yellow"]
    assert client.get("/v1/buildings/b17/assessments?limit=1").json() == rows[:1]


def test_events_with_filters(client, history):
    events = client.get("/v1/events").json()
    assert [(e["building_id"], e["start"]) for e in events] == [
        ("b17", "2026-03-05T12:00:00.000Z"),
        ("b18", "2026-02-01T00:00:00.000Z"),
        ("b17", "2026-01-10T08:00:00.000Z"),
    ]
    assert all(e["status"] == "assessed" for e in events)
    window = client.get(
        "/v1/events", params={"starttime": "2026-01-15T00:00:00Z", "endtime": "2026-03-01T00:00Z"}
    ).json()
    assert [e["building_id"] for e in window] == ["b18"]
    b17 = client.get("/v1/events", params={"building_id": "b17"}).json()
    assert len(b17) == 2
    # a zone other than UTC is converted: 2026-02-01T01:00+01:00 is the b18 event's start
    shifted = client.get("/v1/events", params={"starttime": "2026-02-01T01:00:00+01:00"}).json()
    assert [e["building_id"] for e in shifted] == ["b17", "b18"]


@pytest.mark.parametrize(
    "params",
    [
        {"starttime": "yesterday"},
        {"starttime": "2026-03-01T00:00:00Z", "endtime": "2026-01-01T00:00:00Z"},
        {"limit": 0},
        {"building_id": "b 17"},
    ],
)
def test_bad_filters_are_422(client, history, params):
    r = client.get("/v1/events", params=params)
    assert r.status_code == 422
    assert "detail" in r.json()


def test_not_assessed_and_unknown_buildings(client):
    client.post("/v1/buildings", json=BUILDING, headers=admin())
    r = client.get("/v1/buildings/b17/assessment")
    assert (r.status_code, r.json()["code"]) == (404, "no_assessment")
    assert client.get("/v1/buildings/b17/assessments").json() == []
    assert client.get("/v1/buildings/b17").json()["tag"] is None
    assert client.get("/v1/buildings/b99/assessment").status_code == 404
    assert client.get("/v1/buildings/b99/assessments").status_code == 404


def test_event_and_assessment_are_one_transaction(client, sessions):
    client.post("/v1/buildings", json=BUILDING, headers=admin())
    doc = result(
        BUILDING, "2026-01-10T08:00:00.000Z", "2026-01-10T08:01:00.000Z", [0.001] * 4, "green"
    )
    doc["provenance"] = {"unserialisable": {1, 2}}  # the assessment row cannot be written
    with sessions() as session, pytest.raises(Exception, match="set"), unit_of_work(session):
        save_assessment(session, "b17", doc)
    with sessions() as session:
        assert session.scalar(select(func.count()).select_from(Event)) == 0
        assert session.scalar(select(func.count()).select_from(Assessment)) == 0


def test_detector_event_then_assessment(client, sessions):
    client.post("/v1/buildings", json=BUILDING, headers=admin())
    start = datetime(2026, 4, 1, 6, 30, tzinfo=UTC)
    with sessions() as session:
        with unit_of_work(session):
            event = open_event(session, "b17", start)
        assert client.get("/v1/events").json()[0]["status"] == "open"
        assert client.get("/v1/events").json()[0]["end"] is None
        with unit_of_work(session):
            update_event(
                session, event.id, end_time=datetime(2026, 4, 1, 6, 31, tzinfo=UTC), status="closed"
            )
        doc = result(
            BUILDING, "2026-04-01T06:30:01.000Z", "2026-04-01T06:30:50.000Z", [0.002] * 4, "green"
        )
        with unit_of_work(session):
            _, assessment = save_assessment(session, "b17", doc, event_id=event.id)
        assert assessment.event_id == event.id
        with pytest.raises(ValueError, match="status 'done'"):
            update_event(session, event.id, status="done")
    [row] = client.get("/v1/events").json()
    assert (row["status"], row["start"], row["end"]) == (
        "assessed",
        "2026-04-01T06:30:00.000Z",
        "2026-04-01T06:31:00.000Z",
    )
    assert client.get("/v1/buildings/b17").json()["tag"] == "green"


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"building_id": "b18"}, "not 'b17'"),
        ({"tag": "orange"}, "tag 'orange'"),
        ({"max_peak_idr": -0.1}, "non-negative"),
        ({"event": {}}, "no event start"),
    ],
)
def test_save_assessment_checks_the_result(client, sessions, change, message):
    client.post("/v1/buildings", json=BUILDING, headers=admin())
    doc = result(
        BUILDING, "2026-01-10T08:00:00.000Z", "2026-01-10T08:01:00.000Z", [0.001] * 4, "green"
    )
    with sessions() as session, pytest.raises(ValueError, match=message):
        save_assessment(session, "b17", {**doc, **change})


def test_health_and_readiness(client):
    assert client.get("/healthz").json() == {"status": "ok", "database": None, "revision": None}
    ready = client.get("/readyz")
    assert ready.status_code == 200
    assert ready.json()["status"] == "ready"


def test_openapi_documents_the_paths_and_both_ingest_forms(client):
    schema = client.get("/openapi.json").json()
    for path in (
        "/v1/buildings",
        "/v1/buildings/{building_id}",
        "/v1/buildings/{building_id}/assessment",
        "/v1/buildings/{building_id}/assessments",
        "/v1/events",
        "/v1/devices",
        "/v1/ingest/chunks",
        "/v1/ingest/noise",
        "/healthz",
        "/readyz",
    ):
        assert path in schema["paths"], path
    content = schema["paths"]["/v1/ingest/chunks"]["post"]["requestBody"]["content"]
    assert set(content) == {"application/json", wire.MEDIA_TYPE}
    ref = content["application/json"]["schema"]["$ref"].rsplit("/", 1)[1]
    chunk = schema["components"]["schemas"]["ChunkJSON"]
    assert ref == "ChunkBatchJSON"
    assert chunk["additionalProperties"] is False
    assert chunk["properties"]["time_ns"]["maxItems"] == wire.HARD_MAX_SAMPLES_PER_FRAME
    assert "QTAG" in schema["paths"]["/v1/ingest/chunks"]["post"]["description"]
    params = {p["name"] for p in schema["paths"]["/v1/events"]["get"]["parameters"]}
    assert {"starttime", "endtime", "building_id"} <= params


def test_a_bug_is_a_json_500_and_a_database_outage_a_503(app):
    from sqlalchemy.exc import OperationalError

    def boom():
        raise RuntimeError("a bug")

    def db_down():
        raise OperationalError("SELECT 1", {}, Exception("connection refused"))

    app.add_api_route("/boom", boom)
    app.add_api_route("/db-down", db_down)
    with TestClient(app, raise_server_exceptions=False) as client:
        r = client.get("/boom")
        assert (r.status_code, r.json()) == (
            500,
            {"detail": "internal server error", "code": "internal_error"},
        )
        r = client.get("/db-down")
        assert (r.status_code, r.json()["code"]) == (503, "unavailable")
        assert r.headers["Retry-After"] == "5"


def test_unknown_result_without_its_own_window_carries_the_detected_event(client, sessions):
    """The chain answers ``"event": null`` when it finds no shaking; the stored assessment
    then carries the detector's window, so CONTRACT §3's ``event`` is always there."""
    client.post("/v1/buildings", json=BUILDING, headers=admin())
    with sessions() as session, unit_of_work(session):
        event = open_event(session, "b17", datetime(2026, 4, 2, 6, 30, tzinfo=UTC))
        update_event(
            session, event.id, end_time=datetime(2026, 4, 2, 6, 31, tzinfo=UTC), status="closed"
        )
        doc = result(
            BUILDING, "2026-04-02T06:30:01.000Z", "2026-04-02T06:30:50.000Z", [0.002] * 4, "green"
        )
        doc |= {"event": None, "tag": "unknown", "max_peak_idr": None}
        save_assessment(session, "b17", doc, event_id=event.id)
    r = client.get("/v1/buildings/b17/assessment")
    assert r.status_code == 200, r.text
    assert r.json()["event"] == {
        "start": "2026-04-02T06:30:00.000Z",
        "end": "2026-04-02T06:31:00.000Z",
    }
    assert r.json()["tag"] == "unknown"
