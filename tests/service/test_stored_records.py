"""Fused floor records: the worker stores the chain's, the exports serve them, nothing reruns.

One small simulated building (demo-4story, one phone per floor) goes through
:func:`service.workers.assessment.run_chain`, the worker's chain call, once per module;
its result is saved as the worker saves it (both backends).
"""

from __future__ import annotations

import io
import json
import threading
from importlib import resources

import httpx
import numpy as np
import obspy
import pytest
from sqlalchemy import func, select

import pipeline.chain
import service.workers.assessment
from clients.sim import groundmotion, scenario
from pipeline.io import read_folder
from pipeline.units import G_TO_M_S2
from service.store import records
from service.store.assessments import save_assessment
from service.store.buildings import register_building
from service.store.db import session_scope
from service.store.models import Assessment, FloorRecordsRow
from service.store.transactions import unit_of_work
from service.workers.assessment import run_chain
from tests.service.live_server import LiveServer

BUILDING = json.loads(
    (resources.files("clients.sim") / "buildings" / "demo-4story.json").read_text()
)
BUILDING_ID = BUILDING["building_id"]
PARALLEL_EXPORTS = 20


@pytest.fixture(scope="module")
def chain_result(tmp_path_factory) -> dict:
    motion = groundmotion.stochastic_ground_motion(
        duration_s=10.0, pga_m_s2=0.3 * G_TO_M_S2, seed=3
    )
    phones = scenario.default_phones(len(BUILDING["story_heights_m"]), 1)
    simulated = scenario.simulate_scenario(motion, BUILDING, phones, seed=3)
    folder = scenario.write_scenario(simulated, tmp_path_factory.mktemp("records") / "b")
    return run_chain(read_folder(folder), {}, {})


@pytest.fixture
def stored(sessions, chain_result) -> int:
    """The chain's result saved as a worker saves it; the assessment id."""
    with session_scope(sessions) as session, unit_of_work(session):
        register_building(session, BUILDING)
        _, assessment = save_assessment(session, BUILDING_ID, chain_result)
    return assessment.id


def test_the_stored_records_are_the_chains(sessions, chain_result, stored):
    want = chain_result["records"]
    with session_scope(sessions) as session:
        got = records.floor_records(session, stored, BUILDING_ID)
        row = session.get(FloorRecordsRow, stored)
        assert row.encoding == records.ENCODING
        raw = sum(a.nbytes for a in want["floor_acc_m_s2"].values())
        raw += sum(a.nbytes for a in want["floor_disp_m"].values())
        assert len(row.payload) < raw  # compressed
    assert got.building_id == BUILDING_ID
    assert (got.starttime_s, got.fs, got.disp_starttime_s) == (
        want["starttime_s"],
        want["fs_hz"],
        want["disp_starttime_s"],
    )
    assert sorted(got.acc_m_s2) == sorted(want["floor_acc_m_s2"])
    for floor, acc in want["floor_acc_m_s2"].items():
        np.testing.assert_allclose(got.acc_m_s2[floor], acc, rtol=0, atol=1e-9, equal_nan=True)
    assert sorted(got.disp_m) == sorted(want["floor_disp_m"])
    for floor, disp in want["floor_disp_m"].items():
        np.testing.assert_allclose(got.disp_m[floor], disp, rtol=0, atol=1e-9, equal_nan=True)
    assert dict(got.disp_source) == want["floor_source"]


def test_one_records_row_per_assessment_written_with_it_or_not_at_all(
    sessions, chain_result, stored
):
    with session_scope(sessions) as session:
        with unit_of_work(session):
            event_id = session.get(Assessment, stored).event_id
            _, again = save_assessment(  # a re-assessment of the event
                session, BUILDING_ID, chain_result, event_id=event_id
            )
        again_id = again.id
        broken = {**chain_result, "records": {**chain_result["records"], "floor_acc_m_s2": None}}
        with pytest.raises((AttributeError, TypeError)), unit_of_work(session):
            save_assessment(session, BUILDING_ID, broken, event_id=event_id)
    with session_scope(sessions) as session:
        rows = session.scalars(select(FloorRecordsRow.assessment_id)).all()
        assert sorted(rows) == [stored, again_id]
        assert session.scalar(select(func.count()).select_from(Assessment)) == 2


def test_exports_are_served_from_the_stored_records_without_the_chain(
    client, monkeypatch, chain_result, stored
):
    def no_chain(*args, **kwargs):
        raise AssertionError("the API process ran the chain")

    monkeypatch.setattr(pipeline.chain, "assess", no_chain)
    monkeypatch.setattr(service.workers.assessment, "load_reading", no_chain)
    r = client.get(f"/v1/buildings/{BUILDING_ID}/export.mseed")
    assert r.status_code == 200, r.text
    stream = obspy.read(io.BytesIO(r.content))
    want = chain_result["records"]["floor_acc_m_s2"]
    assert {int(tr.stats.location) for tr in stream} == set(want)
    for tr in stream:
        acc = want[int(tr.stats.location)]
        start = round((tr.stats.starttime.timestamp - chain_result["records"]["starttime_s"]) * 200)
        np.testing.assert_allclose(tr.data, acc[start : start + tr.stats.npts], atol=1e-9)
    r = client.get(f"/v1/buildings/{BUILDING_ID}/assessment/floors")
    assert r.status_code == 200, r.text
    assert [f["floor"] for f in r.json()["floors"]] == sorted(
        chain_result["records"]["floor_disp_m"]
    )


def test_an_assessment_without_stored_records_is_a_404_naming_why(client, sessions, chain_result):
    with session_scope(sessions) as session, unit_of_work(session):
        register_building(session, BUILDING)
        doc = {k: v for k, v in chain_result.items() if k != "records"}  # as before 0004
        save_assessment(session, BUILDING_ID, doc)
    for path in ("export.mseed", "export.stationxml", "assessment/floors"):
        r = client.get(f"/v1/buildings/{BUILDING_ID}/{path}")
        assert r.status_code == 404, r.text
        assert r.json()["code"] == "no_floor_records"
        assert "written before the service stored records" in r.json()["detail"]


def test_twenty_parallel_anonymous_mseed_exports_all_answer(app, stored):
    server = LiveServer(app)
    url = f"{server.url}/v1/buildings/{BUILDING_ID}/export.mseed"
    statuses: list[int] = []
    lock = threading.Lock()
    go = threading.Barrier(PARALLEL_EXPORTS)

    def fetch() -> None:
        go.wait()
        status = httpx.get(url, timeout=60.0).status_code
        with lock:
            statuses.append(status)

    threads = [threading.Thread(target=fetch) for _ in range(PARALLEL_EXPORTS)]
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=90.0)
    finally:
        server.stop()
    assert statuses.count(200) == PARALLEL_EXPORTS, statuses
