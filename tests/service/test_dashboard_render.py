"""The dashboard's building page on hand-written CONTRACT §3 documents (v2 and older).

No API and no chain: Chromium loads the real ``index.html`` and ``app.js``, and
every request the page makes is answered from the dictionaries below
(playwright's request routing), so each case renders exactly one document:

- a building whose axes are known: the drift profile as the vector peak with a
  bar per axis per story, the frame note, each phone's heading and tilt with
  their sd and the heading's source, a phone whose heading is undetermined;
- a building in the ``reference-phone`` frame: headings relative to the phone
  named, no per-axis bars;
- an assessment stored before contract v2 (none of those keys): it renders;
- device ids, reasons and the reference phone as user data: shown as text.
"""

from __future__ import annotations

import copy
import json
from urllib.parse import urlsplit

import pytest

from service.dashboard import STATIC_DIR
from tests.service.browser import chromium

ORIGIN = "http://dashboard.test"
CONTENT_TYPES = {".html": "text/html", ".js": "text/javascript", ".css": "text/css"}

BUILDING = {
    "building_id": "b2",
    "name": "Two Axes Hall",
    "story_heights_m": [4.0, 3.5, 3.5],
    "structure_type": "steel-moment-frame",
    "axes_azimuth_deg": 30.0,
}
LIMITS = {"tag": {"limits": {"steel-moment-frame": {"yellow": 0.007, "red": 0.025}}}}


def phone(device_id: str, floor: int, **keys) -> dict:
    return {"device_id": device_id, "floor": floor, "model": "galaxy-s7", "used": True, **keys}


V2_AXES = {
    "building_id": "b2",
    "event": {"start": "2027-01-01T00:00:30.000Z", "end": "2027-01-01T00:01:20.000Z"},
    "tag": "yellow",
    "max_peak_idr": 0.0081,
    "stories": [
        {
            "story": 1,
            "peak_idr": 0.0081,
            "source": "measured",
            "peak_idr_low": 0.0070,
            "peak_idr_high": 0.0093,
            "peak_idr_axes": {"x": 0.0075, "y": 0.0052},
        },
        {
            "story": 2,
            "peak_idr": 0.0060,
            "source": "measured",
            "peak_idr_axes": {"x": 0.0058, "y": 0.0021},
        },
        {"story": 3, "peak_idr": None, "source": "unknown"},
    ],
    "floors": [
        {"floor": f, "devices_used": [], "devices_rejected": [], "peak_displacement_m": 0.01 * f}
        for f in range(4)
    ],
    "provenance": {
        "config": LIMITS,
        "orientation": {
            "frame": "building-axes",
            "reference_device": "b2-f0-p1",
            "frame_sd_deg": 4.2,
            "frame_reason": None,
            "first_mode_hz": 1.43,
        },
        "phones": [
            phone(
                "b2-f0-p1",
                0,
                tilt_deg=1.2,
                tilt_sd_deg=0.05,
                heading_deg=31.6,
                heading_sd_deg=2.1,
                heading_source="data+compass",
            ),
            phone(
                "b2-f1-p1",
                1,
                tilt_deg=12.0,
                tilt_sd_deg=0.2,
                heading_deg=212.4,
                heading_sd_deg=3.0,
                heading_source="data",
            ),
            phone(
                "b2-f2-p1",
                2,
                used=False,
                reason="lone phone on floor 2: too little shaking to tie its heading",
                tilt_deg=3.0,
                tilt_sd_deg=0.1,
                heading_deg=None,
                heading_sd_deg=None,
            ),
            phone(
                "b2-f3-p1",
                3,
                tilt_deg=88.0,
                tilt_sd_deg=0.3,
                heading_deg=95.0,
                heading_sd_deg=25.0,
                heading_source="compass",
            ),
        ],
    },
}


def reference_frame() -> dict:
    """V2_AXES as the chain gives it when the building's axes are not known."""
    doc = copy.deepcopy(V2_AXES)
    for st in doc["stories"]:
        st.pop("peak_idr_axes", None)
    doc["provenance"]["orientation"] = {
        "frame": "reference-phone",
        "reference_device": "b2-f0-p1",
        "frame_sd_deg": 0.0,
        "frame_reason": "no usable compass on the phones the data tie together",
        "first_mode_hz": None,
    }
    doc["provenance"]["phones"][0].update(heading_deg=0.0, heading_sd_deg=0.0)
    return doc


V1_STORED = {  # an assessment stored before contract v2: none of the orientation keys
    "building_id": "b2",
    "event": {"start": "2027-01-01T00:00:30.000Z", "end": "2027-01-01T00:01:20.000Z"},
    "tag": "green",
    "max_peak_idr": 0.004,
    "stories": [
        {"story": 1, "peak_idr": 0.004, "source": "measured"},
        {"story": 2, "peak_idr": 0.003, "source": "interpolated"},
        {"story": 3, "peak_idr": 0.002, "source": "measured"},
    ],
    "floors": [
        {"floor": f, "devices_used": [], "devices_rejected": [], "peak_displacement_m": None}
        for f in range(4)
    ],
    "provenance": {
        "config": LIMITS,
        "phones": [phone("b2-f0-p1", 0), phone("b2-f1-p1", 1, used=False, reason="sliding")],
    },
}


@pytest.fixture(scope="module")
def browser():
    with chromium() as b:
        yield b


def answer(route, assessment: dict) -> None:
    """The API of CONTRACT §5 as far as the building page asks it, for ``assessment``."""
    path = urlsplit(route.request.url).path
    row = {
        "building": BUILDING,
        "tag": assessment["tag"],
        "max_peak_idr": assessment["max_peak_idr"],
        "assessed_at": "2027-01-01T00:02:00Z",
        "event": assessment["event"],
    }
    routes = {
        "/v1/buildings": [row],
        "/v1/buildings/b2": row,
        "/v1/buildings/b2/assessment": assessment,
        "/v1/events": [],
    }
    if path == "/" or path.startswith("/dashboard/"):
        name = "index.html" if path == "/" else path.removeprefix("/dashboard/")
        file = STATIC_DIR / name
        route.fulfill(status=200, body=file.read_bytes(), content_type=CONTENT_TYPES[file.suffix])
    elif path in routes:
        route.fulfill(status=200, body=json.dumps(routes[path]), content_type="application/json")
    else:  # the floors' histories among them: the page hides that plot
        route.fulfill(status=404, body='{"code": "http_404"}', content_type="application/json")


def console_error(message) -> bool:
    """A console error other than the 404 the page expects (no floor histories here)."""
    return message.type == "error" and not message.text.startswith("Failed to load resource")


@pytest.fixture
def show(browser):
    """Opens the building page of one assessment: (page, errors), the page's script and
    console errors gathered."""
    pages = []

    def open_page(assessment: dict):
        page = browser.new_page(viewport={"width": 1400, "height": 1000})
        pages.append(page)
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        page.on("console", lambda m: errors.append(m.text) if console_error(m) else None)
        page.route(f"{ORIGIN}/**", lambda route: answer(route, assessment))
        page.goto(f"{ORIGIN}/?poll_s=60#/buildings/b2")
        page.wait_for_selector("#drift-profile")
        return page, errors

    yield open_page
    for page in pages:
        page.close()


def cells(page, device_id: str) -> dict[str, str]:
    """The phones table's row of ``device_id`` by column header."""
    head = page.locator("#phones thead th").all_inner_texts()
    row = page.locator(f'#phones tr[data-device-id="{device_id}"]').locator("th, td")
    return dict(zip(head, row.all_inner_texts(), strict=True))


def test_vector_peak_with_the_building_axes_and_each_phones_heading(show):
    page, errors = show(V2_AXES)
    assert "vector" in page.locator("#drift-title").text_content()
    # one x and one y bar for each story with its peaks along the axes, none for the unknown
    for story, axes in ((1, {"x": 0.0075, "y": 0.0052}), (2, {"x": 0.0058, "y": 0.0021})):
        g = page.locator(f'#drift-profile g.story[data-story="{story}"]')
        bars = g.locator("rect.axis-bar")
        assert bars.evaluate_all("rs => rs.map(r => r.dataset.axis)") == ["x", "y"]
        values = bars.evaluate_all("rs => rs.map(r => Number(r.dataset.value))")
        assert values == [axes["x"], axes["y"]]
        # the vector's peak is never left of a component's (same scale, same zero)
        ends = bars.evaluate_all("rs => rs.map(r => r.x.baseVal.value + r.width.baseVal.value)")
        peak = g.locator("line.peak").evaluate("l => l.x1.baseVal.value")
        assert all(end <= peak + 1e-6 for end in ends)
        assert ends[0] > ends[1]  # x read larger than y in both stories
    assert page.locator('#drift-profile g.story[data-story="3"] rect.axis-bar').count() == 0
    assert page.locator("figure.plot figcaption .swatch").count() == 2

    note = page.locator("#frame-note")
    assert note.get_attribute("data-frame") == "building-axes"
    assert "building's axes (frame known to ± 4.2°)" in note.inner_text()
    assert "1.43 Hz" in note.inner_text()

    head = page.locator("#stories thead th").all_inner_texts()
    assert head == ["Story", "Peak drift (vector)", "90 % band", "Along x", "Along y", "Source"]
    story1 = page.locator('#stories tr[data-story="1"] td').all_inner_texts()
    assert story1[2:4] == ["0.75 %", "0.52 %"]
    assert page.locator('#stories tr[data-story="3"] td').all_inner_texts()[2:4] == ["—", "—"]

    assert "from the building's x axis" in page.locator("#heading-note").inner_text()
    f1 = cells(page, "b2-f1-p1")
    assert f1["Heading (building axes)"] == "212.4° ± 3.0°"
    assert f1["Tilt"] == "12.0° ± 0.20°"
    assert f1["Heading from"] == "data"
    assert f1["Floor"] == "1" and f1["Model"] == "galaxy-s7" and f1["Status"] == "used"
    assert cells(page, "b2-f0-p1")["Heading from"] == "data+compass"
    assert cells(page, "b2-f3-p1")["Heading (building axes)"] == "95.0° ± 25.0°"
    lone = cells(page, "b2-f2-p1")
    assert lone["Heading (building axes)"] == "undetermined"  # never a number it does not have
    assert lone["Heading from"] == "—"
    assert lone["Status"] == "masked"
    assert lone["Reason"].startswith("lone phone on floor 2")
    assert errors == []


def test_reference_phone_frame_names_the_phone_and_draws_no_axes(show):
    page, errors = show(reference_frame())
    note = page.locator("#frame-note")
    assert note.get_attribute("data-frame") == "reference-phone"
    assert "phone b2-f0-p1" in note.inner_text()
    assert "no usable compass on the phones the data tie together" in note.inner_text()
    assert "relative to phone b2-f0-p1" in page.locator("#heading-note").inner_text()
    assert page.locator("#drift-profile rect.axis-bar").count() == 0
    assert "Along x" not in page.locator("#stories thead").inner_text()
    ref = cells(page, "b2-f0-p1")
    assert ref["Heading (rel. to reference)"] == "0.0° ± 0.00° (reference)"
    assert cells(page, "b2-f1-p1")["Heading (rel. to reference)"] == "212.4° ± 3.0°"
    assert errors == []


def test_assessment_stored_before_v2_still_renders(show):
    page, errors = show(V1_STORED)
    assert page.locator("#drift-profile g.story").count() == 3
    assert page.locator("#drift-profile g.story line.peak").count() == 3
    assert page.locator("#drift-profile rect.axis-bar").count() == 0
    assert page.locator("#frame-note").get_attribute("data-frame") == "none"
    assert "not estimated" in page.locator("#heading-note").inner_text()
    row = cells(page, "b2-f1-p1")
    assert (row["Heading"], row["Tilt"], row["Heading from"]) == ("—", "—", "—")
    assert (row["Status"], row["Reason"]) == ("masked", "sliding")
    assert page.locator("#building-heading .tag-green").count() == 1
    assert errors == []


def test_no_provenance_at_all_still_renders(show):
    doc = {k: v for k, v in V1_STORED.items() if k != "provenance"}
    page, errors = show(doc)
    assert page.locator("#drift-profile g.story").count() == 3
    assert page.locator("#phones tbody td.note").inner_text().startswith("No per-phone")
    assert errors == []


def test_device_ids_reasons_and_the_reference_are_text_not_markup(show):
    evil = '<img src=x onerror="window.pwned=1">'
    doc = reference_frame()
    doc["provenance"]["orientation"]["reference_device"] = evil
    doc["provenance"]["orientation"]["frame_reason"] = "<b>bold</b>"
    doc["provenance"]["phones"][0]["device_id"] = evil
    doc["provenance"]["phones"][2]["reason"] = "<script>window.pwned=2</script>"
    doc["provenance"]["phones"][1]["heading_source"] = "<i>data</i>"
    page, errors = show(doc)
    assert page.evaluate("window.pwned") is None
    assert page.locator("#detail img, #detail b, #detail i, #detail script").count() == 0
    assert evil in page.locator("#frame-note").inner_text()
    assert "<b>bold</b>" in page.locator("#frame-note").inner_text()
    assert evil in page.locator("#heading-note").inner_text()
    texts = page.locator("#phones tbody").inner_text()
    assert evil in texts and "<script>window.pwned=2</script>" in texts and "<i>data</i>" in texts
    assert errors == []
