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
    ],
)
def test_bad_metadata_is_reported(tmp_path, overrides, needle):
    report = contract.validate_folder(write_folder(tmp_path, n_phones=1, meta_overrides=overrides))
    assert not report.ok
    assert any(needle in p for p in report.problems), report.problems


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
    ],
)
def test_bad_building_is_reported(change, needle):
    report = contract.validate_building({**BUILDING, **change})
    assert any(needle in p for p in report.problems), report.problems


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
