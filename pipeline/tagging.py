"""ATC-20-style placards from story drift (CONTRACT §4).

The limits are data, not code: a mapping from structure type to the peak
transient interstory drift ratios at which the tag turns yellow and red.
The defaults are the FEMA 356 (ASCE 41) transient drift ratios of Table
C1-3: Immediate Occupancy starts yellow, Life Safety starts red. The placard
rule on a building's stories and their bands is :func:`placard`.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

TAGS = ("green", "yellow", "red", "unknown")

DEFAULT_DRIFT_LIMITS: dict[str, dict[str, float]] = {
    "steel-moment-frame": {"yellow": 0.007, "red": 0.025},
    "steel-braced-frame": {"yellow": 0.005, "red": 0.015},
    "concrete-moment-frame": {"yellow": 0.010, "red": 0.020},
    "concrete-wall": {"yellow": 0.005, "red": 0.010},
    "wood-frame": {"yellow": 0.010, "red": 0.020},
}


def drift_limits(
    structure_type: str, limits: Mapping[str, Mapping[str, float]] | None = None
) -> Mapping[str, float]:
    """The ``{"yellow": ..., "red": ...}`` limits for a structure type."""
    table = DEFAULT_DRIFT_LIMITS if limits is None else limits
    if structure_type not in table:
        raise ValueError(
            f"no drift limits for structure type {structure_type!r}; known: {sorted(table)}"
        )
    entry = table[structure_type]
    if not 0 < entry["yellow"] < entry["red"]:
        raise ValueError(f"limits for {structure_type!r} must satisfy 0 < yellow < red: {entry}")
    return entry


def tag_for_drift(
    max_peak_idr: float | None,
    structure_type: str,
    limits: Mapping[str, Mapping[str, float]] | None = None,
) -> str:
    """Tag for the largest story peak drift ratio; ``None`` (no estimate) gives ``unknown``."""
    entry = drift_limits(structure_type, limits)
    if max_peak_idr is None:
        return "unknown"
    if max_peak_idr < 0:
        raise ValueError(f"a peak drift ratio is non-negative, got {max_peak_idr}")
    if max_peak_idr >= entry["red"]:
        return "red"
    if max_peak_idr >= entry["yellow"]:
        return "yellow"
    return "green"


def contested_floors(
    outvoted: Iterable[tuple[int, float | None]], *, min_phones: int, fraction: float
) -> dict[int, int]:
    """Floor -> phones its floor mates outvoted on over ``fraction`` of the shaking, for
    floors with at least ``min_phones`` of them; ``outvoted`` holds each phone's (floor,
    outvoted share of the shaking), None for a phone that never reached the consensus
    (those rejected for being outvoted count too)."""
    counts: dict[int, int] = {}
    for floor, share in outvoted:
        if share is not None and share > fraction:
            counts[floor] = counts.get(floor, 0) + 1
    return {f: k for f, k in counts.items() if k >= min_phones}


@dataclass(frozen=True)
class Placard:
    """The posted tag, the largest story peak drift it rests on (None: none known), why."""

    tag: str
    max_peak_idr: float | None
    reason: str


def placard(
    stories: list[dict],
    structure_type: str,
    limits: Mapping[str, Mapping[str, float]] | None = None,
    contested: Mapping[int, int] | None = None,
) -> Placard:
    """The placard from the stories' peaks and 90 % bands, never more definite than the data.

    ``stories`` are CONTRACT §3 entries (``peak_idr`` None when unknown, optional
    ``peak_idr_low`` / ``peak_idr_high``). ``unknown`` when no story could be estimated,
    when some could not and the others' bands do not reach red (a story the data cannot
    see can only make the placard more severe, and red is the most severe), when the
    band spans green to red, or when the story that sets a non-green placard touches a
    *contested* floor (``contested``, :func:`contested_floors`): honest phones on a floor
    agree, so a floor split into camps cannot carry a restrictive placard, and a few
    fake phones can force ``unknown`` but not red (bench/sybil.py). Otherwise the most
    severe tag the band reaches: a green placard is posted only when the whole band is
    green (the point estimate's tag is in the reason). Erring to the more restrictive
    placard is ATC-20's practice.
    """
    known = [s for s in stories if s["peak_idr"] is not None]
    if not known:
        return Placard("unknown", None, "no story could be estimated")
    max_peak = max(s["peak_idr"] for s in known)
    point = tag_for_drift(max_peak, structure_type, limits)
    lows = [s.get("peak_idr_low", s["peak_idr"]) for s in known]
    highs = [s.get("peak_idr_high", s["peak_idr"]) for s in known]
    tag_low = tag_for_drift(max(lows), structure_type, limits)
    tag_high = tag_for_drift(max(highs), structure_type, limits)
    if len(known) < len(stories) and tag_high != "red":
        return Placard(
            "unknown",
            max_peak,
            "some stories could not be estimated and the others' 90 % bands do not reach red",
        )
    rank = {t: i for i, t in enumerate(TAGS)}
    if rank[tag_high] - rank[tag_low] >= 2:
        return Placard("unknown", max_peak, f"the 90 % band spans {tag_low} to {tag_high}")
    for s, high in zip(known, highs, strict=True):
        floors = {s["story"] - 1, s["story"]} & set(contested or {})
        drives = tag_for_drift(high, structure_type, limits) == tag_high
        if tag_high != "green" and floors and drives:
            f = min(floors)
            return Placard(
                "unknown",
                max_peak,
                f"story {s['story']} would make it {tag_high}, but floor {f} is contested: "
                f"{contested[f]} of its phones disagree with the others through much of the "
                "shaking",
            )
    return Placard(
        tag_high,
        max_peak,
        f"max peak drift {max_peak:.4f} ({point}); 90 % band {tag_low}..{tag_high}; "
        f"placard {tag_high}",
    )
