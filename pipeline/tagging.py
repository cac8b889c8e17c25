"""ATC-20-style placards from story drift (CONTRACT §4).

The limits are data, not code: a mapping from structure type to the peak
transient interstory drift ratios at which the tag turns yellow and red.
The defaults are the FEMA 356 (ASCE 41) transient drift ratios of Table
C1-3: Immediate Occupancy starts yellow, Life Safety starts red.
"""

from __future__ import annotations

from collections.abc import Mapping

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
