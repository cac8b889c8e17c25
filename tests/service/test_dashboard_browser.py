"""The dashboard in headless Chromium: tags, filters, map, drift profile, phones, staleness.

The API runs under uvicorn in a thread on a free port, on SQLite, with three
buildings: ``c3`` assessed by the real chain (a simulated 3-story frame,
one phone a floor), ``annex`` with a red CONTRACT §3 result written by hand,
and ``depot`` (no location, never assessed), in Debian's Chromium
(``tests/service/browser.py``: a missing browser FAILS the test). The
screenshot goes to ``tests/artifacts/dashboard.png``
(``QUAKETAG_TEST_ARTIFACTS`` overrides the folder). The building page's
rendering of each CONTRACT §3 key is tested on hand-written documents in
``test_dashboard_render.py``.
"""

from __future__ import annotations

import os
import re
from datetime import UTC, datetime
from pathlib import Path

import pytest

from clients.sim import scenario
from clients.sim.groundmotion import stochastic_ground_motion
from pipeline.chain import assess
from pipeline.io import read_folder
from service import migrations
from service.api.app import create_app
from service.settings import Settings
from service.store.assessments import save_assessment
from service.store.buildings import register_building
from service.store.db import make_engine, make_sessionmaker, session_scope
from service.store.events import open_event
from service.store.transactions import unit_of_work
from tests.service.browser import chromium
from tests.service.live_server import LiveServer

REPO = Path(__file__).resolve().parents[2]
ARTIFACTS = Path(os.environ.get("QUAKETAG_TEST_ARTIFACTS", REPO / "tests" / "artifacts"))

C3 = {
    "building_id": "c3",
    "name": "Frame Hall",
    "story_heights_m": [4.0, 3.6, 3.6],
    "structure_type": "steel-moment-frame",
    "first_period_s": 0.7,
    "location": {"lat": 34.0522, "lon": -118.2437},
}
ANNEX = {
    "building_id": "annex",
    "name": "Annex",
    "story_heights_m": [3.5, 3.5],
    "structure_type": "steel-moment-frame",
    "location": {"lat": 34.0610, "lon": -118.2300},
}
DEPOT = {"building_id": "depot", "story_heights_m": [5.0], "structure_type": "steel-moment-frame"}
SHED = {"building_id": "shed", "story_heights_m": [3.0], "structure_type": "steel-moment-frame"}
UNKNOWN_RESULT = {  # what the chain returns when it finds no shaking: no event window
    "building_id": "shed",
    "event": None,
    "tag": "unknown",
    "max_peak_idr": None,
    "stories": [{"story": 1, "peak_idr": None, "source": "unknown"}],
    "floors": [],
    "provenance": {"tag_reason": "no shaking found"},
}
RED_RESULT = {
    "building_id": "annex",
    "event": {"start": "2027-01-01T00:00:31.000Z", "end": "2027-01-01T00:00:50.000Z"},
    "tag": "red",
    "max_peak_idr": 0.031,
    "stories": [
        {"story": 1, "peak_idr": 0.031, "source": "measured"},
        {"story": 2, "peak_idr": None, "source": "unknown"},
    ],
    "floors": [
        {"floor": f, "devices_used": [], "devices_rejected": [], "peak_displacement_m": None}
        for f in range(3)
    ],
    "provenance": {
        "tag_reason": "hand-written",
        "config": {"tag": {"limits": {"steel-moment-frame": {"yellow": 0.007, "red": 0.025}}}},
    },
}
TAG_TEXT = {
    "green": "GREEN · INSPECTED",
    "yellow": "YELLOW · RESTRICTED USE",
    "red": "RED · UNSAFE",
}
TAG_RGB = {"green": "rgb(26, 127, 55)", "yellow": "rgb(212, 167, 44)", "red": "rgb(207, 34, 46)"}


@pytest.fixture(scope="module")
def chain_result(tmp_path_factory) -> dict:
    motion = stochastic_ground_motion(seed=5, duration_s=12.0, pga_m_s2=1.5)
    phones = [
        scenario.PhoneSpec(floor=f, model="galaxy-s7", surface="rubber-shell") for f in range(4)
    ]
    simulated = scenario.simulate_scenario(motion, C3, phones, seed=5)
    folder = scenario.write_scenario(simulated, tmp_path_factory.mktemp("c3"))
    return assess(read_folder(folder), keep_records=True)


@pytest.fixture(scope="module")
def served(tmp_path_factory, chain_result):
    folder = tmp_path_factory.mktemp("api")
    engine = make_engine(f"sqlite:///{folder / 'quaketag.db'}")
    migrations.upgrade(engine)
    with session_scope(make_sessionmaker(engine)) as session, unit_of_work(session):
        for doc in (C3, ANNEX, DEPOT, SHED):
            register_building(session, doc)
        save_assessment(session, "c3", chain_result)  # its floor records too
        save_assessment(session, "annex", RED_RESULT)
        event = open_event(session, "shed", datetime(2027, 1, 1, tzinfo=UTC))
        save_assessment(session, "shed", UNKNOWN_RESULT, event_id=event.id)
    app = create_app(Settings(data_dir=folder, database_url=str(engine.url)), engine=engine)
    server = LiveServer(app)
    yield server
    server.stop()
    engine.dispose()


@pytest.fixture(scope="module")
def browser():
    with chromium() as b:
        yield b


def test_dashboard_shows_tags_drift_profile_and_goes_stale(served, browser, chain_result):
    tag = chain_result["tag"]
    assert tag in TAG_TEXT, f"the simulated building should get a definite tag, got {tag}"
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(f"{served.url}/?poll_s=0.5&stale_s=3")

    # the table: the chain's tag as text and as a colour class, the hand-written red one
    row = page.locator('#buildings tr[data-building-id="c3"]')
    row.wait_for(timeout=10_000)
    badge = row.locator(".tag")
    assert badge.inner_text() == TAG_TEXT[tag]
    assert f"row-{tag}" in row.get_attribute("class").split()
    assert f"tag-{tag}" in badge.get_attribute("class").split()
    assert badge.evaluate("e => getComputedStyle(e).backgroundColor") == TAG_RGB[tag]
    annex = page.locator('#buildings tr[data-building-id="annex"] .tag')
    assert annex.inner_text() == TAG_TEXT["red"]
    assert page.locator('#buildings tr[data-building-id="depot"] .tag').inner_text() == (
        "not assessed"
    )
    assert page.locator("#map a.point").count() == 2  # depot has no location

    # filters: by tag, then by text
    page.select_option("#filter-tag", "red")
    assert page.locator("#buildings tbody tr[data-building-id]").count() == 1
    page.select_option("#filter-tag", "")
    page.fill("#filter-text", "HALL")
    ids = page.locator("#buildings tbody tr[data-building-id]").evaluate_all(
        "rows => rows.map(r => r.dataset.buildingId)"
    )
    assert ids == ["c3"]
    page.fill("#filter-text", "")

    # the building page: one drawn story per story, both tag limits, the phones
    row.locator("a").click()
    page.wait_for_selector("#drift-profile")
    stories = page.locator("#drift-profile g.story")
    assert stories.count() == len(C3["story_heights_m"])
    assert stories.evaluate_all("gs => gs.map(g => g.dataset.source)") == [
        s["source"] for s in chain_result["stories"]
    ]
    assert page.locator("#drift-profile .story rect.band").count() == sum(
        "peak_idr_low" in s for s in chain_result["stories"]
    )
    assert page.locator("#drift-profile [data-limit]").count() == 2
    assert page.locator("#floor-displacement g.floor circle").count() == 4
    page.wait_for_selector("#displacement-history")
    assert page.locator("#displacement-history g.history-floor polyline").count() == 4
    phones = page.locator("#phones tbody tr[data-device-id]")
    assert phones.count() == len(chain_result["provenance"]["phones"])
    # each phone's heading as the chain gave it: a number, "undetermined", or none estimated
    for p in chain_result["provenance"]["phones"]:
        cell = page.locator(f'#phones tr[data-device-id="{p["device_id"]}"] td.heading')
        if p.get("heading_deg") is not None:
            shown = float(cell.inner_text().split("°")[0])
            assert abs(shown - p["heading_deg"]) <= 0.05 + 1e-9
        else:
            assert cell.inner_text() in {"—", "undetermined"}
    assert page.locator("#frame-note").count() == 1
    assert page.locator("#building-heading .tag").inner_text() == TAG_TEXT[tag]
    page.wait_for_function("document.getElementById('status').dataset.state === 'live'")

    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "dashboard.png"), full_page=True)

    # a story without data is drawn as unknown, never as a zero drift
    page.locator('#map a.point[data-building-id="annex"]').click()
    page.wait_for_selector("#building-heading .tag-red")
    sources = page.locator("#drift-profile g.story").evaluate_all(
        "gs => gs.map(g => g.dataset.source)"
    )
    assert sources == ["measured", "unknown"]
    assert page.locator("#drift-profile g.story[data-source=unknown] .peak").count() == 0

    # an assessment without an event window shows its tag; the page stays live
    page.goto(f"{served.url}/?poll_s=0.5&stale_s=3#/buildings/shed")
    page.wait_for_selector("#building-heading .tag-unknown")
    assert page.locator('#buildings tr[data-building-id="shed"] .tag').inner_text() == "UNKNOWN"
    page.wait_for_timeout(1200)  # two more polls
    assert page.locator("#status").get_attribute("data-state") == "live"

    # an unreachable API turns the page stale within a poll
    served.stop()
    page.wait_for_function(
        "document.getElementById('status').dataset.state === 'stale'", timeout=10_000
    )
    assert re.match(r"STALE", page.locator("#status").inner_text())
    assert errors == []
