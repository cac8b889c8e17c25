"""The scenario generator and `quaketag simulate`: contract-valid folders with consistent truth."""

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
