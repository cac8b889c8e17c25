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
  (:func:`~service.workers.detector.process_many`, vectorised over devices,
  the results those of one chunk at a time), then one step of every building.
- One job thread runs assessments one after another; the chain itself runs in
  ``chain_executor`` (``None``: in the job thread), so neither the API nor
  ingest waits for it.
- Database writes of the workers: ``open_event`` when a coincidence qualifies,
  ``update_event(end_time, status="closed")`` at its end, ``save_assessment``
  (``assessed``) or ``update_event(status="failed")`` after the chain.

- Restart recovery (:mod:`service.workers.recovery`): :meth:`Workers.recover`,
  which :meth:`Workers.start` runs before the threads start and before
  ingest does, takes up the store's unfinished events and feeds the history
  the detector needs; ``quaketag worker`` does the same per building it
  acquires (:meth:`Workers.resume`: the events and the history in one message).
- The database down: a job's reads and its result transaction are retried
  with exponential backoff (:data:`DB_RETRY_S`) until the database answers or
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
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Executor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from datetime import UTC, datetime
from typing import Any

from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from pipeline.units import NS_PER_S
from protocol.wire import Frame, FrameKind
from service.store import repository
from service.store.db import session_scope
from service.store.models import Device, utc_now
from service.transport.base import DeviceInfo
from service.workers import recovery
from service.workers.assessment import devices_on_probation, load_reading, run_chain
from service.workers.buffer import DetectionBatch
from service.workers.building import AssessmentJob, BuildingWorker, WorkerConfig

log = logging.getLogger(__name__)

QUEUE_SIZE = 10_000
"""Messages (one per stored request or zenoh sample) waiting for the worker thread."""

QUEUE_PUT_TIMEOUT_S = 1.0
"""How long an ingest thread waits on a full queue before the message skips detection."""

DB_RETRY_S = (0.5, 1.0, 2.0, 4.0, 8.0, 15.0, 30.0)
"""Waits between attempts of a job's database work while the database is unreachable; the
last one repeats until it answers (or the service stops)."""

AssessFn = Callable[[Any, dict[str, Any], Mapping[str, str]], dict[str, Any]]
"""``(reading, chain config, devices on probation) -> assessment`` (:func:`run_chain`)."""


def _utc(ns: int) -> datetime:
    return datetime.fromtimestamp(ns / NS_PER_S, tz=UTC)


class Workers:
    """All building workers of one service (module docstring)."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        config: WorkerConfig,
        *,
        chain_executor: Executor | None = None,
        assess_fn: AssessFn = run_chain,
        clock: Callable[[], float] = time.monotonic,
        tick_s: float = 0.25,
    ) -> None:
        self.sessions = sessions
        self.config = config
        self.chain_executor = chain_executor
        self.assess_fn = assess_fn
        self.clock = clock
        self.tick_s = tick_s
        self.buildings: dict[str, BuildingWorker] = {}
        self.counts: Counter[str] = Counter()
        self._queue = Inbox(QUEUE_SIZE)
        self._thread: threading.Thread | None = None
        self._jobs: ThreadPoolExecutor | None = None
        self._stopping = threading.Event()
        self._idle = threading.Condition()
        self._busy = 0

    # ---------------------------------------------------------------- listener

    def on_ingest(self, device: Device, frames: Sequence[Frame]) -> None:
        """The ingest listener: newly stored frames of one device, after commit."""
        if not frames:
            return
        item = ("data", DeviceInfo.of(device), list(frames))
        if not self._queue.put(item, timeout=QUEUE_PUT_TIMEOUT_S):
            self.counts["dropped"] += 1
            log.warning(
                "worker queue full: %d frame(s) of %s skip detection (they are stored)",
                len(frames),
                device.device_id,
            )

    # ---------------------------------------------------------------- running

    def start(self, *, recover: bool = True) -> None:
        """Recover from the store (:meth:`recover`), then start the worker and job threads."""
        self._jobs = ThreadPoolExecutor(max_workers=1, thread_name_prefix="assess")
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
        if self._jobs is not None:
            self._jobs.shutdown(wait=True, cancel_futures=True)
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
                self._restore(plan, self.history_of(session, plan, since))
        if building_ids:
            log.info("recovered the state of %d building(s) from the store", len(building_ids))
        return building_ids

    @staticmethod
    def history_of(
        session: Session, plan: recovery.Plan, since: datetime
    ) -> list[tuple[DeviceInfo, list[Frame]]]:
        """The plan's history (:func:`recovery.history`) as the worker thread takes it."""
        return [
            (DeviceInfo.of(device), frames)
            for device, frames in recovery.history(
                session, plan.building_id, received_since=since, from_ns=plan.history_from_ns
            )
        ]

    def resume(self, plan: recovery.Plan, history: list[tuple[DeviceInfo, list[Frame]]]) -> None:
        """Via the worker thread: a building's stored events and history, in one message."""
        self._queue.put(("resume", plan, history))

    def _restore(self, plan: recovery.Plan, history: list[tuple[DeviceInfo, list[Frame]]]) -> None:
        """The stored events first, then the history, with no step in between: an event is
        not due before its data is back, and the history is never late data to it."""
        self._worker(plan.building_id).resume(plan.events, plan.consumed_until_ns)
        self._handle_burst([("data", info, frames) for info, frames in history if frames])

    def _run(self) -> None:
        next_tick = self.clock()
        while True:
            # paced by the tick, not woken per message: what queued meanwhile is one burst
            # (a thread woken per message takes the GIL from ingest for a few chunks at a
            # time, and steps every building after each)
            self._stopping.wait(max(0.0, next_tick - self.clock()))
            items = self._take_all()
            if items:
                self._handle_burst(items)
            now = self.clock()
            if now >= next_tick or items:
                self._step_all(now)
                next_tick = now + self.tick_s
            if self._stopping.is_set() and self._queue.empty():
                with self._idle:
                    if self._busy == 0:
                        return
                self._idle_wait()

    def _idle_wait(self) -> None:
        with self._idle:
            self._idle.wait(timeout=self.tick_s)

    def _take_all(self) -> list[tuple]:
        """Every message queued now."""
        return self._queue.take_all()

    def drain(self) -> None:
        """Synchronous mode: handle every queued message now."""
        while items := self._take_all():
            self._handle_burst(items)

    def tick(self) -> None:
        """Synchronous mode: handle queued messages, then one step of every building."""
        self.drain()
        self._step_all(self.clock())
        self.drain()  # outcomes of jobs that ran inline

    # ---------------------------------------------------------------- handling

    def _handle_burst(self, items: Sequence[tuple]) -> None:
        """Messages in their order, the data ones' detection batched (module docstring).

        The devices new to the workers get their noise windows in one query, and the
        chunks of consecutive data messages go through the detectors in one
        :class:`~service.workers.buffer.DetectionBatch`, run before any other message.
        """
        batch = DetectionBatch()
        noise = self._noise_of(items)
        for item in items:
            if item[0] == "data":
                try:
                    self._data(item[1], item[2], noise, batch)
                except Exception:
                    log.exception("worker: handling data of %s failed", item[1].device_id)
                continue
            self._run_batch(batch)
            self._handle(item)
        self._run_batch(batch)

    def _run_batch(self, batch: DetectionBatch) -> None:
        try:
            batch.run()
        except Exception:
            log.exception("worker: detection of a batch of chunks failed")

    def _handle(self, item: tuple) -> None:
        """A message other than data (:meth:`_handle_burst` takes those)."""
        kind = item[0]
        try:
            if kind == "resume":
                self._restore(item[1], item[2])
            elif kind == "done":
                _, building_id, event_id, ok = item
                worker = self.buildings.get(building_id)
                if worker is not None:
                    worker.assessment_done(event_id, ok, self.clock())
        except Exception:
            log.exception("worker: handling %s failed", kind)

    def _worker(self, building_id: str) -> BuildingWorker:
        worker = self.buildings.get(building_id)
        if worker is None:
            worker = BuildingWorker(building_id, self.config, _StorePort(self, building_id))
            self.buildings[building_id] = worker
        return worker

    def _data(
        self,
        info: DeviceInfo,
        frames: list[Frame],
        noise: dict[str, repository.NoiseStats],
        batch: DetectionBatch,
    ) -> None:
        worker = self._worker(info.building_id)
        fresh = info.device_id not in worker.devices
        stream = worker.stream(info)
        if frames[0].kind is FrameKind.NOISE:
            worker.add_noise(info, frames[-1])
            self.counts["noise"] += 1
            return
        if fresh and stream.detector.noise_energy is None:
            stats = noise.get(info.device_id)
            if stats is None:
                log.debug("%s: no noise window stored yet; detector warms up", info.device_id)
            else:
                stream.set_noise(stats)
        worker.add_chunks(info, frames, self.clock(), batch)
        self.counts["chunks"] += len(frames)

    def _noise_of(self, items: Sequence[tuple]) -> dict[str, repository.NoiseStats]:
        """The stored noise windows of the chunks' devices the workers do not follow yet.

        The database down: none (logged); those devices' detectors warm up on their data.
        """
        new = set()
        for item in items:
            if item[0] == "data" and item[2][0].kind is FrameKind.CHUNK:
                worker = self.buildings.get(item[1].building_id)
                if worker is None or item[1].device_id not in worker.devices:
                    new.add(item[1].device_id)
        if not new:
            return {}
        try:
            with session_scope(self.sessions) as session:
                return repository.latest_noise_stats(session, new)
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

    # ---------------------------------------------------------------- jobs

    def submit(self, job: AssessmentJob) -> None:
        with self._idle:
            self._busy += 1
        if self._jobs is None:  # synchronous mode
            self._run_job(job)
        else:
            self._jobs.submit(self._run_job, job)

    def with_db_retry(self, work: Callable[[Session], Any], what: str) -> Any:
        """``work(session)`` in a session of its own, again after :data:`DB_RETRY_S` waits
        while the database is unreachable (``OperationalError``); gives up only on stop."""
        attempt = 0
        while True:
            try:
                with session_scope(self.sessions) as session:
                    return work(session)
            except OperationalError as exc:
                wait_s = DB_RETRY_S[min(attempt, len(DB_RETRY_S) - 1)]
                attempt += 1
                self.counts["db_retries"] += 1
                log.warning(
                    "%s: the database is unavailable (%s); attempt %d again in %g s",
                    what,
                    type(exc.orig).__name__ if exc.orig is not None else "OperationalError",
                    attempt + 1,
                    wait_s,
                )
                if self._stopping.wait(wait_s):
                    raise

    def _run_job(self, job: AssessmentJob) -> None:
        ok = False
        what = f"{job.building_id}: event {job.event_id}"
        try:
            reading, on_probation = self.with_db_retry(lambda s: self._chain_input(s, job), what)
            result = self._chain(reading, on_probation)
            _, assessment = self.with_db_retry(
                lambda s: repository.save_assessment(
                    s, job.building_id, result, event_id=job.event_id
                ),
                what,
            )
            ok = True
            self.counts["assessments"] += 1
            log.info(
                "%s: event %s assessed (run %d): tag %s, max peak IDR %s",
                job.building_id,
                job.event_id,
                job.attempt,
                assessment.tag,
                assessment.max_peak_idr,
            )
        except Exception:
            self._job_failed(job)
        finally:
            self._job_done(job, ok)

    def _chain_input(self, session: Session, job: AssessmentJob) -> tuple[Any, dict[str, str]]:
        """The job's stored data as the chain's input, and its devices on probation."""
        return (
            load_reading(session, job.building_id, job.start_ns, job.end_ns),
            devices_on_probation(session, job.building_id, job.start_ns, self.config.probation_s),
        )

    def _before_write(self, session: Session, building_id: str) -> None:
        """What a job's write needs first: nothing here (``OwnedWorkers`` re-checks its lease)."""

    def _job_failed(self, job: AssessmentJob) -> None:
        """Count and log the job's exception (call it in the handler) and mark its event
        ``failed``, best effort."""
        self.counts["failed_assessments"] += 1
        log.exception("%s: assessment of event %s failed", job.building_id, job.event_id)
        try:
            with session_scope(self.sessions) as session:
                self._before_write(session, job.building_id)
                repository.update_event(session, job.event_id, status="failed")
        except Exception:
            log.exception("could not mark event %s failed", job.event_id)

    def _job_done(self, job: AssessmentJob, ok: bool) -> None:
        """Tell the worker thread the job ended, and the pool's waiters that one is idle."""
        self._queue.put(("done", job.building_id, job.event_id, ok))
        with self._idle:
            self._busy -= 1
            self._idle.notify_all()

    def _chain(self, reading, on_probation: Mapping[str, str]) -> dict[str, Any]:
        result = self._run_chain(reading, on_probation)
        self._alert_probation(reading.building.building_id, result)
        return result

    def _run_chain(self, reading, on_probation: Mapping[str, str]) -> dict[str, Any]:
        config = self.config.chain_config
        pool = self.chain_executor
        if pool is not None:
            try:
                return pool.submit(self.assess_fn, reading, config, on_probation).result()
            except BrokenProcessPool:
                # degrade loudly: a crashed pool process must not stop the assessments
                log.error(
                    "the chain's process pool broke; this and later assessments run in the "
                    "workers' job thread"
                )
                self.chain_executor = None
        return self.assess_fn(reading, config, on_probation)

    def _alert_probation(self, building_id: str, result: dict[str, Any]) -> None:
        """Warn (and count ``probation_overruled``) when phones on probation would have
        changed the tag: an enrollment attack (RELIABILITY_TESTS E4/E5), or new phones that
        do not measure their floor; either way someone should look at them."""
        probation = (result.get("provenance") or {}).get("probation")
        if not probation:
            return
        new_tag = probation["tag_with_every_phone"]
        old_tag = probation["tag_of_established_phones"]
        if new_tag == old_tag:
            return
        self.counts["probation_overruled"] += 1
        devices = [d["device_id"] for d in probation["devices"]]
        log.warning(
            "%s: %d phone(s) on probation (%s%s) would change the tag from %s to %s; posted %s. "
            "An enrollment attack, or new phones that do not measure their floor: check them",
            building_id,
            len(devices),
            ", ".join(devices[:5]),
            ", ..." if len(devices) > 5 else "",
            old_tag,
            new_tag,
            result["tag"],
        )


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
        self._items: deque[tuple] = deque()
        self._room = threading.Condition()

    def put(self, item: tuple, timeout: float | None = None) -> bool:
        """Append ``item``, waiting up to ``timeout`` (``None``: as long as it takes) for
        room; False if there was none in time (``item`` was not put)."""
        if len(self._items) >= self.size:
            with self._room:
                if not self._room.wait_for(lambda: len(self._items) < self.size, timeout):
                    return False
        self._items.append(item)
        return True

    def take_all(self) -> list[tuple]:
        """Every message put so far, oldest first; wakes the puts waiting for room."""
        items = [self._items.popleft() for _ in range(len(self._items))]
        if items:
            with self._room:
                self._room.notify_all()
        return items

    def empty(self) -> bool:
        return not self._items


class _StorePort:
    """A building worker's :class:`~service.workers.building.Port` onto the store and jobs."""

    def __init__(self, workers: Workers, building_id: str) -> None:
        self.workers = workers
        self.building_id = building_id

    def open_event(self, building_id: str, start_ns: int) -> int:
        with session_scope(self.workers.sessions) as session:
            return repository.open_event(session, building_id, _utc(start_ns)).id

    def close_event(self, event_id: int, end_ns: int) -> None:
        with session_scope(self.workers.sessions) as session:
            repository.update_event(session, event_id, end_time=_utc(end_ns), status="closed")

    def submit(self, job: AssessmentJob) -> None:
        self.workers.submit(job)
