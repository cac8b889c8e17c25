"""One building's worker: device streams, coincidence, the event's life, and when to assess.

Time bases, rule by rule (the phones' stamps are *data time*; the
service's monotonic clock is *wall time*):

=============================  ===========  =============================================
rule                           time base    why
=============================  ===========  =============================================
STA/LTA, trigger on/off        data         the phone's own clock, sample by sample
coincidence window, min        data         triggers compared on the stamps, whatever
duration                                    order or speed they arrive in (a ``--speed
                                            max`` replay arrives far faster than real
                                            time; phone clocks differ by ~1 s only)
event end: ``quiet_end_s``     data         every live device has sent stamps
of quiet                                    ``quiet_end_s`` past the last trigger's end
assessment window              data         ``WorkerConfig.event_window``: ``[start -
                                            pre_event_s, end + post_event_s]``
assess when the window is in   data         every live device has stamps past its end ...
... or the building is idle    wall         ... or no data came for ``idle_timeout_s``:
                                            phones that stop sending still get an end
live device                    wall         sent something in the last ``idle_timeout_s``
longest event ``buffer_s``     data         ended there even if a device never quiets
late data, ``grace_s``         wall         late data has old stamps by definition; it
                                            re-assesses when it arrives within ``grace_s``
                                            of the first assessment
re-assess debounce             wall         a burst of late chunks makes one re-run
device and trigger expiry      data/wall    triggers older than ``buffer_s`` (data);
                                            a device silent for ``buffer_s`` (wall)
=============================  ===========  =============================================

The worker is driven by its owner (:class:`service.workers.manager.Workers`)
from one thread: :meth:`BuildingWorker.add_chunks`, :meth:`add_noise` and
:meth:`step`; what has to reach the database or the chain goes through a
:class:`Port`, so the logic is tested without either.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from pipeline.trigger import StaLta
from pipeline.units import NS_PER_S
from protocol.wire import Frame
from service.settings import Settings
from service.transport.base import DeviceInfo
from service.workers.buffer import DetectionBatch, DeviceStream
from service.workers.coincidence import Interval, coincidences, qualifies

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class WorkerConfig:
    """Detection and event parameters (the first block comes from :class:`Settings`)."""

    sta_s: float = 1.0
    lta_s: float = 10.0
    trigger_ratio: float = 4.0
    detrigger_ratio: float = 1.5
    coincidence_window_s: float = 5.0
    min_floors: int = 2
    min_devices: int = 2
    min_duration_s: float = 1.0
    quiet_end_s: float = 10.0
    grace_s: float = 60.0
    buffer_s: float = 600.0
    probation_s: float = 86_400.0
    pre_event_s: float = 40.0
    """Data before the first trigger handed to the chain (:meth:`event_window`)."""
    post_event_s: float = 40.0
    """Data after the last trigger ends handed to the chain (:meth:`event_window`)."""
    idle_timeout_s: float = 5.0
    """Wall seconds without data after which a device is not live and a building is idle."""
    reorder_s: float = 5.0
    """Reorder buffer span per device (s of its data, and s of wall time)."""
    max_triggers: int = 64
    max_trigger_s: float = 120.0
    reassess_debounce_s: float = 1.0
    chain_config: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_settings(cls, settings: Settings, **overrides: Any) -> WorkerConfig:
        values: dict[str, Any] = {
            name: getattr(settings, name)
            for name in (
                "sta_s",
                "lta_s",
                "trigger_ratio",
                "detrigger_ratio",
                "coincidence_window_s",
                "min_floors",
                "min_devices",
                "min_duration_s",
                "quiet_end_s",
                "grace_s",
                "buffer_s",
                "probation_s",
            )
        }
        values["chain_config"] = settings.chain_config()
        values.update(overrides)
        return cls(**values)

    def ns(self, seconds: float) -> int:
        return round(seconds * NS_PER_S)

    def event_window(self, start_ns: int, end_ns: int) -> tuple[int, int]:
        """The one rule for the data the chain sees for an event: every stored sample
        stamped in ``[start - pre_event_s, end + post_event_s]``, ns, where ``start`` is
        the first trigger and ``end`` the last trigger's end (data time).

        The chain's numbers depend on the whole record it is handed, not only on the
        shaking: it measures each phone's noise from the record's first seconds
        (``pre_event``, 0.5-9.5 s) and cutting even 1 s of quiet off a record's end moves
        a story drift by up to 4 % and a band edge by up to 13 %. So the window must hold
        all of a contract recording of the event (CONTRACT §1: >= 10 s of stillness before
        the shaking and of quiet after it; ``quaketag simulate`` writes 30 s and 20 s),
        for the service and ``quaketag assess`` on the same folder to agree. The trigger
        lags the onset by a few seconds; the detrigger (STA/LTA under
        ``detrigger_ratio``, the LTA still holding the strong motion) comes up to ~4 s
        before the shaking's end in the simulated buildings. 40 s on each side covers
        both with room; the price is a tag 40 s of data after the last trigger's end.
        """
        return start_ns - self.ns(self.pre_event_s), end_ns + self.ns(self.post_event_s)


@dataclass
class EventState:
    """An event of the building as the worker follows it."""

    start_ns: int
    activity_end_ns: int
    devices: set[str]
    event_id: int | None = None
    status: str = "open"  # open -> closed -> assessing -> assessed (or failed)
    close_reason: str | None = None
    window: tuple[int, int] | None = None
    running: bool = False
    dirty: bool = False
    first_assessed_wall_s: float | None = None
    last_late_wall_s: float = -math.inf
    assessments: int = 0


@dataclass(frozen=True)
class StoredEvent:
    """An unfinished event as the store has it (epoch ns): what :meth:`BuildingWorker.resume`
    takes up after a restart (:mod:`service.workers.recovery` reads them)."""

    event_id: int
    start_ns: int
    end_ns: int | None
    status: str


@dataclass(frozen=True)
class AssessmentJob:
    """Assess ``building_id`` on the data of ``[start_ns, end_ns]`` into event ``event_id``."""

    building_id: str
    event_id: int
    start_ns: int
    end_ns: int
    attempt: int


class Port(Protocol):
    """What a building worker needs from the outside (the database and the chain)."""

    def open_event(self, building_id: str, start_ns: int) -> int: ...

    def close_event(self, event_id: int, end_ns: int) -> None: ...

    def submit(self, job: AssessmentJob) -> None: ...


class BuildingWorker:
    """The state of one building (module docstring)."""

    def __init__(self, building_id: str, config: WorkerConfig, port: Port) -> None:
        self.building_id = building_id
        self.config = config
        self.port = port
        self.devices: dict[str, DeviceStream] = {}
        self.event: EventState | None = None
        self.past: list[EventState] = []
        """Closed events awaiting or within the grace of their assessment."""
        self.consumed_until_ns = -(2**62)
        """Triggers that started at or before this belong to an earlier event."""
        self.last_data_wall_s = -math.inf

    # --------------------------------------------------------------- recovery

    def resume(self, events: Sequence[StoredEvent], consumed_until_ns: int) -> None:
        """Take up the store's unfinished events after a restart (:mod:`service.workers.recovery`).

        The ``open`` event is followed again from its stored start (the history
        fed next brings its triggers back); ``closed`` ones wait for their
        assessment with the window of their stored start and end. Events this
        worker follows already are left alone. Call it before the history.
        """
        c = self.config
        followed = {ev.event_id for ev in self.past}
        if self.event is not None:
            followed.add(self.event.event_id)
        self.consumed_until_ns = max(self.consumed_until_ns, consumed_until_ns)
        for stored in events:
            if stored.event_id in followed:
                continue
            if stored.status == "open" and self.event is None:
                self.event = EventState(
                    start_ns=stored.start_ns,
                    activity_end_ns=stored.start_ns,
                    devices=set(),
                    event_id=stored.event_id,
                )
                log.info(
                    "%s: open event %s resumed from the store", self.building_id, stored.event_id
                )
                continue
            end_ns = stored.end_ns if stored.end_ns is not None else stored.start_ns
            if stored.status == "open":  # a second open event: the store's state was odd
                log.warning(
                    "%s: event %s is open beside event %s; resumed as closed at its start",
                    self.building_id,
                    stored.event_id,
                    self.event.event_id if self.event else None,
                )
            self.past.append(
                EventState(
                    start_ns=stored.start_ns,
                    activity_end_ns=end_ns,
                    devices=set(),
                    event_id=stored.event_id,
                    status="closed",
                    close_reason="resumed from the store",
                    window=c.event_window(stored.start_ns, end_ns),
                )
            )
            log.info(
                "%s: closed event %s resumed from the store; it will be assessed",
                self.building_id,
                stored.event_id,
            )

    # ------------------------------------------------------------------ input

    def stream(self, info: DeviceInfo) -> DeviceStream:
        stream = self.devices.get(info.device_id)
        if stream is None or stream.info != info:
            c = self.config
            stream = DeviceStream(
                info=info,
                detector=StaLta(
                    fs_hz=info.nominal_rate_hz,
                    sta_s=c.sta_s,
                    lta_s=c.lta_s,
                    trigger_ratio=c.trigger_ratio,
                    detrigger_ratio=c.detrigger_ratio,
                    max_trigger_s=c.max_trigger_s,
                ),
                reorder_s=c.reorder_s,
                buffer_s=c.buffer_s,
                max_triggers=c.max_triggers,
            )
            self.devices[info.device_id] = stream
        return stream

    def add_noise(self, info: DeviceInfo, frame: Frame) -> None:
        self.stream(info).set_noise(frame)

    def add_chunks(
        self,
        info: DeviceInfo,
        frames: list[Frame],
        now_wall_s: float,
        batch: DetectionBatch | None = None,
    ) -> None:
        """Chunks newly stored for one device (any order); detection in ``batch`` if given
        (:class:`~service.workers.buffer.DetectionBatch`: run it before :meth:`step`)."""
        stream = self.stream(info)
        self.last_data_wall_s = now_wall_s
        for frame in frames:
            stream.add(frame, now_wall_s, batch)  # late or not, the store has it: may re-assess
            self._in_window_after_assessment(frame, now_wall_s)

    def _in_window_after_assessment(self, frame: Frame, now_wall_s: float) -> None:
        """Data of an assessed (or assessing) event's window, within its grace: re-assess."""
        for ev in self.past:
            if ev.window is None or ev.status not in ("assessing", "assessed", "failed"):
                continue
            ws, we = ev.window
            if frame.t_last_ns < ws or frame.t_first_ns > we:
                continue
            first = ev.first_assessed_wall_s
            if first is not None and now_wall_s - first > self.config.grace_s:
                log.info(
                    "%s: chunk %s/%s for event %s arrived after the %.0f s grace; not re-assessed",
                    self.building_id,
                    frame.device_id,
                    frame.seq,
                    ev.event_id,
                    self.config.grace_s,
                )
                continue
            ev.dirty = True
            ev.last_late_wall_s = now_wall_s

    # ------------------------------------------------------------------- step

    def live(self, now_wall_s: float) -> list[DeviceStream]:
        timeout = self.config.idle_timeout_s
        return [
            s
            for s in self.devices.values()
            if s.latest_ns is not None and now_wall_s - s.last_wall_s <= timeout
        ]

    def frontier_ns(self, now_wall_s: float) -> int | None:
        """The data time every live device has reached (``None``: no live device)."""
        live = self.live(now_wall_s)
        return min(s.latest_ns for s in live) if live else None

    def idle(self, now_wall_s: float) -> bool:
        return now_wall_s - self.last_data_wall_s >= self.config.idle_timeout_s

    def step(self, now_wall_s: float) -> None:
        """Flush stale reorder buffers, detect, end, assess, expire (in that order)."""
        for stream in self.devices.values():
            if stream.pending:  # a gap older than reorder_s (all of them when idle) is given up
                stream.flush(None if self.idle(now_wall_s) else now_wall_s)
        if self.event is None:
            self._detect()
        if self.event is not None:
            self._follow(now_wall_s)
        for ev in list(self.past):
            self._assess_if_due(ev, now_wall_s)
        self._expire(now_wall_s)

    def _intervals(self) -> list[Interval]:
        out = []
        for s in self.devices.values():
            if s.latest_ns is None:
                continue
            for trig in s.triggers:
                if trig.on_ns > self.consumed_until_ns:
                    out.append(
                        Interval(
                            s.info.device_id, s.info.floor, trig.on_ns, trig.end_ns(s.latest_ns)
                        )
                    )
        return out

    def _detect(self) -> None:
        c = self.config
        window_ns = c.ns(c.coincidence_window_s)
        for span in coincidences(
            self._intervals(),
            window_ns=window_ns,
            min_devices=c.min_devices,
            min_floors=c.min_floors,
        ):
            if not qualifies(span, window_ns=window_ns, min_duration_ns=c.ns(c.min_duration_s)):
                continue
            ev = EventState(
                start_ns=span.first_on_ns,
                activity_end_ns=span.end_ns - window_ns,
                devices=set(span.devices),
            )
            ev.event_id = self.port.open_event(self.building_id, ev.start_ns)
            log.info(
                "%s: event %s detected at %.3f (devices %s, floors %s)",
                self.building_id,
                ev.event_id,
                ev.start_ns / NS_PER_S,
                sorted(span.devices),
                sorted(span.floors),
            )
            self.event = ev
            return

    def _follow(self, now_wall_s: float) -> None:
        """Extend the open event with every trigger that keeps it going; end it when due."""
        ev = self.event
        assert ev is not None
        c = self.config
        quiet_ns = c.ns(c.quiet_end_s)
        any_on = False
        live = {s.info.device_id for s in self.live(now_wall_s)}
        changed = True
        while changed:  # a trigger that extends the event can bring another one in
            changed = False
            for s in self.devices.values():
                for trig in s.triggers:
                    if trig.on_ns <= self.consumed_until_ns:
                        continue
                    if trig.on_ns > ev.activity_end_ns + quiet_ns:
                        continue
                    end = trig.end_ns(s.latest_ns)
                    if end > ev.activity_end_ns:
                        ev.activity_end_ns = end
                        changed = True
                    ev.devices.add(s.info.device_id)
        for s in self.devices.values():
            if s.triggered and s.info.device_id in live:
                any_on = True
        frontier = self.frontier_ns(now_wall_s)
        reason = None
        if not any_on and frontier is not None and frontier >= ev.activity_end_ns + quiet_ns:
            reason = f"{c.quiet_end_s:g} s quiet"
        elif self.idle(now_wall_s):
            reason = f"no data for {c.idle_timeout_s:g} s (wall clock)"
        elif frontier is not None and frontier - ev.start_ns > c.ns(c.buffer_s):
            reason = f"longer than {c.buffer_s:g} s"
        if reason is None:
            return
        ev.status = "closed"
        ev.close_reason = reason
        ev.window = c.event_window(ev.start_ns, ev.activity_end_ns)
        # every trigger that started by the activity's end is this event's (the loop above
        # pulled in all that started within quiet_end_s of it); later ones may start the next
        self.consumed_until_ns = max(self.consumed_until_ns, ev.activity_end_ns)
        assert ev.event_id is not None
        self.port.close_event(ev.event_id, ev.activity_end_ns)
        log.info(
            "%s: event %s ended at %.3f (%s)",
            self.building_id,
            ev.event_id,
            ev.activity_end_ns / NS_PER_S,
            reason,
        )
        self.past.append(ev)
        self.event = None

    def _assess_if_due(self, ev: EventState, now_wall_s: float) -> None:
        if ev.running or ev.window is None:
            return
        c = self.config
        if ev.status == "closed":
            frontier = self.frontier_ns(now_wall_s)
            if not ((frontier is not None and frontier >= ev.window[1]) or self.idle(now_wall_s)):
                return
        elif ev.status in ("assessed", "failed") and ev.dirty:
            if now_wall_s - ev.last_late_wall_s < c.reassess_debounce_s:
                return
        else:
            return
        ev.status = "assessing"
        ev.running = True
        ev.dirty = False
        ev.assessments += 1
        assert ev.event_id is not None
        self.port.submit(
            AssessmentJob(self.building_id, ev.event_id, ev.window[0], ev.window[1], ev.assessments)
        )

    def assessment_done(self, event_id: int, ok: bool, now_wall_s: float) -> None:
        """The outcome of a submitted job (called by the owner)."""
        for ev in self.past:
            if ev.event_id == event_id:
                ev.running = False
                ev.status = "assessed" if ok else "failed"
                if ev.first_assessed_wall_s is None:
                    ev.first_assessed_wall_s = now_wall_s
                return

    def _expire(self, now_wall_s: float) -> None:
        c = self.config
        self.past = [
            ev
            for ev in self.past
            if ev.running
            or ev.status == "closed"
            or ev.dirty
            or ev.first_assessed_wall_s is None
            or now_wall_s - ev.first_assessed_wall_s <= c.grace_s
        ]
        for device_id, s in list(self.devices.items()):
            s.expire()
            if now_wall_s - s.last_wall_s > c.buffer_s and not s.pending:
                del self.devices[device_id]

    @property
    def finished(self) -> bool:
        """Nothing left to follow: the owner may drop this worker."""
        return not self.devices and self.event is None and not self.past
