"""The contract validator (CONTRACT §1-2) and the tag table (§4)."""

import json

import numpy as np
import pytest

from pipeline import contract
from pipeline.tagging import DEFAULT_DRIFT_LIMITS, tag_for_drift

BUILDING = {
    "building_id": "b17",
    "name": "Example Hall",
    "story_heights_m": [4.57, 3.96, 3.96, 3.96],
    "structure_type": "steel-moment-frame",
    "location": {"lat": 34.05, "lon": -118.25},
}


def write_folder(tmp_path, *, n_phones=2, seconds=25.0, rate=100.0, meta_overrides=None, rows=None):
    (tmp_path / "building.json").write_text(json.dumps(BUILDING))
    for k in range(n_phones):
        stem = f"b17-f{k}-p01"
        meta = {
            "device_id": stem,
            "building_id": "b17",
            "floor": k,
            "model": "galaxy-s7",
            "nominal_rate_hz": rate,
            "surface": "shell",
        }
        meta.update(meta_overrides or {})
        (tmp_path / f"{stem}.json").write_text(json.dumps(meta))
        t = 1767225600.0 + np.arange(0, seconds, 1 / rate)
        body = rows if rows is not None else [f"{x:.6f},0.01,-0.02,9.81" for x in t]
        (tmp_path / f"{stem}.csv").write_text(contract.CSV_HEADER + "\n" + "\n".join(body) + "\n")
    return tmp_path


def test_valid_folder_passes(tmp_path):
    report = contract.validate_folder(write_folder(tmp_path))
    assert report.ok, report.problems


def test_calibration_sidecars_are_warnings_not_problems(tmp_path):
    folder = write_folder(tmp_path)
    (folder / "b17-f1-p01.calibration.json").write_text("{}")
    (folder / "b17-f7-p01.calibration.json").write_text("{}")
    report = contract.validate_folder(folder)
    assert report.ok, report.problems
    assert any(
        w.startswith("b17-f1-p01.calibration.json: a calibration sidecar (")
        for w in report.warnings
    )
    assert any("without b17-f7-p01.csv; ignored" in w for w in report.warnings)


@pytest.mark.parametrize(
    ("overrides", "needle"),
    [
        ({"floor": 9}, "outside the building"),
        ({"floor": -1}, "outside the building"),
        ({"floor": "2"}, "'floor' has the wrong type"),
        ({"device_id": "bad id!"}, "is not [A-Za-z0-9._-]"),
        ({"building_id": "other"}, "differs from building.json"),
        ({"nominal_rate_hz": 0}, "must be positive"),
        ({"nominal_rate_hz": True}, "wrong type"),
        ({"heading_deg": 360.0}, "heading_deg 360.0 is not in [0, 360) degrees"),
        ({"heading_deg": -0.5}, "is not in [0, 360)"),
        ({"heading_deg": "north"}, "'heading_deg' has the wrong type"),
        ({"position_m": [1.0, "a"]}, "position_m [1.0, 'a'] is not two finite numbers"),
        ({"position_m": [1.0]}, "is not two finite numbers"),
        ({"position_m": "12,4"}, "'position_m' has the wrong type"),
    ],
)
def test_bad_metadata_is_reported(tmp_path, overrides, needle):
    report = contract.validate_folder(write_folder(tmp_path, n_phones=1, meta_overrides=overrides))
    assert not report.ok
    assert any(needle in p for p in report.problems), report.problems


def test_v2_metadata_is_valid_and_known(tmp_path):
    overrides = {"heading_deg": 212.0, "position_m": [12.5, 4]}
    report = contract.validate_folder(write_folder(tmp_path, meta_overrides=overrides))
    assert report.ok, report.problems
    assert not any("unknown metadata fields" in w for w in report.warnings)


def test_missing_metadata_field(tmp_path):
    folder = write_folder(tmp_path, n_phones=1)
    meta_path = folder / "b17-f0-p01.json"
    meta = json.loads(meta_path.read_text())
    del meta["model"]
    meta_path.write_text(json.dumps(meta))
    report = contract.validate_folder(folder)
    assert any("missing required field 'model'" in p for p in report.problems)


def test_duplicate_device_ids_are_reported(tmp_path):
    folder = write_folder(tmp_path, n_phones=2, meta_overrides={"device_id": "same"})
    report = contract.validate_folder(folder)
    assert any("also used by" in p for p in report.problems)


def test_bad_samples_are_reported(tmp_path):
    (tmp_path / "short").mkdir()
    short = contract.validate_folder(write_folder(tmp_path / "short", seconds=5.0))
    assert any("needs >= 20" in p for p in short.problems)
    (tmp_path / "nan").mkdir()
    nan = contract.validate_folder(
        write_folder(tmp_path / "nan", n_phones=1, rows=["1767225600.0,nan,0,9.81"] * 3)
    )
    assert any("NaN" in p for p in nan.problems)


def test_rare_backwards_stamps_are_allowed_but_many_are_not(tmp_path):
    t = 1767225600.0 + np.arange(0, 25.0, 0.01)
    rare = t.copy()
    rare[100] = rare[99]  # one repeated stamp: allowed, warned
    (tmp_path / "a").mkdir()
    ok = contract.validate_folder(
        write_folder(tmp_path / "a", n_phones=1, rows=[f"{x:.6f},0,0,9.81" for x in rare])
    )
    assert ok.ok and any("repeated or backwards" in w for w in ok.warnings)
    many = t.copy()
    many[::20] = many[::20] - 0.5
    (tmp_path / "b").mkdir()
    bad = contract.validate_folder(
        write_folder(tmp_path / "b", n_phones=1, rows=[f"{x:.6f},0,0,9.81" for x in many])
    )
    assert any("max 1 %" in p for p in bad.problems)


def test_wrong_header_and_unpaired_files(tmp_path):
    folder = write_folder(tmp_path, n_phones=1)
    csv_path = folder / "b17-f0-p01.csv"
    csv_path.write_text(csv_path.read_text().replace("time_s", "t", 1))
    (folder / "orphan.csv").write_text(contract.CSV_HEADER + "\n")
    report = contract.validate_folder(folder)
    assert any("header" in p for p in report.problems)
    assert any("orphan.csv has no orphan.json" in p for p in report.problems)


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"story_heights_m": []}, "empty"),
        ({"story_heights_m": [3.0, -1.0]}, "story 2 height"),
        ({"location": {"lat": 95, "lon": 0}}, "location.lat"),
        ({"structure_type": 3}, "wrong type"),
        ({"axes_azimuth_deg": 360}, "axes_azimuth_deg 360 is not in [0, 360)"),
        ({"axes_azimuth_deg": "30"}, "'axes_azimuth_deg' has the wrong type"),
        ({"floor_masses_kg": [4e5, 4e5, 4e5]}, "has 3 values; floors 1..4 need 4"),
        ({"floor_masses_kg": [4e5, 4e5, 0, 4e5]}, "floor 3 mass 0 is not a positive number"),
        ({"priority": 0}, "priority 0 must be >= 1"),
        ({"priority": 1.0}, "'priority' has the wrong type"),
        ({"priority": True}, "'priority' has the wrong type"),
    ],
)
def test_bad_building_is_reported(change, needle):
    report = contract.validate_building({**BUILDING, **change})
    assert any(needle in p for p in report.problems), report.problems


def test_v2_building_keys_are_valid():
    doc = {**BUILDING, "axes_azimuth_deg": 30.0, "floor_masses_kg": [4.1e5, 4e5, 4e5, 3.2e5]}
    assert contract.validate_building({**doc, "priority": 1}).ok


def write_noise(folder, stem, start_s, seconds=12.0, rate=100.0, sd=0.01, header=None):
    t = start_s + np.arange(0, seconds, 1 / rate)
    acc = sd * np.random.default_rng(0).standard_normal((t.size, 3)) + [0.0, 0.0, 9.81]
    rows = [f"{x:.6f},{a:.5f},{b:.5f},{c:.5f}" for x, (a, b, c) in zip(t, acc, strict=True)]
    text = (header or contract.CSV_HEADER) + "\n" + "\n".join(rows) + "\n"
    (folder / f"{stem}{contract.NOISE_SUFFIX}").write_text(text)


def test_a_noise_recording_lets_a_recording_start_at_its_trigger(tmp_path):
    """CONTRACT §1: with a valid noise recording beside it, 12 s from the trigger is enough."""
    folder = write_folder(tmp_path, n_phones=1, seconds=12.0)
    report = contract.validate_folder(folder)
    assert any("needs >= 20" in p for p in report.problems)
    write_noise(folder, "b17-f0-p01", 1767225600.0 - 3600.0)
    report = contract.validate_folder(folder)
    assert report.ok, report.problems


@pytest.mark.parametrize(
    ("start_offset_s", "kwargs", "needle"),
    [
        (-3600.0, {"seconds": 5.0}, "spans 5.0 s, a noise recording needs >= 10.0 s"),
        (30.0, {}, "starts 30.0 s after its recording"),
        (-25 * 3600.0, {}, "ends 25.0 h before its recording; at most 24 h"),
        (-3600.0, {"sd": 1.0}, "a phone lying still scatters by at most"),
        (-3600.0, {"header": "t,x,y,z"}, "header 't,x,y,z'"),
    ],
)
def test_a_bad_noise_recording_is_a_problem(tmp_path, start_offset_s, kwargs, needle):
    folder = write_folder(tmp_path, n_phones=1)
    write_noise(folder, "b17-f0-p01", 1767225600.0 + start_offset_s, **kwargs)
    report = contract.validate_folder(folder)
    assert any(needle in p for p in report.problems), report.problems
    assert not any("has no b17-f0-p01.noise.json" in p for p in report.problems)


def test_a_noise_recording_without_its_recording_is_a_warning(tmp_path):
    folder = write_folder(tmp_path, n_phones=1)
    write_noise(folder, "b17-f5-p09", 1767225600.0 - 60.0)
    report = contract.validate_folder(folder)
    assert report.ok, report.problems
    assert any("b17-f5-p09.noise.csv: a noise recording without" in w for w in report.warnings)


@pytest.mark.parametrize(
    ("idr", "tag"),
    [
        (0.0, "green"),
        (0.00699, "green"),
        (0.007, "yellow"),
        (0.02499, "yellow"),
        (0.025, "red"),
        (0.08, "red"),
        (None, "unknown"),
    ],
)
def test_steel_moment_frame_tags_follow_contract_table(idr, tag):
    assert tag_for_drift(idr, "steel-moment-frame") == tag


def test_tag_limits_are_configuration():
    custom = {"steel-moment-frame": {"yellow": 0.01, "red": 0.03}}
    assert tag_for_drift(0.008, "steel-moment-frame", custom) == "green"
    assert tag_for_drift(0.008, "steel-moment-frame", DEFAULT_DRIFT_LIMITS) == "yellow"
    with pytest.raises(ValueError, match="no drift limits"):
        tag_for_drift(0.01, "adobe")
    with pytest.raises(ValueError, match="yellow < red"):
        tag_for_drift(0.01, "x", {"x": {"yellow": 0.03, "red": 0.01}})


def test_an_id_with_a_final_newline_is_refused(tmp_path):
    # Python's `$` also matches before a final newline: the validator must not take "b17\n"
    report = contract.validate_folder(write_folder(tmp_path, meta_overrides={"device_id": "p\n"}))
    assert any("device_id 'p\\n' is not" in p for p in report.problems)
    assert contract.validate_building({**BUILDING, "building_id": "b17\n"}).problems
    assert not contract.validate_building(BUILDING).problems


@pytest.mark.parametrize(
    ("field", "value", "needle"),
    [("heading_deg", 400.0, "heading_deg 400.0"), ("position_m", ["a", 1], "position_m")],
)
def test_assess_refuses_a_phone_placed_impossibly_in_one_line(
    tmp_path, capsys, field, value, needle
):
    import json

    from cli.main import main

    folder = tmp_path / "b1"
    folder.mkdir()
    (folder / "building.json").write_text(
        json.dumps({"building_id": "b1", "story_heights_m": [3.5], "structure_type": "wood-frame"})
    )
    meta = {"device_id": "b1-f0-p1", "building_id": "b1", "floor": 0, "model": "galaxy-s7",
            "nominal_rate_hz": 200.0, field: value}  # fmt: skip
    (folder / "b1-f0-p1.json").write_text(json.dumps(meta))
    (folder / "b1-f0-p1.csv").write_text("time_s,ax_mps2,ay_mps2,az_mps2\n1798761600.0,0,0,9.81\n")
    out = tmp_path / "result.json"
    assert main(["assess", str(folder), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err and "b1-f0-p1.json" in err
    assert not out.exists()
    assert any(needle in p for p in contract.validate_metadata(meta, "m.json").problems)
