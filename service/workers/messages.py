"""What the worker thread is told, through its queue (:class:`~service.workers.manager.Inbox`).

One small frozen dataclass per kind of message, so a handler matches on its type:

- :class:`Data`: newly stored frames of one device (the ingest listener, or the history
  fed again after a restart);
- :class:`Resume`: a building's stored events and its history, handled together
  (:mod:`service.workers.recovery`);
- :class:`JobDone`: an assessment job ended (:mod:`service.workers.jobs`);
- :class:`Drop`: a building moved to another ``quaketag worker``; forget its state.
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol.wire import Frame
from service.transport.base import DeviceInfo
from service.workers.recovery import Plan


@dataclass(frozen=True)
class Data:
    """Frames of one device, stored (committed) before this message was sent."""

    info: DeviceInfo
    frames: tuple[Frame, ...]


@dataclass(frozen=True)
class Resume:
    """A building's unfinished events, then its history (restored with no step between)."""

    plan: Plan
    history: tuple[Data, ...]


@dataclass(frozen=True)
class JobDone:
    """The assessment job of ``event_id`` ended; ``ok`` False when it failed."""

    building_id: str
    event_id: int
    ok: bool


@dataclass(frozen=True)
class Drop:
    """``building_id`` is owned by another worker now."""

    building_id: str


Message = Data | Resume | JobDone | Drop
"""Any message of the worker thread's queue."""
