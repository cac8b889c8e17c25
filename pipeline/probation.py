"""Phones on probation can refine an assessment but not change its tag (RELIABILITY_TESTS E4).

Anyone holding an enrollment credential can register phones, and the floor consensus
(:mod:`pipeline.consensus`) only outvotes fakes that are outnumbered by honest floor mates:
a handful of freshly enrolled fakes reporting strong shaking can still force a building's
placard to ``unknown`` (``bench/sybil.py``). So a phone registered shortly before an event
is *on probation* for it (the service decides who is, ``service.workers.assessment``): its
data is used, but it cannot carry a tag on its own.

:func:`assess_with_probation` runs the chain twice when any recording belongs to a phone on
probation: with every phone (``full``), and with the established phones only
(``established``). What is posted:

- the two tags agree: ``full`` (the new phones narrowed the bands, and changed nothing
  the established phones did not already say);
- they differ and ``established`` has a definite tag (green, yellow or red): ``established``,
  with the phones on probation listed as rejected on their floors (their data contradicts
  the phones the service already trusts, which is what a fake does);
- they differ and ``established`` is ``unknown`` (too few established phones to say):
  ``full``'s estimates with the tag ``unknown``, since the only tag the data supports rests
  on phones nobody can vouch for yet. This includes green: a green placard from fakes would
  keep inspectors away from a damaged building.

So phones on probation can move a tag in neither direction, not even to ``unknown``; the
price is a second chain run for events with new phones, and ``unknown`` for a building whose
phones are all new. ``provenance.probation`` records the phones, both tags and the rule
that decided.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping
from dataclasses import replace

from pipeline import chain, io

AssessFn = Callable[[io.FolderReading, dict | None], dict]


def assess_with_probation(
    reading: io.FolderReading,
    config: dict | None,
    on_probation: Mapping[str, str],
    *,
    assess: AssessFn = chain.assess,
) -> dict:
    """The assessment of ``reading`` in which the phones of ``on_probation`` cannot change the tag.

    ``on_probation`` maps a device id to why it is on probation (a sentence for the
    provenance, e.g. "registered 120 s before the event"); ids without a recording in
    ``reading`` are ignored. ``assess`` is the chain (a stand-in in tests).
    """
    new = {
        r.device_id: on_probation[r.device_id]
        for r in reading.recordings
        if r.device_id in on_probation
    }
    full = assess(reading, config)
    if not new:
        return full
    established_reading = replace(
        reading, recordings=tuple(r for r in reading.recordings if r.device_id not in new)
    )
    established = assess(established_reading, config)
    if full["tag"] == established["tag"]:
        posted, rule = full, "the tags agree: the assessment with every phone is posted"
    elif established["tag"] != "unknown":
        posted = _with_rejected(established, reading, new)
        rule = (
            f"the phones on probation would change the tag from {established['tag']} to "
            f"{full['tag']}: the established phones' assessment is posted"
        )
    else:
        posted = copy.deepcopy(full)
        posted["tag"] = "unknown"
        rule = (
            f"the tag {full['tag']} rests on phones on probation (the established phones alone "
            "cannot say): posted unknown"
        )
        posted["provenance"]["tag_reason"] = (
            f"{rule}; with every phone: {full['provenance'].get('tag_reason', '')}"
        )
    posted["provenance"]["probation"] = {
        "devices": [{"device_id": d, "reason": why} for d, why in sorted(new.items())],
        "tag_with_every_phone": full["tag"],
        "tag_of_established_phones": established["tag"],
        "rule": rule,
    }
    return posted


def _with_rejected(result: dict, reading: io.FolderReading, new: Mapping[str, str]) -> dict:
    """``result`` with each phone of ``new`` listed in its floor's ``devices_rejected``."""
    out = copy.deepcopy(result)
    floor_of = {r.device_id: r.metadata.floor for r in reading.recordings}
    by_floor = {f["floor"]: f for f in out["floors"]}
    for device_id, why in sorted(new.items()):
        floor = by_floor.get(floor_of[device_id])
        if floor is not None:
            floor["devices_rejected"].append(
                {
                    "device_id": device_id,
                    "reason": f"on probation ({why}); left out: it would "
                    "change the established phones' tag",
                }
            )
    return out
