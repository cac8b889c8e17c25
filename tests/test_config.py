"""The chain's typed settings (pipeline.config): checked, versioned, migrated."""

import pytest

from pipeline.config import CONFIG_VERSION, OLDEST_REPLAYABLE_VERSION, chain_config


def test_the_effective_config_round_trips():
    cfg = chain_config({"drift": {"band_replicates": 12}, "integrate": {"highpass": 0.2}})
    doc = cfg.as_dict()
    assert doc["version"] == CONFIG_VERSION
    assert (doc["drift"]["band_replicates"], doc["integrate"]["highpass"]) == (12, 0.2)
    assert chain_config(doc) == cfg  # a stored config replays as itself
    assert isinstance(doc["drift"]["restore_error_quantiles"], list)  # JSON-ready


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"drift": {"band_level": 1.5}}, "drift.band_level"),
        ({"drift": {"band_replicates": 2.5}}, "drift.band_replicates"),
        ({"integrate": {"highpass": "fast"}}, "integrate.highpass"),
        ({"pre_event": {"start_s": 5.0, "end_s": 4.0}}, "pre_event.end_s"),
        ({"denoise": {"level": 0}}, "denoise.level"),
        ({"slip": {"method": "crystal-ball"}}, "crystal-ball"),
        ({"drift": {"height_filter": "yes"}}, "drift.height_filter"),
        ({"sync": {"nonsense": 1}}, "for step 'sync'"),
    ],
)
def test_a_bad_value_is_refused_naming_its_step(overrides, match):
    with pytest.raises(ValueError, match=match):
        chain_config(overrides)


def test_an_older_config_is_migrated_to_what_reproduces_its_chain():
    old = chain_config().as_dict()
    old["version"] = 8
    for key in ("method", "modal", "modal_min_explained"):  # v9 added step 4b, v10 the method
        del old["sync"][key]
    cfg = chain_config(old)
    assert cfg.sync.modal is False  # the retiming v8 did not have
    assert cfg.sync.method == "subspace"  # its only step 2
    assert cfg.sync.modal_min_explained == chain_config().sync.modal_min_explained
    v7 = {"version": 7, "drift": {"band_replicates": 20}}
    assert chain_config(v7).drift.restore_error_quantiles == (0.0, 0.0)  # no 5b error in v7


@pytest.mark.parametrize(
    ("version", "match"),
    [
        (OLDEST_REPLAYABLE_VERSION - 1, "cannot be replayed"),
        (CONFIG_VERSION + 1, "newer than this chain"),
        ("9", "whole number"),
    ],
)
def test_a_config_that_cannot_be_replayed_says_why(version, match):
    with pytest.raises(ValueError, match=match):
        chain_config({"version": version})
