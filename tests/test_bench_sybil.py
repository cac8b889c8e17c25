"""The pure parts of bench/sybil.py: fake phones are valid contract recordings, and the
service's coincidence rule counts them as the bench says."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench import sybil
from pipeline import contract
from pipeline.io import read_folder
from service.settings import Settings

BUILDING = {
    "building_id": "bs",
    "story_heights_m": [4.0, 4.0, 4.0],
    "structure_type": "steel-moment-frame",
    "first_period_s": 0.6,
}
FACTS = {
    "building": BUILDING,
    "start_s": 1_767_225_600.0,
    "end_s": 1_767_225_640.0,
    "burst_start_s": 1_767_225_615.0,
    "burst_s": 10.0,
    "noise_sigma_m_s2": 0.02,
    "frequency_hz": 1.0 / 0.6,
    "mean_story_m": 4.0,
}


def test_a_fake_phone_is_a_contract_recording_the_reader_accepts(tmp_path):
    (tmp_path / contract.BUILDING_FILE).write_text(json.dumps(BUILDING))
    fakes = sybil.fakes_for(FACTS, [2, 3], 2)
    for time_s, acc, meta in fakes:
        sybil.write_phone(tmp_path, time_s, acc, meta)
    assert (tmp_path / "bs-f2-sybil00.csv").read_text().splitlines()[0] == contract.CSV_HEADER
    reading = read_folder(tmp_path)
    assert reading.failures == ()
    assert sorted(r.device_id for r in reading.recordings) == sorted(
        m["device_id"] for *_, m in fakes
    )
    rec = next(r for r in reading.recordings if r.device_id == "bs-f3-sybil01")
    assert rec.metadata.floor == 3
    np.testing.assert_allclose(np.diff(rec.time_s), 1.0 / sybil.FAKE_FS_HZ, atol=2e-6)
    quiet = rec.time_s < FACTS["burst_start_s"]
    assert np.std(rec.acc_m_s2[quiet, 0]) == pytest.approx(0.02, rel=0.1)
    assert np.mean(rec.acc_m_s2[quiet, 2]) == pytest.approx(9.80665, abs=0.01)
    # floors 2 and 3 above real floor 1: rises 1 and 2, acceleration (2 pi f)^2 x amplitude
    omega2 = (2 * np.pi * FACTS["frequency_hz"]) ** 2
    for floor, rise in ((2, 1), (3, 2)):
        r = next(r for r in reading.recordings if r.metadata.floor == floor)
        expected = omega2 * rise * sybil.RED_IDR * FACTS["mean_story_m"]
        assert np.max(np.abs(r.acc_m_s2[:, 0])) == pytest.approx(expected, rel=0.05)


def test_a_burst_outside_the_record_is_refused():
    with pytest.raises(ValueError, match="not inside the record"):
        sybil.fake_phone(
            device_id="x",
            building_id="bs",
            floor=1,
            start_s=0.0,
            end_s=10.0,
            burst_start_s=5.0,
            burst_s=10.0,
            amplitude_m=0.1,
            frequency_hz=1.0,
            noise_sigma_m_s2=0.01,
            seed=0,
        )


def test_placements():
    assert sybil.fake_floors("top", 4) == [4]
    assert sybil.fake_floors("middle", 4) == [2]
    assert sybil.fake_floors("every", 3) == [1, 2, 3]
    with pytest.raises(ValueError, match="placement"):
        sybil.fake_floors("roof", 4)


def test_the_detector_needs_fakes_on_two_floors():
    settings = Settings(database_url="sqlite://")
    assert sybil.detector_events(sybil.fakes_for(FACTS, [3], 3), settings) == 0
    assert sybil.detector_events(sybil.fakes_for(FACTS, [2, 3], 1), settings) == 1
