"""Restart recovery: a building worker's state rebuilt from the store (``service/DURABILITY.md``).

A worker keeps nothing that the store does not have: the chunks are
committed before the worker hears of them, and every event it detects is a
row of ``events`` from the moment the coincidence qualifies. What it holds in
memory (per device the detector's state, the reorder buffer and the
triggers; per building the event being followed and the closed events
awaiting their assessment) is rebuilt, when ``quaketag serve`` starts or a
``quaketag worker`` acquires a building, in two steps:

1. :func:`plan` reads the building's *unfinished* events (``open`` or
   ``closed``: detected, not yet assessed, not failed) and the end of its
   latest finished one; :meth:`~service.workers.building.BuildingWorker.resume`
   follows the ``open`` event again and puts the ``closed`` ones back in the
   queue of assessments (the window:
   :meth:`~service.workers.building.WorkerConfig.event_window` of the stored start
   and end). Triggers that started before the latest stored end are *consumed*:
   the history fed next cannot detect an event a second time.
2. :func:`history` reads the chunks the detector needs, in seq order per
   device: those received in the last ``buffer_s`` (a coincidence forming when
   the process died) and, from the start of the oldest unfinished event's window,
   the data of that event, however old. They go
   through the same path as ingest (:meth:`Workers.on_ingest`).

An event assessed before the crash is not run again: it is ``assessed`` in the
store and :func:`plan` does not return it; an event whose result transaction
was cut off (the process died before its commit) is still ``closed`` and is
assessed after the restart, once.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy.orm import Session

from pipeline.units import NS_PER_S
from protocol.wire import Frame
from service.store import chunks, devices, events
from service.store.models import Device
from service.workers.building import StoredEvent, WorkerConfig

UNFINISHED = ("open", "closed")
"""Event statuses a restarted worker takes up again (``assessed`` and ``failed`` are final)."""


@dataclass(frozen=True)
class Plan:
    """What :meth:`BuildingWorker.resume` needs, and where the history must start."""

    building_id: str
    events: tuple[StoredEvent, ...]
    consumed_until_ns: int
    """Triggers that started at or before this belong to a stored event."""
    history_from_ns: int | None
    """Data time from which the chunks must be fed again (``None``: no unfinished event)."""


def _ns(value: datetime) -> int:
    return round(value.timestamp() * NS_PER_S)


def plan(session: Session, building_id: str, config: WorkerConfig) -> Plan:
    """The building's unfinished events, oldest first, and the consumed-trigger horizon."""
    rows = events.events_of_building(session, building_id)
    unfinished = [
        StoredEvent(
            e.id, _ns(e.start_time), None if e.end_time is None else _ns(e.end_time), e.status
        )
        for e in rows
        if e.status in UNFINISHED
    ]
    ends = [_ns(e.end_time) for e in rows if e.end_time is not None]
    consumed = max(ends, default=-(2**62))
    for ev in unfinished:
        if ev.status == "open":  # its own triggers must stay free to extend it
            consumed = min(consumed, ev.start_ns - 1)
    history_from = None
    if unfinished:
        first = min(ev.start_ns for ev in unfinished)
        history_from = config.event_window(first, first)[0]
    return Plan(building_id, tuple(unfinished), consumed, history_from)


def buildings_to_recover(session: Session, received_since: datetime) -> list[str]:
    """Buildings with an unfinished event or with chunks received since ``received_since``."""
    with_events = events.buildings_with_status(session, UNFINISHED)
    with_data = chunks.buildings_received_since(session, received_since)
    return sorted(set(with_events) | set(with_data))


def history(
    session: Session, building_id: str, *, received_since: datetime, from_ns: int | None
) -> list[tuple[Device, list[Frame]]]:
    """Per device of the building, its chunks to feed again (module docstring), in seq order:
    the keys from one query over the building's devices, the frames through
    :func:`~service.store.chunks.chunk_frames` (no ORM object per chunk)."""
    building_devices = devices.devices_of_building(session, building_id)
    keys = chunks.history_keys(
        session,
        [d.device_id for d in building_devices],
        received_since=received_since,
        from_ns=from_ns,
    )
    frames_of = chunks.chunk_frames(session, keys) if keys else {}
    return [(d, frames_of[d.device_id]) for d in building_devices if d.device_id in frames_of]


def received_since(now: datetime, config: WorkerConfig) -> datetime:
    """The receive-time horizon of the history: ``buffer_s`` before ``now``."""
    return now - timedelta(seconds=config.buffer_s)
