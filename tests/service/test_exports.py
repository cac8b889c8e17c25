"""Export routes through the API (both backends), the dashboard's files, and ``quaketag export``."""

from __future__ import annotations

import io
import json

import numpy as np
import obspy
import pytest

from cli.main import main
from service import exports
from service.api.app import create_app
from service.store.assessments import save_assessment
from service.store.transactions import unit_of_work
from tests.service.helpers import BUILDING, admin
from tests.service.live_server import LiveServer

UNLOCATED = {k: v for k, v in {**BUILDING, "building_id": "b18"}.items() if k != "location"}
START = "2026-01-01T00:00:30.000Z"


def result(building_id: str, tag: str, peak: float, start: str = START) -> dict:
    return {
        "building_id": building_id,
        "event": {"start": start, "end": "2026-01-01T00:01:10.000Z"},
        "tag": tag,
        "max_peak_idr": peak,
        "stories": [
            {"story": k, "peak_idr": peak, "source": "measured"}
            for k in range(1, len(BUILDING["story_heights_m"]) + 1)
        ],
        "floors": [],
        "provenance": {"tag_reason": "test"},
    }


@pytest.fixture
def assessed(client, sessions):
    """b17 (located) assessed yellow, b18 (no location) assessed red."""
    for doc in (BUILDING, UNLOCATED):
        assert client.post("/v1/buildings", json=doc, headers=admin()).status_code == 201
    with sessions() as session, unit_of_work(session):
        save_assessment(session, "b17", result("b17", "yellow", 0.012))
        save_assessment(session, "b18", result("b18", "red", 0.03))
    return client


def chain_records(records: exports.FloorRecords) -> dict:
    """``records`` in the shape of the chain's ``result["records"]`` (``keep_records``)."""
    return {
        "starttime_s": records.starttime_s,
        "fs_hz": records.fs,
        "floor_acc_m_s2": dict(records.acc_m_s2),
        "disp_starttime_s": records.disp_starttime_s,
        "floor_disp_m": dict(records.disp_m),
        "floor_source": dict(records.disp_source),
    }


def assessed_with(sessions, records: exports.FloorRecords) -> None:
    """A newer assessment of ``records.building_id`` whose worker stored ``records``."""
    doc = result(records.building_id, "yellow", 0.012, start="2026-03-01T00:00:00.000Z")
    with sessions() as session, unit_of_work(session):
        save_assessment(session, records.building_id, {**doc, "records": chain_records(records)})


def some_records(fs: float = 200.0) -> exports.FloorRecords:
    n = 200
    return exports.FloorRecords(
        "b17",
        1_767_225_630.0,
        fs,
        {0: np.zeros(n), 1: np.sin(np.arange(n) / 4.0), 4: np.cos(np.arange(n) / 4.0)},
    )


def test_geojson_export(assessed):
    r = assessed.get("/v1/exports/assessments.geojson")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("application/geo+json")
    doc = r.json()
    assert doc["type"] == "FeatureCollection"
    (feature,) = doc["features"]  # b18 has no location
    assert feature["geometry"]["coordinates"] == [-118.25, 34.05]
    props = feature["properties"]
    assert (props["building_id"], props["tag"], props["max_peak_idr"]) == ("b17", "yellow", 0.012)
    assert props["event_start"] == START and props["updated"].endswith("Z")
    assert assessed.get("/v1/exports/assessments.geojson?tag=red").json()["features"] == []
    assert assessed.get("/v1/exports/assessments.geojson?tag=purple").status_code == 422


def test_quakeml_export(assessed, sessions):
    with sessions() as session, unit_of_work(session):
        save_assessment(
            session, "b17", result("b17", "red", 0.03, start="2026-02-01T00:00:00.000Z")
        )
    r = assessed.get("/v1/exports/events.quakeml")
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/xml")
    catalog = obspy.read_events(io.BytesIO(r.content), format="QUAKEML")
    assert len(catalog) == 3
    times = sorted(str(o.time) for e in catalog for o in e.origins)
    # b18 has no location, so no origin: two origins, both b17's
    assert times == ["2026-01-01T00:00:30.000000Z", "2026-02-01T00:00:00.000000Z"]
    tags = sorted(e.comments[0].text.split("damage tag ")[1].split(",")[0] for e in catalog)
    assert tags == ["red", "red", "yellow"]
    one = assessed.get("/v1/exports/events.quakeml?building_id=b18")
    (event,) = obspy.read_events(io.BytesIO(one.content))
    assert "building b18" in event.event_descriptions[0].text
    bad = assessed.get(
        "/v1/exports/events.quakeml?starttime=2026-03-01T00:00:00Z&endtime=2026-01-01T00:00:00Z"
    )
    assert bad.status_code == 422 and bad.json()["code"] == "bad_time_window"


def test_floor_record_exports_are_404_json_without_records(assessed):
    for suffix in ("mseed", "stationxml"):
        r = assessed.get(f"/v1/buildings/b17/export.{suffix}")
        assert r.status_code == 404 and r.json()["code"] == "no_floor_records"
        r = assessed.get(f"/v1/buildings/nope/export.{suffix}")
        assert r.status_code == 404 and r.json()["code"] == "unknown_building"
    r = assessed.post("/v1/buildings", json={**BUILDING, "building_id": "b19"}, headers=admin())
    assert r.status_code == 201
    r = assessed.get("/v1/buildings/b19/export.mseed")
    assert r.status_code == 404 and r.json()["code"] == "no_assessment"


def test_floor_record_exports_with_records(assessed, sessions):
    assessed_with(sessions, some_records())
    r = assessed.get("/v1/buildings/b17/export.mseed")
    assert r.status_code == 200 and r.headers["content-type"] == exports.MSEED_MEDIA_TYPE
    stream = obspy.read(io.BytesIO(r.content))
    assert sorted(tr.id for tr in stream) == ["QT.B17.00.HN1", "QT.B17.01.HN1", "QT.B17.04.HN1"]
    r = assessed.get("/v1/buildings/b17/export.stationxml")
    assert r.status_code == 200
    inventory = obspy.read_inventory(io.BytesIO(r.content))
    assert sorted(ch.location_code for ch in inventory[0][0]) == ["00", "01", "04"]
    # b18 has records too here, but no location for its station
    assessed_with(sessions, exports.FloorRecords("b18", 1_767_225_630.0, 200.0, {0: np.zeros(10)}))
    r = assessed.get("/v1/buildings/b18/export.stationxml")
    assert r.status_code == 404 and r.json()["code"] == "no_location"
    assert assessed.get("/v1/buildings/b18/export.mseed").status_code == 200


def test_dashboard_is_served_and_api_errors_stay_json(client):
    r = client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert 'src="dashboard/app.js"' in r.text
    for name, media in (("app.js", "javascript"), ("style.css", "text/css")):
        r = client.get(f"/dashboard/{name}")
        assert r.status_code == 200 and media in r.headers["content-type"]
    r = client.get("/v1/no-such-thing")
    assert r.status_code == 404 and r.headers["content-type"] == "application/json"
    assert client.get("/dashboard/missing.js").json()["code"] == "http_404"
    assert "/" not in client.get("/openapi.json").json()["paths"]


# --------------------------------------------------------------------------- CLI


@pytest.fixture
def live(assessed, settings, db):
    server = LiveServer(create_app(settings, engine=db))
    yield server.url
    server.stop()


def test_cli_exports_over_rest(live, tmp_path, capsys):
    out = tmp_path / "a.geojson"
    assert main(["export", "geojson", "--api", live, "--out", str(out)]) == 0
    assert json.loads(out.read_text())["features"][0]["properties"]["tag"] == "yellow"
    out = tmp_path / "b18.quakeml"
    assert main(["export", "quakeml", "--api", live, "--building", "b18", "--out", str(out)]) == 0
    assert len(obspy.read_events(str(out))) == 1
    capsys.readouterr()
    out = tmp_path / "b17.mseed"
    assert main(["export", "mseed", "--api", live, "--building", "b17", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "404" in err and "no fused floor records" in err
    assert not out.exists()


def test_cli_errors_are_one_line(tmp_path, capsys):
    dead = "http://127.0.0.1:9"  # discard port: nothing listens
    cases = [
        ["export", "mseed", "--api", dead, "--out", str(tmp_path / "x")],
        ["export", "geojson", "--api", dead, "--out", str(tmp_path / "x")],
        ["export", "mseed", "--result", "r.json", "--out", str(tmp_path / "x")],
        ["export", "geojson", "--result", str(tmp_path / "missing.json"), "--out", "x"],
    ]
    expected = ["needs --building", "cannot reach", "geojson only", "cannot read result file"]
    for argv, needle in zip(cases, expected, strict=True):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and needle in err, err


def test_cli_geojson_from_result_files(tmp_path):
    res = tmp_path / "result.json"
    res.write_text(json.dumps(result("b17", "green", 0.003)))
    building = tmp_path / "building.json"
    building.write_text(json.dumps(BUILDING))
    out = tmp_path / "out.geojson"
    argv = ["export", "geojson", "--result", str(res), "--out", str(out)]
    assert main(argv) == 2  # no building file: no location
    assert main([*argv, "--building-file", str(building)]) == 0
    (feature,) = json.loads(out.read_text())["features"]
    assert feature["geometry"]["coordinates"] == [-118.25, 34.05]
    assert feature["properties"]["tag"] == "green"


def test_floor_histories_are_decimated_to_a_plot_and_keep_unknowns_null(assessed, sessions):
    n = 4500  # > 2 x MAX_HISTORY_POINTS: a step of 3
    disp = {0: np.zeros(n), 1: np.linspace(0.0, 0.05, n), 2: np.full(n, np.nan)}
    records = exports.FloorRecords(
        "b17",
        1_767_225_630.0,
        200.0,
        {0: np.zeros(n)},
        disp_starttime_s=1_767_225_640.0,
        disp_m=disp,
        disp_source={0: "measured", 1: "interpolated", 2: "unknown"},
    )
    assessed_with(sessions, records)
    r = assessed.get("/v1/buildings/b17/assessment/floors")
    assert r.status_code == 200, r.text
    doc = r.json()
    assert doc["starttime"] == "2026-01-01T00:00:40.000Z"
    assert doc["sampling_rate_hz"] == pytest.approx(200.0 / 3)
    assert [f["floor"] for f in doc["floors"]] == [0, 1, 2]
    assert [f["source"] for f in doc["floors"]] == ["measured", "interpolated", "unknown"]
    assert len(doc["floors"][1]["displacement_m"]) == 1500
    assert doc["floors"][1]["displacement_m"][-1] == pytest.approx(disp[1][::3][-1], abs=1e-6)
    assert all(v is None for v in doc["floors"][2]["displacement_m"])
    assessed_with(sessions, some_records())
    r = assessed.get("/v1/buildings/b17/assessment/floors")  # records without histories
    assert r.status_code == 404 and r.json()["code"] == "no_floor_records"
