"""Recording, metadata and building readers (CONTRACT §1-2) on small files."""

import json

import numpy as np
import pytest

from clients.sim import sensor
from pipeline import contract
from pipeline.io import (
    Building,
    PhoneMetadata,
    read_building,
    read_folder,
    read_metadata,
    read_recording,
)

EPOCH = 1_798_761_600.0
BUILDING = {
    "building_id": "b17",
    "name": "Example Hall",
    "story_heights_m": [4.57, 3.96],
    "structure_type": "steel-moment-frame",
    "location": {"lat": 34.05, "lon": -118.25},
    "year_built": 1971,
}
# Three rows, distinct on every axis so a column mix-up shows.
REL_T = [0.0, 0.005, 0.0101]
ACC = [[0.0131, -0.0202, 9.8214], [0.0150, -0.0190, 9.8100], [-0.0042, 0.0011, 9.7999]]
PHYPHOX_HEADER = (
    '"Time (s)","Acceleration x (m/s^2)","Acceleration y (m/s^2)","Acceleration z (m/s^2)"'
)


def meta(stem="b17-f1-p01", **overrides):
    doc = {
        "device_id": stem,
        "building_id": "b17",
        "floor": 1,
        "model": "galaxy-s7",
        "nominal_rate_hz": 200,
        "surface": "shell",
    }
    doc.update(overrides)
    return doc


def write_pair(folder, stem, header, rows, metadata=None):
    (folder / f"{stem}.csv").write_text(header + "\n" + "\n".join(rows) + "\n", encoding="utf-8")
    (folder / f"{stem}.json").write_text(json.dumps(metadata or meta(stem)))
    return folder / f"{stem}.csv"


def contract_rows(t0=EPOCH):
    return [f"{t0 + t:.6f},{a[0]},{a[1]},{a[2]}" for t, a in zip(REL_T, ACC, strict=True)]


def test_contract_file_reads_exact_stamps_in_file_order(tmp_path):
    rows = contract_rows()
    rows[1], rows[2] = rows[2], rows[1]  # a backwards stamp must stay where it was written
    path = write_pair(tmp_path, "p", contract.CSV_HEADER, rows, meta("p"))
    rec = read_recording(path)
    assert rec.source_format == "contract"
    expected_t = [float(r.split(",")[0]) for r in rows]
    assert rec.time_s.tolist() == expected_t  # bit-exact, unsorted
    np.testing.assert_array_equal(rec.acc_m_s2, np.array(ACC)[[0, 2, 1]])
    assert rec.metadata == PhoneMetadata("p", "b17", 1, "galaxy-s7", 200.0, "shell", None)
    assert rec.warnings == ()
    with pytest.raises(ValueError):
        rec.time_s[0] = 0.0  # read-only


def test_simulator_file_round_trips(tmp_path):
    """A file written by the simulator's own writer reads back to its values (6-decimal stamps)."""
    fs = 1000.0
    t = np.arange(0.0, 3.0, 1.0 / fs)
    truth = np.zeros((t.size, 3))
    truth[:, 2] = 9.80665
    rec = sensor.record_phone(t, truth, fs, sensor.phone_model("lg-g5"), 7, start_epoch_s=EPOCH)
    sensor.write_contract_csv(tmp_path / "p.csv", rec)
    (tmp_path / "p.json").write_text(json.dumps(meta("p", nominal_rate_hz=100.0)))
    got = read_recording(tmp_path / "p.csv")
    assert got.n_samples == rec.time_s.size
    np.testing.assert_allclose(got.time_s, rec.time_s, rtol=0, atol=0.6e-6)
    np.testing.assert_allclose(got.acc_m_s2, rec.acc_m_s2, rtol=1e-8, atol=0)


@pytest.mark.parametrize(
    ("header", "sep", "decimal", "extra_column", "fmt"),
    [
        (PHYPHOX_HEADER, ",", ".", False, "phyphox"),
        (PHYPHOX_HEADER + ',"Absolute acceleration (m/s^2)"', ",", ".", True, "phyphox"),
        (PHYPHOX_HEADER.replace(",", "\t"), "\t", ".", False, "phyphox"),
        (PHYPHOX_HEADER.replace(",", ";"), ";", ",", False, "phyphox"),
        ("time,X_value,Y_value,Z_value", ",", ".", False, "sensor-kinetics"),
        ("time;X_value;Y_value;Z_value", ";", ",", False, "sensor-kinetics"),
    ],
    ids=["phyphox", "phyphox-abs", "phyphox-tab", "phyphox-semicolon", "sk", "sk-locale"],
)
def test_app_exports_add_start_epoch(tmp_path, header, sep, decimal, extra_column, fmt):
    rows = []
    for t, a in zip(REL_T, ACC, strict=True):
        cells = [f"{t:.6E}" if fmt == "phyphox" else f"{t}", *(str(v) for v in a)]
        if extra_column:
            cells.append(str(float(np.linalg.norm(a))))
        rows.append(sep.join(c.replace(".", decimal) for c in cells))
    start = EPOCH + 0.25
    path = write_pair(tmp_path, "p", header, rows, meta("p", start_epoch_s=start))
    rec = read_recording(path)
    assert rec.source_format == fmt
    np.testing.assert_allclose(rec.time_s, start + np.array(REL_T), rtol=0, atol=1e-6)
    np.testing.assert_array_equal(rec.acc_m_s2, np.array(ACC))
    assert rec.metadata.start_epoch_s == start


@pytest.mark.parametrize(
    "header", [PHYPHOX_HEADER, "time,X_value,Y_value,Z_value"], ids=["phyphox", "sk"]
)
def test_app_export_without_start_epoch_is_refused(tmp_path, header):
    rows = [",".join(str(v) for v in (t, *a)) for t, a in zip(REL_T, ACC, strict=True)]
    path = write_pair(tmp_path, "p", header, rows, meta("p"))
    with pytest.raises(ValueError, match="start_epoch_s"):
        read_recording(path)


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf"])
def test_non_finite_row_is_named(tmp_path, bad):
    rows = contract_rows()
    rows[2] = rows[2].replace("9.7999", bad)
    path = write_pair(tmp_path, "p", contract.CSV_HEADER, rows, meta("p"))
    with pytest.raises(ValueError, match="line 4"):  # header is line 1, third sample line 4
        read_recording(path)


@pytest.mark.parametrize(
    ("header", "rows", "needle"),
    [
        ("time,ax,ay,az", None, "none of the known formats"),
        ("time_s,ax_mps2,ay_mps2", None, "none of the known formats"),
        (contract.CSV_HEADER, ["1798761600.0,0.1,0.2,9.8"], "at least 2"),
        (contract.CSV_HEADER, ["1798761600.0,0.1,0.2,9.8", "1798761600.005,0.1,9.8"], "line 3"),
        (contract.CSV_HEADER, ["1798761600.0,0.1,0.2,9.8", "1798761600.005,a,0.2,9.8"], "line 3"),
        (contract.CSV_HEADER, ["0.0,0.1,0.2,9.8", "0.005,0.1,0.2,9.8"], "not UNIX epoch"),
    ],
    ids=["wrong-header", "three-columns", "one-sample", "short-row", "text", "relative"],
)
def test_bad_csv_is_refused(tmp_path, header, rows, needle):
    path = write_pair(tmp_path, "p", header, rows or contract_rows(), meta("p"))
    with pytest.raises(ValueError, match=needle):
        read_recording(path)


def test_bad_metadata_lists_every_problem(tmp_path):
    bad = meta("p", floor=-1, nominal_rate_hz=0)
    del bad["model"]
    path = write_pair(tmp_path, "p", contract.CSV_HEADER, contract_rows(), bad)
    with pytest.raises(ValueError) as info:
        read_recording(path)
    message = str(info.value)
    for needle in ("missing required field 'model'", "floor -1", "must be positive"):
        assert needle in message


def test_metadata_checked_against_building(tmp_path):
    (tmp_path / "m.json").write_text(json.dumps(meta("m", floor=5)))
    assert read_metadata(tmp_path / "m.json").floor == 5  # no building: any floor >= 0
    with pytest.raises(ValueError, match="outside the building"):
        read_metadata(tmp_path / "m.json", n_stories=2)


def test_warnings_for_g_units_and_unknown_fields(tmp_path):
    rows = [
        f"{t},{a[0] / 9.80665},{a[1] / 9.80665},{a[2] / 9.80665}"
        for t, a in zip(REL_T, ACC, strict=True)
    ]
    metadata = meta("p", start_epoch_s=EPOCH, app_version="5.7")
    path = write_pair(tmp_path, "p", "time,X_value,Y_value,Z_value", rows, metadata)
    rec = read_recording(path)
    assert any("looks like g units" in w for w in rec.warnings)
    assert any("app_version" in w for w in rec.warnings)
    assert rec.metadata.extra == {"app_version": "5.7"}


def test_read_building(tmp_path):
    (tmp_path / "building.json").write_text(json.dumps(BUILDING))
    b = read_building(tmp_path / "building.json")
    assert b == Building(
        "b17",
        (4.57, 3.96),
        "steel-moment-frame",
        "Example Hall",
        {"lat": 34.05, "lon": -118.25},
        extra={"year_built": 1971},
    )
    assert b.n_stories == 2
    (tmp_path / "building.json").write_text(json.dumps({**BUILDING, "story_heights_m": [0]}))
    with pytest.raises(ValueError, match="story 1 height"):
        read_building(tmp_path / "building.json")


def test_read_folder_keeps_going_past_a_broken_phone(tmp_path):
    (tmp_path / "building.json").write_text(json.dumps(BUILDING))
    write_pair(tmp_path, "b17-f0-p01", contract.CSV_HEADER, contract_rows(), meta("b17-f0-p01"))
    write_pair(tmp_path, "b17-f2-p01", contract.CSV_HEADER, contract_rows(), meta("b17-f2-p01"))
    write_pair(tmp_path, "b17-f1-p02", "t,x,y,z", contract_rows(), meta("b17-f1-p02"))
    write_pair(tmp_path, "b17-f9-p01", contract.CSV_HEADER, contract_rows(), meta(floor=9))
    (tmp_path / "lonely.csv").write_text(contract.CSV_HEADER + "\n")
    truth = tmp_path / "truth"
    truth.mkdir()
    (truth / "b17-f0-p01.slip.csv").write_text("time_s,sliding\n")
    (truth / "truth.json").write_text("{}")

    reading = read_folder(tmp_path)
    assert reading.building.building_id == "b17"
    assert [r.device_id for r in reading.recordings] == ["b17-f0-p01", "b17-f2-p01"]
    reasons = dict(reading.failures)
    assert set(reasons) == {"b17-f1-p02", "b17-f9-p01", "lonely"}
    assert "none of the known formats" in reasons["b17-f1-p02"]
    assert "outside the building" in reasons["b17-f9-p01"]
    assert "no lonely.json" in reasons["lonely"]
    # a phone whose CSV fails but whose JSON is valid is rejected on its own floor
    floors = {device: floor for floor, device, _ in reading.rejections()}
    assert floors == {"b17-f1-p02": 1, "b17-f9-p01": None, "lonely": None}


def test_read_folder_repeated_device_id_is_a_failure(tmp_path):
    (tmp_path / "building.json").write_text(json.dumps(BUILDING))
    write_pair(tmp_path, "a", contract.CSV_HEADER, contract_rows(), meta("same"))
    write_pair(tmp_path, "b", contract.CSV_HEADER, contract_rows(), meta("same"))
    reading = read_folder(tmp_path)
    assert [r.device_id for r in reading.recordings] == ["same"]
    assert reading.failures == (("b", "device_id 'same' is also used by a"),)


@pytest.mark.parametrize("content", [None, "{not json", json.dumps({"building_id": "b17"})])
def test_read_folder_without_valid_building_is_an_error(tmp_path, content):
    write_pair(tmp_path, "p", contract.CSV_HEADER, contract_rows(), meta("p"))
    if content is not None:
        (tmp_path / "building.json").write_text(content)
    with pytest.raises(ValueError, match=r"building\.json"):
        read_folder(tmp_path)


def _calibration_doc(scale_diag, bias):
    from pipeline.calibration import Calibration

    E = np.column_stack([np.diag(scale_diag), bias])
    return Calibration(E=E).to_dict()


def test_a_calibration_beside_a_pair_is_applied_to_that_phone_only(tmp_path):
    """Seed Eq. 3-12 per axis, (a - B) / (1 + S_ii), against the closed form."""
    (tmp_path / "building.json").write_text(json.dumps(BUILDING))
    for stem in ("b17-f0-p01", "b17-f1-p01"):
        write_pair(tmp_path, stem, contract.CSV_HEADER, contract_rows(), meta(stem))
    scale, bias = [0.02, -0.015, 0.01], [0.1, -0.2, 0.15]
    path = tmp_path / "b17-f1-p01.calibration.json"
    path.write_text(json.dumps(_calibration_doc(scale, bias)))
    (tmp_path / "gone.calibration.json").write_text(json.dumps(_calibration_doc(scale, bias)))

    reading = read_folder(tmp_path)
    assert reading.failures == ()  # the lone calibration is ignored, not a phone
    plain, cal = reading.recordings
    assert plain.calibration_source is None
    np.testing.assert_array_equal(plain.acc_m_s2, np.array(ACC))
    assert cal.calibration_source == "b17-f1-p01.calibration.json"
    expected = (np.array(ACC) - np.array(bias)) / (1.0 + np.array(scale))
    np.testing.assert_allclose(cal.acc_m_s2, expected, rtol=0, atol=1e-12)
    assert not cal.acc_m_s2.flags.writeable
    np.testing.assert_array_equal(cal.time_s, plain.time_s)


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        ("{not json", "not valid JSON"),
        (json.dumps({"format": "other", "version": 1}), "version-1"),
        (json.dumps({"format": "quaketag-calibration", "version": 1}), "lacks"),
    ],
)
def test_a_bad_calibration_rejects_its_phone_and_names_the_file(tmp_path, content, needle):
    (tmp_path / "building.json").write_text(json.dumps(BUILDING))
    for stem in ("b17-f0-p01", "b17-f1-p01"):
        write_pair(tmp_path, stem, contract.CSV_HEADER, contract_rows(), meta(stem))
    (tmp_path / "b17-f1-p01.calibration.json").write_text(content)
    reading = read_folder(tmp_path)
    assert [r.device_id for r in reading.recordings] == ["b17-f0-p01"]
    ((stem, reason),) = reading.failures
    assert stem == "b17-f1-p01" and "b17-f1-p01.calibration.json" in reason and needle in reason


def test_v2_metadata_and_building_keys_are_read(tmp_path):
    doc = {**BUILDING, "axes_azimuth_deg": 30, "floor_masses_kg": [4e5, 3.2e5], "priority": 1}
    (tmp_path / "building.json").write_text(json.dumps(doc))
    b = read_building(tmp_path / "building.json")
    assert (b.axes_azimuth_deg, b.floor_masses_kg, b.priority) == (30.0, (4e5, 3.2e5), 1)
    assert b.extra == {"year_built": 1971}
    path = write_pair(
        tmp_path,
        "p",
        contract.CSV_HEADER,
        contract_rows(),
        meta("p", heading_deg=212, position_m=[12.5, 4]),
    )
    rec = read_recording(path)
    assert (rec.metadata.heading_deg, rec.metadata.position_m) == (212.0, (12.5, 4.0))
    assert rec.metadata.extra == {} and rec.warnings == ()
    bad = write_pair(tmp_path, "q", contract.CSV_HEADER, contract_rows(), meta(heading_deg=400))
    with pytest.raises(ValueError, match=r"heading_deg 400 is not in \[0, 360\)"):
        read_recording(bad)


def noise_rows(t0, seconds=12.0, rate=100.0):
    t = t0 + np.arange(0.0, seconds, 1.0 / rate)
    return [f"{x:.6f},0.011,-0.021,9.812" for x in t]


def write_noise(folder, stem, rows, header=contract.CSV_HEADER):
    text = header + "\n" + "\n".join(rows) + "\n"
    (folder / f"{stem}{contract.NOISE_SUFFIX}").write_text(text, encoding="utf-8")


def test_read_folder_reads_a_noise_recording_into_its_phone(tmp_path):
    (tmp_path / "building.json").write_text(json.dumps(BUILDING))
    for stem in ("b17-f0-p01", "b17-f1-p01"):
        write_pair(tmp_path, stem, contract.CSV_HEADER, contract_rows(), meta(stem))
    write_noise(tmp_path, "b17-f1-p01", noise_rows(EPOCH - 600.0))
    write_noise(tmp_path, "gone", noise_rows(EPOCH - 600.0))
    scale, bias = [0.02, -0.015, 0.01], [0.1, -0.2, 0.15]
    (tmp_path / "b17-f1-p01.calibration.json").write_text(json.dumps(_calibration_doc(scale, bias)))
    reading = read_folder(tmp_path)
    assert reading.failures == ()
    plain, with_noise = reading.recordings
    assert plain.noise is None
    noise = with_noise.noise
    assert noise.source == "b17-f1-p01.noise.csv" and noise.time_s.size == 1200
    assert noise.time_s[0] == EPOCH - 600.0 and not noise.acc_m_s2.flags.writeable
    expected = (np.array([0.011, -0.021, 9.812]) - bias) / (1.0 + np.array(scale))
    np.testing.assert_allclose(noise.acc_m_s2[0], expected, atol=1e-12)  # calibrated too
    assert reading.notes == (("gone", "gone.noise.csv has no gone.csv beside it; ignored"),)


@pytest.mark.parametrize(
    ("rows", "needle"),
    [
        (noise_rows(EPOCH - 600.0, seconds=4.0), "spans 4.0 s"),
        (noise_rows(EPOCH + 1.0), "after its recording"),
        (noise_rows(EPOCH - 2 * 86400.0), "at most 24 h"),
        (["not,a,number,row"], "rows are not four numbers"),
    ],
)
def test_a_refused_noise_recording_leaves_the_phone_in(tmp_path, rows, needle):
    (tmp_path / "building.json").write_text(json.dumps(BUILDING))
    write_pair(tmp_path, "p", contract.CSV_HEADER, contract_rows(), meta("p"))
    write_noise(tmp_path, "p", rows)
    reading = read_folder(tmp_path)
    assert reading.failures == ()
    (recording,) = reading.recordings
    assert recording.noise is None
    ((stem, reason),) = reading.notes
    assert stem == "p" and reason.startswith("noise recording refused: p.noise.csv")
    assert needle in reason
