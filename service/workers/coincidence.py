"""Building-level coincidence of device triggers (a network trigger, as seismic networks run).

A device counts as triggered at time ``t`` when one of its triggers was on
at some moment of ``[t - window, t]``: each trigger ``[on, off]`` is extended
to ``[on, off + window]`` (ObsPy's ``coincidence_trigger`` calls this the
trigger-off extension). The building is *coincident* at ``t`` when at least
``min_devices`` devices on at least ``min_floors`` different floors count as
triggered. A coincident span ``[c0, c1]`` becomes an event when it lasts
``min_duration`` beyond the extension, ``c1 - window - c0 >= min_duration``:
two phones that each see a door slam for 0.3 s do not make an earthquake.

Everything is in one time base, the phones' stamps (int64 ns); a trigger
still on ends, for this purpose, at its device's newest stamp.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass


@dataclass(frozen=True)
class Interval:
    """A device trigger for the coincidence: ``[on_ns, off_ns]`` on ``floor``."""

    device_id: str
    floor: int
    on_ns: int
    off_ns: int


@dataclass(frozen=True)
class Coincidence:
    """A coincident span ``[start_ns, end_ns]`` (extension included) and its devices."""

    start_ns: int
    end_ns: int
    devices: frozenset[str]
    floors: frozenset[int]
    first_on_ns: int
    """The earliest trigger-on among the span's devices (the event's start)."""


def coincidences(
    intervals: Iterable[Interval],
    *,
    window_ns: int,
    min_devices: int,
    min_floors: int,
) -> list[Coincidence]:
    """Every coincident span of ``intervals`` in time order (module docstring)."""
    if window_ns < 0 or min_devices < 1 or min_floors < 1:
        raise ValueError(
            f"need window_ns >= 0, min_devices >= 1, min_floors >= 1; got {window_ns}, "
            f"{min_devices}, {min_floors}"
        )
    items = list(intervals)
    floor_of = {iv.device_id: iv.floor for iv in items}
    changes: dict[int, list[tuple[str, int]]] = defaultdict(list)
    for iv in items:
        if iv.off_ns < iv.on_ns:
            raise ValueError(f"trigger of {iv.device_id} ends ({iv.off_ns}) before it starts")
        changes[iv.on_ns].append((iv.device_id, +1))
        changes[iv.off_ns + window_ns].append((iv.device_id, -1))
    active: dict[str, int] = defaultdict(int)
    spans: list[Coincidence] = []
    span_start: int | None = None
    members: set[str] = set()
    by_device: dict[str, list[Interval]] = defaultdict(list)
    for iv in items:
        by_device[iv.device_id].append(iv)
    for at in sorted(changes):
        # ends first at a shared instant: [a, b] and [b, c] touch, they do not overlap
        for device_id, step in sorted(changes[at], key=lambda c: c[1]):
            active[device_id] += step
            if active[device_id] == 0:
                del active[device_id]
        on_devices = set(active)
        floors = {floor_of[d] for d in on_devices}
        holds = len(on_devices) >= min_devices and len(floors) >= min_floors
        if holds:
            if span_start is None:
                span_start, members = at, set()
            members |= on_devices
        elif span_start is not None:
            spans.append(_span(span_start, at, members, floor_of, by_device, window_ns))
            span_start = None
    return spans


def _span(start, end, members, floor_of, by_device, window_ns) -> Coincidence:
    # the earliest trigger-on among the members' triggers that reach into the span
    earliest = min(
        iv.on_ns
        for d in members
        for iv in by_device[d]
        if iv.on_ns <= end and iv.off_ns + window_ns >= start
    )
    return Coincidence(
        start_ns=start,
        end_ns=end,
        devices=frozenset(members),
        floors=frozenset(floor_of[d] for d in members),
        first_on_ns=earliest,
    )


def qualifies(span: Coincidence, *, window_ns: int, min_duration_ns: int) -> bool:
    """Whether a span lasts ``min_duration`` beyond the trigger-off extension."""
    return span.end_ns - window_ns - span.start_ns >= min_duration_ns
