"""bench.assess2d's scoring: heading errors in both chain frames, wrapping, aggregation.

Hand-made results and truths only (poses from :func:`clients.sim.orientation.pose`): no
simulation, no chain.
"""

import math

import pytest

from bench import assess2d
from clients.sim.orientation import pose


def _device(device_id, floor, model, heading_deg, *, tilt_deg=0.0, tilt_axis_deg=0.0, slip=0.0):
    """A truth device whose x axis points at azimuth ``heading_deg`` (building x = north)."""
    p = pose(heading_deg, 0.0, tilt_deg=tilt_deg, tilt_axis_deg=tilt_axis_deg)
    return {
        "device_id": device_id,
        "floor": floor,
        "model": model,
        "slip_fraction_vs_floor": slip,
        "pose": p.to_dict(),
    }


def _truth(devices, tag="yellow", peaks=(0.01, 0.008)):
    return {
        "tag": tag,
        "max_peak_idr": max(peaks),
        "stories": [
            {"story": k + 1, "peak_idr": v, "peak_idr_axes": {"x": v * 0.8, "y": v * 0.6}}
            for k, v in enumerate(peaks)
        ],
        "devices": devices,
    }


def _result(frame, headings, *, reference=None, tag="yellow", peaks=(0.01, 0.008), tilts=None):
    """A slim chain result whose phones report ``headings`` {device_id: deg or None}."""
    phones = []
    for device_id, h in headings.items():
        phone = {"device_id": device_id, "heading_deg": h, "heading_sd_deg": 1.0}
        if tilts is not None:
            phone["tilt_deg"] = tilts[device_id]
        phones.append(phone)
    out = {
        "tag": tag,
        "max_peak_idr": max(peaks),
        "stories": [{"story": k + 1, "peak_idr": v} for k, v in enumerate(peaks)],
        "phones": phones,
    }
    if frame is not None:
        out["orientation"] = {"frame": frame, "reference_device": reference}
    return out


@pytest.mark.parametrize(
    ("angle", "wrapped"), [(0.0, 0.0), (190.0, -170.0), (-180.0, -180.0), (540.0, -180.0)]
)
def test_wrap_deg_lands_in_the_half_open_circle(angle, wrapped):
    assert assess2d.wrap_deg(angle) == pytest.approx(wrapped)


def test_the_true_heading_is_the_yaw_counterclockwise_from_building_x():
    # x axis at azimuth 30 (clockwise from north = building x): 30 deg clockwise, i.e. -30
    level = _device("a", 0, "galaxy-s7", 30.0)
    assert assess2d.true_heading_deg(level) == pytest.approx(-30.0, abs=1e-9)
    assert assess2d.true_tilt_deg(level) == pytest.approx(0.0, abs=1e-6)
    # a tilted surface moves the leveled x axis by a fraction of a degree only
    tilted = _device("b", 0, "galaxy-s7", 100.0, tilt_deg=4.0, tilt_axis_deg=60.0)
    assert assess2d.true_heading_deg(tilted) == pytest.approx(-100.0, abs=0.2)
    assert assess2d.true_tilt_deg(tilted) == pytest.approx(4.0, abs=1e-6)
    assert assess2d.true_heading_deg({"device_id": "c"}) is None  # a 1-D truth: no pose


def test_building_axes_headings_are_compared_directly_across_the_wrap():
    devices = [_device("a", 0, "galaxy-s7", -179.0), _device("b", 1, "lg-g5", 90.0)]
    # truths: +179 and -90 (counterclockwise); the chain says -179 (+2 across the wrap), -93
    result = _result("building-axes", {"a": -179.0, "b": -93.0})
    out = assess2d.heading_errors(result, _truth(devices))
    errors = {e["device_id"]: e["heading_error_deg"] for e in out["entries"]}
    assert out["reason"] is None
    assert errors["a"] == pytest.approx(2.0, abs=1e-9)
    assert errors["b"] == pytest.approx(-3.0, abs=1e-9)


def test_reference_phone_headings_are_compared_as_differences_from_the_reference():
    true_azimuths = {"r": 70.0, "a": 250.0, "b": 10.0}
    devices = [_device(k, i, "nexus-5x", h) for i, (k, h) in enumerate(true_azimuths.items())]
    true_ccw = {k: -h for k, h in true_azimuths.items()}
    made = {"a": 4.0, "b": -1.5}  # the chain's errors
    # the chain's frame: its reference at 0.5 deg (not exactly 0), others relative to it
    headings = {"r": 0.5} | {
        k: assess2d.wrap_deg(true_ccw[k] - true_ccw["r"] + 0.5 + e) for k, e in made.items()
    }
    out = assess2d.heading_errors(
        _result("reference-phone", headings, reference="r"), _truth(devices)
    )
    errors = {e["device_id"]: e["heading_error_deg"] for e in out["entries"]}
    assert set(errors) == {"a", "b"}  # the reference, 0 by construction, is left out
    assert errors["a"] == pytest.approx(4.0, abs=1e-9)
    assert errors["b"] == pytest.approx(-1.5, abs=1e-9)


def test_headings_are_not_scored_without_a_frame_or_a_reference_heading():
    devices = [_device("r", 0, "galaxy-s7", 0.0), _device("a", 0, "galaxy-s7", 45.0)]
    today = assess2d.heading_errors(_result(None, {"r": None, "a": None}), _truth(devices))
    assert today["reason"] is not None
    assert all(e["heading_error_deg"] is None for e in today["entries"])
    no_ref = _result("reference-phone", {"r": None, "a": -45.0}, reference="r")
    assert assess2d.heading_errors(no_ref, _truth(devices))["reason"] is not None
    raised = assess2d.heading_errors({"error": "ValueError: x"}, _truth(devices))
    assert raised["reason"] == "the chain raised" and raised["entries"] == []


def test_a_phone_without_a_heading_is_counted_apart_and_tilts_are_scored():
    devices = [
        _device("a", 0, "galaxy-s7", 0.0, tilt_deg=3.0),
        _device("b", 0, "galaxy-s7", 0.0, tilt_deg=2.0),
    ]
    result = _result("building-axes", {"a": 1.0, "b": None}, tilts={"a": 3.5, "b": 1.0})
    stats = assess2d.heading_stats(assess2d.heading_errors(result, _truth(devices))["entries"])
    assert (stats["n"], stats["n_missing"]) == (1, 1)
    assert stats["median_deg"] == pytest.approx(1.0, abs=1e-9)
    assert stats["within_2sd"] == 1.0  # |1.0| <= 2 x 1.0
    assert stats["n_tilt"] == 2
    assert stats["tilt_median_deg"] == pytest.approx(0.75, abs=1e-6)  # |0.5| and |-1.0|


def test_aggregation_per_model_and_per_floor_uses_absolute_errors():
    entries = [
        {"model": m, "floor": f, "heading_error_deg": e, "heading_sd_deg": None}
        for m, f, e in [
            ("galaxy-s7", 0, -2.0),
            ("galaxy-s7", 1, 4.0),
            ("galaxy-s7", 1, 6.0),
            ("lg-g5", 0, 10.0),
            ("lg-g5", 2, None),
        ]
    ]
    by_model = assess2d.grouped_heading_stats(entries, "model")
    assert list(by_model) == ["galaxy-s7", "lg-g5"]
    assert by_model["galaxy-s7"]["median_deg"] == pytest.approx(4.0)
    assert by_model["galaxy-s7"]["p90_deg"] == pytest.approx(5.6)  # numpy linear, of 2, 4, 6
    assert (by_model["lg-g5"]["n"], by_model["lg-g5"]["n_missing"]) == (1, 1)
    by_floor = assess2d.grouped_heading_stats(entries, "floor")
    assert list(by_floor) == [0, 1, 2]
    assert by_floor[0]["median_deg"] == pytest.approx(6.0)
    assert math.isnan(by_floor[2]["median_deg"]) and by_floor[2]["n_missing"] == 1
    overall = assess2d.heading_stats(entries)
    assert overall["median_deg"] == pytest.approx(5.0)  # of 2, 4, 6, 10


def test_scores_count_yellow_tagged_green_and_pool_per_model_over_scenarios():
    devices = [_device("a", 0, "galaxy-s7", 0.0), _device("b", 1, "lg-g5", 0.0)]
    ok = _result("building-axes", {"a": 2.0, "b": -1.0})
    ok["stories"][0]["peak_idr_axes"] = {"x": 0.0088, "y": 0.006}  # truth x 0.008, y 0.006
    missed = _result("building-axes", {"a": 8.0, "b": 3.0}, tag="green", peaks=(0.005, 0.004))
    rows = [
        {"truth": _truth(devices), "quaketag": assess2d.score(ok, _truth(devices))},
        {"truth": _truth(devices), "quaketag": assess2d.score(missed, _truth(devices))},
    ]
    assert rows[0]["quaketag"]["axes_errors"]["x"] == [pytest.approx(0.1)]
    assert rows[0]["quaketag"]["axes_errors"]["y"] == [pytest.approx(0.0)]
    totals = assess2d.overall(rows)
    assert totals["yellow_to_green"] == 1 and totals["red_to_green"] == 0
    assert totals["tag_agreement"] == 0.5
    assert totals["median"] == pytest.approx(0.25)  # 0, 0, 0.5, 0.5
    assert totals["headings_by_model"]["galaxy-s7"]["median_deg"] == pytest.approx(5.0)
    assert totals["headings_by_model"]["lg-g5"]["median_deg"] == pytest.approx(2.0)
    assert totals["frames"] == {"building-axes": 2}
