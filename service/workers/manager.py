"""The per-building workers of ``quaketag serve``: one queue, one thread, a pool for the chain.

Data flow::

    ingest (HTTP route / zenoh / memory) --commit--> listener on_ingest()
        --queue--> worker thread: BuildingWorker.add_chunks()/add_noise(), step()
        --AssessmentJob--> job thread: load_reading() from the store
        --> chain pool: pipeline.probation.assess_with_probation()  (a process pool in serve)
        --> save_assessment() (event + assessment, one transaction) --queue--> worker thread

- :meth:`Workers.on_ingest` is the ingest listener (``create_app(listeners=...)``):
  it copies the device's fields and puts the frames on a bounded queue
  (:data:`QUEUE_SIZE` messages). When the queue stays full for
  :data:`QUEUE_PUT_TIMEOUT_S` the message is dropped for detection only (the
  data is stored already) and counted in ``dropped``.
- The worker thread is the only one that touches the building states; it
  wakes at least every ``tick_s`` (wall) for the wall-clock rules. It takes
  what is queued as one burst (:meth:`Workers._handle_burst`): the noise
  windows of devices new to it in one query, and the chunks of all the
  burst's devices through their detectors together
  (:func:`~pipeline.trigger.process_many`, vectorised over devices,
  the results those of one chunk at a time), then one step of every building.
- One job thread runs assessments one after another (:class:`~service.workers.jobs.JobRunner`,
  the runner ``quaketag worker`` uses too); the chain itself runs in
  ``chain_executor`` (``None``: in the job thread), so neither the API nor
  ingest waits for it.
- Database writes of the workers, each its own unit of work: ``open_event`` when a
  coincidence qualifies, ``update_event(end_time, status="closed")`` at its end,
  ``save_assessment`` (``assessed``) or ``update_event(status="failed")`` after the chain.

- Restart recovery (:mod:`service.workers.recovery`): :meth:`Workers.recover`,
  which :meth:`Workers.start` runs before the threads start and before
  ingest does, takes up the store's unfinished events and feeds the history
  the detector needs; ``quaketag worker`` does the same per building it
  acquires (:meth:`Workers.resume`: the events and the history in one message).
- The database down: a job's reads and its result transaction are retried
  with exponential backoff (:data:`~service.workers.jobs.DB_RETRY_S`) until the database answers or
  the service stops, so an outage delays an assessment and never fails it;
  a worker-thread write (opening or closing an event) that fails is retried
  at the next step, the building's state being left as before it.

For tests, :meth:`Workers.drain` and :meth:`Workers.tick` drive everything
synchronously in the caller's thread (no thread started, jobs run inline) with
an injected clock.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from concurrent.futures import Executor
from datetime import UTC, datetime

from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from pipeline.units import NS_PER_S
from protocol.wire import Frame, FrameKind
from service.store import events, noise
from service.store.db import session_scope
from service.store.models import Device, utc_now
from service.store.transactions import unit_of_work
from service.transport.base import DeviceInfo
from service.workers import recovery
from service.workers.assessment import run_chain
from service.workers.buffer import DetectionBatch
from service.workers.building import AssessmentJob, BuildingWorker, Port, WorkerConfig
from service.workers.jobs import AssessFn, JobRunner, LeaseGuard
from service.workers.messages import Data, JobDone, Message, Resume

log = logging.getLogger(__name__)

QUEUE_SIZE = 10_000
"""Messages (one per stored request or zenoh sample) waiting for the worker thread."""

QUEUE_PUT_TIMEOUT_S = 1.0
"""How long an ingest thread waits on a full queue before the message skips detection."""


def utc_of_ns(ns: int) -> datetime:
    """UNIX epoch ns as an aware UTC datetime."""
    return datetime.fromtimestamp(ns / NS_PER_S, tz=UTC)


class Workers:
    """All building workers of one service (module docstring).

    ``guard`` (``quaketag worker``'s :class:`~service.workers.jobs.LeaseGuard`) is what the
    job runner's writes need; ``None`` in ``quaketag serve``.
    """

    def __init__(
        self,
        sessions: sessionmaker[Session],
        config: WorkerConfig,
        *,
        chain_executor: Executor | None = None,
        assess_fn: AssessFn = run_chain,
        clock: Callable[[], float] = time.monotonic,
        tick_s: float = 0.25,
        guard: LeaseGuard | None = None,
    ) -> None:
        self.sessions = sessions
        self.config = config
        self.clock = clock
        self.tick_s = tick_s
        self.buildings: dict[str, BuildingWorker] = {}
        self.counts: Counter[str] = Counter()
        self._queue = Inbox(QUEUE_SIZE)
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self.jobs = JobRunner(
            sessions,
            config,
            done=self._queue.put,
            counts=self.counts,
            stopping=self._stopping,
            guard=guard,
            chain_executor=chain_executor,
            assess_fn=assess_fn,
        )

    # ---------------------------------------------------------------- listener

    def on_ingest(self, device: Device, frames: Sequence[Frame]) -> None:
        """The ingest listener: newly stored frames of one device, after commit."""
        if not frames:
            return
        message = Data(DeviceInfo.of(device), tuple(frames))
        if not self._queue.put(message, timeout=QUEUE_PUT_TIMEOUT_S):
            self.counts["dropped"] += 1
            log.warning(
                "worker queue full: %d frame(s) of %s skip detection (they are stored)",
                len(frames),
                device.device_id,
            )

    # ---------------------------------------------------------------- running

    def start(self, *, recover: bool = True) -> None:
        """Recover from the store (:meth:`recover`), then start the worker and job threads."""
        self.jobs.start()
        if recover:
            self.recover()
        self._thread = threading.Thread(target=self._run, name="workers", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 30.0) -> None:
        """Process what is queued, wait up to ``timeout_s`` for running assessments, stop."""
        if self._thread is None:
            return
        self._stopping.set()
        self._thread.join(timeout=timeout_s)
        self.jobs.stop()
        self._thread = None
        open_events = [b.building_id for b in self.buildings.values() if b.event is not None]
        if open_events:
            log.warning(
                "stopped with open events in %s (they stay open in the store and are "
                "resumed at the next start)",
                open_events,
            )

    # ---------------------------------------------------------------- recovery

    def recover(self) -> list[str]:
        """Rebuild the state of every building with unfinished events or recent chunks.

        Runs in the caller's thread before the worker thread starts (``quaketag serve``
        calls it through :meth:`start`, before any ingest); the buildings recovered.
        """
        with session_scope(self.sessions) as session:
            since = recovery.received_since(utc_now(), self.config)
            building_ids = recovery.buildings_to_recover(session, since)
            for building_id in building_ids:
                plan = recovery.plan(session, building_id, self.config)
                self._restore(Resume(plan, self.history_of(session, plan, since)))
        if building_ids:
            log.info("recovered the state of %d building(s) from the store", len(building_ids))
        return building_ids

    @staticmethod
    def history_of(session: Session, plan: recovery.Plan, since: datetime) -> tuple[Data, ...]:
        """The plan's history (:func:`recovery.history`) as the worker thread takes it."""
        return tuple(
            Data(DeviceInfo.of(device), tuple(frames))
            for device, frames in recovery.history(
                session, plan.building_id, received_since=since, from_ns=plan.history_from_ns
            )
        )

    def resume(self, plan: recovery.Plan, history: tuple[Data, ...]) -> None:
        """Via the worker thread: a building's stored events and history, in one message."""
        self._queue.put(Resume(plan, history))

    def _restore(self, message: Resume) -> None:
        """The stored events first, then the history, with no step in between: an event is
        not due before its data is back, and the history is never late data to it."""
        plan = message.plan
        self.building(plan.building_id).resume(plan.events, plan.consumed_until_ns)
        self._handle_burst([data for data in message.history if data.frames])

    def _run(self) -> None:
        next_tick = self.clock()
        while True:
            # paced by the tick, not woken per message: what queued meanwhile is one burst
            # (a thread woken per message takes the GIL from ingest for a few chunks at a
            # time, and steps every building after each)
            self._stopping.wait(max(0.0, next_tick - self.clock()))
            messages = self._queue.take_all()
            if messages:
                self._handle_burst(messages)
            now = self.clock()
            if now >= next_tick or messages:
                self._step_all(now)
                next_tick = now + self.tick_s
            if self._stopping.is_set() and self._queue.empty():
                if not self.jobs.busy:
                    return
                self.jobs.wait_idle(self.tick_s)

    def drain(self) -> None:
        """Synchronous mode: handle every queued message now."""
        while messages := self._queue.take_all():
            self._handle_burst(messages)

    def tick(self) -> None:
        """Synchronous mode: handle queued messages, then one step of every building."""
        self.drain()
        self._step_all(self.clock())
        self.drain()  # outcomes of jobs that ran inline

    # ---------------------------------------------------------------- handling

    def _handle_burst(self, messages: Sequence[Message]) -> None:
        """Messages in their order, the data ones' detection batched (module docstring).

        The devices new to the workers get their noise windows in one query, and the
        chunks of consecutive data messages go through the detectors in one
        :class:`~service.workers.buffer.DetectionBatch`, run before any other message.
        """
        batch = DetectionBatch()
        stats = self._noise_of(messages)
        for message in messages:
            if isinstance(message, Data):
                try:
                    self._data(message, stats, batch)
                except Exception:
                    log.exception("worker: handling data of %s failed", message.info.device_id)
                continue
            self._run_batch(batch)
            self._handle(message)
        self._run_batch(batch)

    def _run_batch(self, batch: DetectionBatch) -> None:
        try:
            batch.run()
        except Exception:
            log.exception("worker: detection of a batch of chunks failed")

    def _handle(self, message: Message) -> None:
        """A message other than data (:meth:`_handle_burst` takes those)."""
        try:
            if isinstance(message, Resume):
                self._restore(message)
            elif isinstance(message, JobDone):
                worker = self.buildings.get(message.building_id)
                if worker is not None:
                    worker.assessment_done(message.event_id, message.ok, self.clock())
        except Exception:
            log.exception("worker: handling %s failed", type(message).__name__)

    def building(self, building_id: str) -> BuildingWorker:
        """The worker of ``building_id``, made on first use."""
        worker = self.buildings.get(building_id)
        if worker is None:
            worker = BuildingWorker(building_id, self.config, self._port(building_id))
            self.buildings[building_id] = worker
        return worker

    def _port(self, building_id: str) -> Port:
        return StorePort(self, building_id)

    def _data(
        self, message: Data, stats: dict[str, noise.NoiseStats], batch: DetectionBatch
    ) -> None:
        info, frames = message.info, message.frames
        worker = self.building(info.building_id)
        fresh = info.device_id not in worker.devices
        stream = worker.stream(info)
        if frames[0].kind is FrameKind.NOISE:
            worker.add_noise(info, frames[-1])
            self.counts["noise"] += 1
            return
        if fresh and stream.detector.noise_energy is None:
            known = stats.get(info.device_id)
            if known is None:
                log.debug("%s: no noise window stored yet; detector warms up", info.device_id)
            else:
                stream.set_noise(known)
        worker.add_chunks(info, frames, self.clock(), batch)
        self.counts["chunks"] += len(frames)

    def _noise_of(self, messages: Sequence[Message]) -> dict[str, noise.NoiseStats]:
        """The stored noise windows of the chunks' devices the workers do not follow yet.

        The database down: none (logged); those devices' detectors warm up on their data.
        """
        new = set()
        for message in messages:
            if isinstance(message, Data) and message.frames[0].kind is FrameKind.CHUNK:
                worker = self.buildings.get(message.info.building_id)
                if worker is None or message.info.device_id not in worker.devices:
                    new.add(message.info.device_id)
        if not new:
            return {}
        try:
            with session_scope(self.sessions) as session:
                return noise.latest_noise_stats(session, new)
        except OperationalError as exc:
            log.warning(
                "the database is unavailable (%s): %d new device(s) start without their "
                "noise windows (their detectors warm up on their own data)",
                type(exc.orig).__name__ if exc.orig is not None else "OperationalError",
                len(new),
            )
            return {}

    def _step_all(self, now: float) -> None:
        for building_id, worker in list(self.buildings.items()):
            try:
                worker.step(now)
            except Exception:
                log.exception("worker: step of %s failed", building_id)
            if worker.finished:
                del self.buildings[building_id]


class Inbox:
    """The worker thread's bounded FIFO: what :class:`queue.Queue` does for it, cheaper.

    The worker thread does not wait on it (it wakes on its tick and takes everything,
    :meth:`take_all`), so a put is a ``deque.append`` (atomic, no lock, no wake-up) while
    there is room: ingest puts one message per device and batch, and a ``Queue``'s lock
    and condition were a tenth of the workers' cost per chunk. Only a put that finds it
    full waits, on a condition that :meth:`take_all` notifies. Concurrent puts may take it
    a few messages past ``size`` (one per putting thread at most).
    """

    def __init__(self, size: int) -> None:
        self.size = size
        self._items: deque[Message] = deque()
        self._room = threading.Condition()

    def put(self, item: Message, timeout: float | None = None) -> bool:
        """Append ``item``, waiting up to ``timeout`` (``None``: as long as it takes) for
        room; False if there was none in time (``item`` was not put)."""
        if len(self._items) >= self.size:
            with self._room:
                if not self._room.wait_for(lambda: len(self._items) < self.size, timeout):
                    return False
        self._items.append(item)
        return True

    def take_all(self) -> list[Message]:
        """Every message put so far, oldest first; wakes the puts waiting for room."""
        items = [self._items.popleft() for _ in range(len(self._items))]
        if items:
            with self._room:
                self._room.notify_all()
        return items

    def empty(self) -> bool:
        return not self._items


class StorePort:
    """A building worker's :class:`~service.workers.building.Port` onto the store and jobs:
    each event write is its own unit of work."""

    def __init__(self, workers: Workers, building_id: str) -> None:
        self.workers = workers
        self.building_id = building_id

    def open_event(self, building_id: str, start_ns: int) -> int:
        with session_scope(self.workers.sessions) as session, unit_of_work(session):
            return events.open_event(session, building_id, utc_of_ns(start_ns)).id

    def close_event(self, event_id: int, end_ns: int) -> None:
        with session_scope(self.workers.sessions) as session, unit_of_work(session):
            events.update_event(session, event_id, end_time=utc_of_ns(end_ns), status="closed")

    def submit(self, job: AssessmentJob) -> None:
        self.workers.jobs.submit(job)
