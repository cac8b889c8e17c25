"""The scenario generator and `quaketag simulate`: contract-valid folders with consistent truth."""

import dataclasses
import json

import numpy as np
import pytest

from cli.main import main
from clients.sim import scenario
from clients.sim.groundmotion import stochastic_ground_motion
from pipeline.contract import validate_folder

BUILDING = {
    "building_id": "t2",
    "story_heights_m": [4.0, 3.5],
    "structure_type": "steel-moment-frame",
    "first_period_s": 0.5,
}


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    motion = stochastic_ground_motion(seed=2, duration_s=8.0, pga_m_s2=3.5)
    phones = [
        scenario.PhoneSpec(floor=0, model="galaxy-s7", surface="bare"),
        scenario.PhoneSpec(floor=1, model="galaxy-s5", surface="shell", furniture="light-table"),
        scenario.PhoneSpec(floor=2, model="nexus-5x", surface="grippy-shell"),
    ]
    result = scenario.simulate_scenario(motion, BUILDING, phones, seed=4)
    out = scenario.write_scenario(result, tmp_path_factory.mktemp("scn"))
    return result, out


def test_folder_is_contract_valid(small):
    _, out = small
    report = validate_folder(out)
    assert report.ok, report.problems
    assert sorted(p.name for p in out.glob("*.json")) == [
        "building.json",
        "t2-f0-p00.json",
        "t2-f1-p01.json",
        "t2-f2-p02.json",
    ]


def test_recordings_hold_the_required_stillness(small):
    result, _ = small
    for phone in result.phones:
        t = phone.recording.time_s
        assert t[-1] - t[0] == pytest.approx(
            scenario.PRE_EVENT_S + 8.0 + scenario.POST_EVENT_S, abs=1.0
        )
        acc = phone.recording.acc_m_s2
        start = t[0]
        pre = (t - start) < 10.0
        post = (t - start) > scenario.PRE_EVENT_S + 8.0 + 10.0
        # lying still: only noise on x, gravity on z
        model = phone.metadata["model"]
        sigma = {"galaxy-s7": 0.101, "galaxy-s5": 0.200, "nexus-5x": 0.299}[model]
        assert np.std(acc[pre, 0]) < 1.3 * sigma
        assert np.std(acc[post, 0]) < 1.3 * sigma
        # gravity on z, within the bias and scale error of seed Eq. 3-11
        assert np.mean(acc[pre, 2]) == pytest.approx(9.80665, abs=0.45)


def test_truth_is_consistent(small):
    result, out = small
    truth = json.loads((out / "truth" / "truth.json").read_text())
    assert [s["story"] for s in truth["stories"]] == [1, 2]
    assert truth["max_peak_idr"] == pytest.approx(max(s["peak_idr"] for s in truth["stories"]))
    assert truth["tag"] in {"green", "yellow", "red"}
    assert truth["floors"][0]["peak_relative_displacement_m"] == 0.0
    by_id = {d["device_id"]: d for d in truth["devices"]}
    for phone in result.phones:
        device = by_id[phone.metadata["device_id"]]
        labels = np.loadtxt(
            out / "truth" / f"{phone.metadata['device_id']}.slip.csv", delimiter=",", skiprows=1
        )
        assert labels.shape[0] == phone.recording.time_s.size  # one label per recorded row
        np.testing.assert_allclose(labels[:, 0], phone.recording.time_s, atol=1e-6)
        assert device["slip_fraction"] == pytest.approx(labels[:, 1].mean())
        assert np.all(labels[:, 2] >= 0)
    # the bare phone slides at 0.36 g, the grippy one does not
    assert by_id["t2-f0-p00"]["slip_fraction"] > 0
    assert by_id["t2-f2-p02"]["slip_fraction"] == 0
    assert by_id["t2-f1-p01"]["table"] is not None


def test_deterministic_for_a_seed():
    motion = stochastic_ground_motion(seed=2, duration_s=6.0, pga_m_s2=2.0)
    phones = [scenario.PhoneSpec(floor=1)]
    a = scenario.simulate_scenario(motion, BUILDING, phones, seed=9)
    b = scenario.simulate_scenario(motion, BUILDING, phones, seed=9)
    c = scenario.simulate_scenario(motion, BUILDING, phones, seed=10)
    np.testing.assert_array_equal(a.phones[0].recording.acc_m_s2, b.phones[0].recording.acc_m_s2)
    assert a.truth == b.truth
    assert a.phones[0].truth["mu_k"] != c.phones[0].truth["mu_k"]


def test_default_mix_and_phone_specs():
    phones = scenario.default_phones(4, 5, skip_floors=(2,))
    assert len(phones) == 4 * 5 and {p.floor for p in phones} == {0, 1, 3, 4}
    assert {p.surface for p in phones} == set(scenario.SURFACES)
    assert {p.model for p in phones} == {"galaxy-s7", "galaxy-s5", "lg-g5", "nexus-6p", "nexus-5x"}
    assert any(p.furniture == "light-table" for p in phones)
    parsed = scenario.parse_phones('[{"floor": 1, "model": "lg-g5", "surface": "bare"}]')
    assert parsed == [scenario.PhoneSpec(floor=1, model="lg-g5", surface="bare")]
    with pytest.raises(ValueError, match="unknown keys"):
        scenario.parse_phones('[{"floor": 1, "colour": "red"}]')
    with pytest.raises(ValueError, match="unknown surface"):
        scenario.PhoneSpec(floor=0, surface="ice")
    with pytest.raises(ValueError, match="position_m"):
        scenario.PhoneSpec(floor=0, position_m=(1.0, "x"))
    with pytest.raises(ValueError, match="mount"):
        scenario.PhoneSpec(floor=0, mount="pocket")
    motion = stochastic_ground_motion(seed=2, duration_s=4.0, pga_m_s2=1.0)
    with pytest.raises(ValueError, match="off the floor plan"):
        scenario.simulate_scenario(motion, BUILDING, [scenario.PhoneSpec(1, position_m=(99, 0))])
    with pytest.raises(ValueError, match="orientation"):
        scenario.simulate_scenario(motion, BUILDING, phones[:1], orientation_mode="tilted")
    other = stochastic_ground_motion(seed=3, duration_s=4.0, pga_m_s2=1.0, fs=50.0)
    with pytest.raises(ValueError, match="different time steps"):
        scenario.simulate_scenario(motion, BUILDING, phones[:1], motion_y=other)


def test_cli_simulate_writes_a_valid_folder(tmp_path, capsys):
    building = tmp_path / "b.json"
    building.write_text(json.dumps(BUILDING))
    out = tmp_path / "out"
    rc = main(
        [
            "simulate",
            "--ground-motion",
            "stochastic:seed=1,pga_g=0.2,duration_s=6",
            "--building",
            str(building),
            "--phones-per-floor",
            "1",
            "--seed",
            "3",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    assert "true tag:" in capsys.readouterr().out
    assert validate_folder(out).ok


def test_cli_reports_bad_input(tmp_path, capsys):
    rc = main(
        [
            "simulate",
            "--ground-motion",
            str(tmp_path / "missing.AT2"),
            "--building",
            str(tmp_path / "b.json"),
            "--out",
            str(tmp_path / "o"),
        ]
    )
    assert rc == 2
    assert "does not exist" in capsys.readouterr().err
    building = tmp_path / "b.json"
    building.write_text(json.dumps({**BUILDING, "story_heights_m": []}))
    rc = main(
        [
            "simulate",
            "--ground-motion",
            "stochastic:seed=1",
            "--building",
            str(building),
            "--out",
            str(tmp_path / "o"),
        ]
    )
    assert rc == 2
    assert "story_heights_m is empty" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------
# Planar scenarios: two components, headings and tilts, an eccentric floor

PLANAR_BUILDING = {**BUILDING, "eccentricity_m": [2.5, -1.0], "axes_azimuth_deg": 20.0}


@pytest.fixture(scope="module")
def planar(tmp_path_factory):
    motion = stochastic_ground_motion(seed=2, duration_s=8.0, pga_m_s2=3.5)
    motion_y = stochastic_ground_motion(seed=5, duration_s=8.0, pga_m_s2=3.0)
    phones = [
        scenario.PhoneSpec(floor=0, model="galaxy-s7", surface="bare"),
        scenario.PhoneSpec(floor=1, model="galaxy-s5", furniture="light-table"),
        scenario.PhoneSpec(floor=2, model="nexus-5x", surface="grippy-shell", mount="upright"),
        scenario.PhoneSpec(floor=2, model="lg-g5", surface="rubber-shell", position_m=(14.0, 14.0)),
    ]
    result = scenario.simulate_scenario(
        motion, PLANAR_BUILDING, phones, seed=4, motion_y=motion_y, orientation_mode="random"
    )
    out = scenario.write_scenario(result, tmp_path_factory.mktemp("planar"))
    return result, out


def test_planar_folder_carries_headings_and_positions(planar):
    result, out = planar
    assert validate_folder(out).ok
    truth = json.loads((out / "truth" / "truth.json").read_text())
    by_id = {d["device_id"]: d for d in truth["devices"]}
    for phone in result.phones:
        meta = json.loads((out / f"{phone.metadata['device_id']}.json").read_text())
        device = by_id[meta["device_id"]]
        assert 0.0 <= meta["heading_deg"] < 360.0
        assert meta["heading_deg"] == device["compass_heading_deg"]
        error = (meta["heading_deg"] - device["pose"]["heading_deg"] + 180.0) % 360.0 - 180.0
        assert error == pytest.approx(device["compass_error_deg"])
        assert len(meta["position_m"]) == 2
        assert 0.0 <= device["pose"]["tilt_deg"] <= 4.0
    assert by_id["t2-f2-p03"]["position_m"] == [14.0, 14.0]
    assert truth["building"]["axes"]["x_azimuth_deg"] == 20.0
    assert truth["building"]["axes"]["y_azimuth_deg"] == 290.0


def test_a_still_phone_reads_gravity_in_its_own_frame(planar):
    result, _ = planar
    for phone in result.phones:
        t = phone.recording.time_s
        pre = np.mean(phone.recording.acc_m_s2[(t - t[0]) < 10.0], axis=0)
        pose = np.array(phone.truth["pose"]["phone_to_building"])
        # R^T (0, 0, g), within the bias and scale error of seed Eq. 3-11
        np.testing.assert_allclose(pre, pose.T @ [0.0, 0.0, 9.80665], atol=0.45)
    upright = result.phones[2].recording.acc_m_s2
    assert np.mean(upright[:500, 1]) > 8.0  # its top points up


def test_planar_truth_has_the_drift_vector_and_its_axes(planar):
    result, _ = planar
    truth = result.truth
    assert truth["ground_motion"]["y"]["name"]
    periods_x, periods_y = (
        truth["building"]["modal_periods_s"],
        truth["building"]["modal_periods_y_s"],
    )
    assert periods_y[0] == pytest.approx(1.15 * periods_x[0], rel=1e-6)
    for story in truth["stories"]:
        x, y = story["peak_idr_axes"]["x"], story["peak_idr_axes"]["y"]
        assert max(x, y) <= story["peak_idr"] <= np.hypot(x, y) + 1e-15
        assert min(x, y) > 0.2 * max(x, y)  # both directions shake
        assert story["residual_idr"] == pytest.approx(
            np.hypot(*story["residual_idr_axes"].values())
        )
        assert story["peak_idr_corners"] > story["peak_idr"]  # the eccentric floor twists
    assert truth["max_peak_idr"] == max(s["peak_idr"] for s in truth["stories"])
    assert all(f["peak_rotation_rad"] > 0.0 for f in truth["floors"][1:])
    assert truth["building"]["plan"]["torsional_periods_s"][0] > 0.0


def test_phones_far_from_the_centre_read_more():
    # theta'' x p adds to the centre's acceleration on one side of the floor and takes from it on
    # the other; over the four corners the cross term cancels and the power grows.
    motion = stochastic_ground_motion(seed=2, duration_s=8.0, pga_m_s2=2.5)
    motion_y = stochastic_ground_motion(seed=5, duration_s=8.0, pga_m_s2=2.0)
    building = {**BUILDING, "eccentricity_m": [6.0, -4.0], "plan_size_m": [30.0, 30.0]}
    spots = [(0.0, 0.0), (14.0, 14.0), (-14.0, 14.0), (14.0, -14.0), (-14.0, -14.0)]
    phones = [scenario.PhoneSpec(floor=2, surface="rubber-shell", position_m=p) for p in spots]
    result = scenario.simulate_scenario(motion, building, phones, seed=4, motion_y=motion_y)

    def power(phone):
        acc = phone.recording.acc_m_s2
        t = phone.recording.time_s - phone.recording.time_s[0]
        during = (t > scenario.PRE_EVENT_S) & (t < scenario.PRE_EVENT_S + 8.0)
        return np.mean(np.sum(acc[during, :2] ** 2, axis=1))

    assert all(p.truth["slip_fraction"] == 0.0 for p in result.phones)
    centre, *corners = (power(p) for p in result.phones)
    assert np.mean(corners) > 1.1 * centre


def test_a_planar_run_along_x_alone_reproduces_the_default_run():
    # Positions make the run planar; aligned, level phones with no y motion must then read and
    # drift exactly as in the 1-D default path.
    motion = stochastic_ground_motion(seed=2, duration_s=6.0, pga_m_s2=3.5)
    phones = [
        scenario.PhoneSpec(floor=0, surface="bare"),
        scenario.PhoneSpec(floor=2, surface="bare", furniture="light-table"),
    ]
    placed = [dataclasses.replace(p, position_m=(3.0, -2.0)) for p in phones]
    one = scenario.simulate_scenario(motion, BUILDING, phones, seed=6)
    two = scenario.simulate_scenario(motion, BUILDING, placed, seed=6)
    assert one.phones[0].truth["slip_fraction"] > 0.0
    for a, b in zip(one.phones, two.phones, strict=True):
        np.testing.assert_allclose(b.recording.acc_m_s2, a.recording.acc_m_s2, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(b.recording.time_s, a.recording.time_s)
        np.testing.assert_array_equal(b.labels, a.labels)
        assert "heading_deg" in b.metadata and "heading_deg" not in a.metadata
    for s1, s2 in zip(one.truth["stories"], two.truth["stories"], strict=True):
        assert s2["peak_idr"] == pytest.approx(s1["peak_idr"], rel=1e-12)
        assert s2["peak_idr_axes"] == {"x": pytest.approx(s1["peak_idr"], rel=1e-12), "y": 0.0}
    assert one.truth["tag"] == two.truth["tag"]


def test_cli_simulates_two_components_at_random_headings(tmp_path, capsys):
    building = tmp_path / "b.json"
    building.write_text(json.dumps(BUILDING))
    out = tmp_path / "out"
    common = ["simulate", "--building", str(building), "--phones-per-floor", "1", "--quiet"]
    rc = main(
        [
            *common,
            "--ground-motion",
            "stochastic:seed=1,pga_g=0.2,duration_s=6",
            "--ground-motion-y",
            "stochastic:seed=2,pga_g=0.2,duration_s=6",
            "--orientation",
            "random",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    assert validate_folder(out).ok
    meta = json.loads((out / "t2-f1-p01.json").read_text())
    assert 0.0 <= meta["heading_deg"] < 360.0 and len(meta["position_m"]) == 2
    truth = json.loads((out / "truth" / "truth.json").read_text())
    assert truth["stories"][0]["peak_idr_axes"]["y"] > 0.0
    rc = main([*common, "--ground-motion", "stochastic:seed=1", "--ground-motion-y",
               str(tmp_path / "missing.AT2"), "--out", str(tmp_path / "o")])  # fmt: skip
    assert rc == 2
    assert "does not exist" in capsys.readouterr().err
