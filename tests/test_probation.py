"""Phones on probation refine an assessment but cannot change its tag (pipeline.probation).

The rule on a stand-in chain whose tag each case sets, then the real chain with fake
phones (bench/sybil.py's red-level first-mode bursts) that outvote a building's real
phones: on probation, they change nothing.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from bench import sybil
from pipeline.chain import assess
from pipeline.io import read_folder
from pipeline.probation import assess_with_probation
from tests.test_chain import build

NEW = "c3-f2-new"


def stand_in(tags: dict[bool, str]):
    """A chain whose tag depends only on whether the new phone is in the reading."""

    def chain(reading, config):
        with_new = any(r.device_id == NEW for r in reading.recordings)
        return {
            "building_id": "c3",
            "tag": tags[with_new],
            "max_peak_idr": 0.01 if with_new else 0.002,
            "stories": [],
            "floors": [{"floor": f, "devices_used": [], "devices_rejected": []} for f in range(4)],
            "provenance": {"tag_reason": "stand-in", "phones": len(reading.recordings)},
        }

    return chain


@pytest.fixture(scope="module")
def reading(tmp_path_factory):
    """A 3-story building's folder, with one phone on floor 2 renamed as the new one."""
    folder, _ = build(tmp_path_factory.mktemp("probation"), pga=1.5)
    real = read_folder(folder)
    new = next(r for r in real.recordings if r.metadata.floor == 2)
    renamed = replace(new, metadata=replace(new.metadata, device_id=NEW))
    return replace(real, recordings=tuple(r if r is not new else renamed for r in real.recordings))


ON_PROBATION = {NEW: "registered 60 s before the event"}


@pytest.mark.parametrize(
    ("with_new", "established", "posted", "phones"),
    [
        ("yellow", "yellow", "yellow", 12),  # agree: every phone's assessment
        ("red", "green", "green", 11),  # disagree: the established phones decide
        ("unknown", "yellow", "yellow", 11),  # the new phone cannot force unknown either
        ("red", "unknown", "unknown", 12),  # the established phones cannot say: unknown
        ("green", "unknown", "unknown", 12),  # ... a green resting on new phones too
    ],
)
def test_the_rule(reading, with_new, established, posted, phones):
    chain = stand_in({True: with_new, False: established})
    result = assess_with_probation(reading, None, ON_PROBATION, assess=chain)
    assert result["tag"] == posted
    assert result["provenance"]["phones"] == phones
    probation = result["provenance"]["probation"]
    assert probation["devices"] == [{"device_id": NEW, "reason": ON_PROBATION[NEW]}]
    assert probation["tag_with_every_phone"] == with_new
    assert probation["tag_of_established_phones"] == established
    rejected = [d["device_id"] for d in result["floors"][2]["devices_rejected"]]
    assert rejected == ([NEW] if phones == 11 else [])
    if posted == "unknown" and with_new != "unknown":
        assert result["provenance"]["tag_reason"].startswith(f"the tag {with_new} rests on")


def test_without_phones_on_probation_the_chain_runs_once(reading):
    calls = []

    def chain(r, config):
        calls.append(r)
        return stand_in({True: "red", False: "green"})(r, config)

    # an id with no recording in the reading is not a phone of this assessment
    result = assess_with_probation(reading, None, {"someone-else": "new"}, assess=chain)
    assert len(calls) == 1 and result["tag"] == "red"
    assert "probation" not in result["provenance"]


def test_fakes_on_probation_cannot_move_the_real_chains_tag(tmp_path):
    """Three fakes on every floor above ground outnumber the three real phones there and
    change the tag; on probation the established phones' tag is posted, fakes rejected."""
    folder, truth = build(tmp_path / "clean", pga=1.5)
    clean = assess(read_folder(folder))
    facts = sybil.scenario_facts(folder)
    fakes = sybil.fakes_for(facts, sybil.fake_floors("every", 3), 3)
    attacked = read_folder(sybil.attacked_folder(folder, fakes, tmp_path / "attacked"))
    fake_ids = {meta["device_id"] for *_, meta in fakes}
    attacked_tag = assess(attacked)["tag"]
    assert attacked_tag != clean["tag"]  # the attack works on the plain chain

    result = assess_with_probation(attacked, None, {d: "enrolled for the attack" for d in fake_ids})
    assert result["tag"] == clean["tag"] == truth["tag"]
    assert result["max_peak_idr"] == clean["max_peak_idr"]
    assert result["provenance"]["probation"]["tag_with_every_phone"] == attacked_tag
    for floor in result["floors"]:
        assert not fake_ids & set(floor["devices_used"])
    rejected = {d["device_id"] for f in result["floors"] for d in f["devices_rejected"]}
    assert rejected == fake_ids
