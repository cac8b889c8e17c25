"""Scale-out workers (``quaketag worker``): the store is the queue, leases say who owns a building.

Design (module ``service.worker`` runs it): the API processes only store
(HTTP ingest, and zenoh ingest when they subscribe); every worker process
polls the store and runs detection and assessment for the buildings it owns.

- :class:`StorePoller`, every ``worker_poll_s``: renews the worker's leases
  (:func:`service.store.leases.renew`), drops the state of any building that
  moved to another worker, reads the keys of chunks received since its cursor
  (minus ``worker_lookback_s``, for transactions that commit after a later
  one; keys already seen are skipped), tries to :func:`~service.store.leases.acquire`
  the buildings they belong to and those whose owner stopped renewing
  (:func:`~service.store.leases.expired`), and feeds the owned buildings'
  chunks to :class:`OwnedWorkers` as ingest would. A building it has just
  acquired (at the worker's start or in a takeover) gets its unfinished
  events back and is fed from its stored history (chunks received in the
  last ``buffer_s``, and those of the unfinished events), so the dead owner's
  state is rebuilt from the store (:mod:`service.workers.recovery`).
  A worker that holds more buildings than the least loaded other live worker
  leaves new buildings to it for a poll (the buildings spread).
- :class:`OwnedWorkers` is :class:`~service.workers.manager.Workers` whose
  store writes are guarded by the lease in the same transaction
  (:class:`~service.workers.jobs.LeaseGuard`, for the job runner's writes and the
  event writes here): a worker that lost a building cannot write its events or
  assessments. An event re-detected
  after a takeover is the stored event of that start (within
  ``coincidence_window_s``), not a new row, and its first assessment is
  written only while the event is not ``assessed`` yet (``UPDATE events SET
  status='assessed' WHERE id=? AND status<>'assessed'`` in the assessment's
  transaction): each event is assessed exactly once whichever worker runs it
  (re-assessments after late data within ``grace_s`` add rows, as in
  ``quaketag serve``).
"""

from __future__ import annotations

import logging
import random
import threading
import time
from collections import defaultdict
from datetime import datetime, timedelta
from pathlib import Path

from sqlalchemy.orm import Session, sessionmaker

from service.store import chunks, devices, events, leases
from service.store.db import session_scope
from service.store.models import utc_now
from service.store.transactions import unit_of_work
from service.workers import recovery
from service.workers.building import AssessmentJob, Port, WorkerConfig
from service.workers.jobs import DB_RETRY_S, LeaseGuard
from service.workers.manager import Workers, utc_of_ns
from service.workers.messages import Drop, Message

log = logging.getLogger(__name__)


class OwnedWorkers(Workers):
    """:class:`Workers` whose writes need the building's lease (module docstring)."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        config: WorkerConfig,
        *,
        owner: str,
        lease_s: float,
        **kwargs,
    ) -> None:
        self.guard = LeaseGuard(owner, lease_s)
        super().__init__(sessions, config, guard=self.guard, **kwargs)

    @property
    def owner(self) -> str:
        return self.guard.owner

    @property
    def lease_s(self) -> float:
        return self.guard.lease_s

    def start(self, *, recover: bool = False) -> None:
        """Start the threads; recovery is per building, when :class:`StorePoller` acquires it."""
        super().start(recover=recover)

    def drop(self, building_id: str) -> None:
        """Forget a building's state (it moved to another worker); via the worker thread."""
        self._queue.put(Drop(building_id))

    def _handle(self, message: Message) -> None:
        if isinstance(message, Drop):
            if self.buildings.pop(message.building_id, None) is not None:
                log.info(
                    "%s: moved to another worker; its state here is dropped", message.building_id
                )
            return
        super()._handle(message)

    def _port(self, building_id: str) -> Port:
        return OwnedPort(self, building_id)


class OwnedPort:
    """A building worker's port whose event writes need the lease; re-detection adopts."""

    def __init__(self, workers: OwnedWorkers, building_id: str) -> None:
        self.workers = workers
        self.building_id = building_id

    def open_event(self, building_id: str, start_ns: int) -> int:
        tolerance = timedelta(seconds=self.workers.config.coincidence_window_s)
        start = utc_of_ns(start_ns)
        with session_scope(self.workers.sessions) as session, unit_of_work(session):
            self.workers.guard.hold(session, building_id)
            existing = events.event_near(session, building_id, start, tolerance)
            if existing is not None:
                log.info(
                    "%s: event %s (%s) picked up from the store",
                    building_id,
                    existing.id,
                    existing.status,
                )
                return existing.id
            return events.open_event(session, building_id, start).id

    def close_event(self, event_id: int, end_ns: int) -> None:
        with session_scope(self.workers.sessions) as session, unit_of_work(session):
            self.workers.guard.hold(session, self.building_id)
            event = events.get_event(session, event_id)
            if event is None:
                session.rollback()  # nothing to write, the lease renewal included
                return
            if event.status in ("assessed", "failed"):  # an earlier owner got further
                return
            events.update_event(session, event_id, end_time=utc_of_ns(end_ns), status="closed")

    def submit(self, job: AssessmentJob) -> None:
        self.workers.jobs.submit(job)


class StorePoller:
    """Feeds :class:`OwnedWorkers` from the store for the buildings it leases (module docstring)."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        workers: OwnedWorkers,
        *,
        poll_s: float,
        lookback_s: float,
        history_s: float,
        heartbeat_file: Path | None = None,
        release_idle_s: float | None = None,
    ) -> None:
        self.sessions = sessions
        self.workers = workers
        self.owner = workers.owner
        self.lease_s = workers.lease_s
        self.poll_s = poll_s
        self.lookback = timedelta(seconds=lookback_s)
        self.history = timedelta(seconds=history_s)
        self.heartbeat_file = heartbeat_file
        self.release_idle_s = release_idle_s if release_idle_s is not None else 2 * self.lease_s
        self.owned: set[str] = set()
        self.wanted: set[str] = set()
        self.seen: dict[tuple[str, int], datetime] = {}
        self.cursor = utc_now() - self.history
        self.last_fed: dict[str, float] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="store-poller", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30.0)
            self._thread = None

    def release_all(self) -> None:
        with session_scope(self.sessions) as session, unit_of_work(session):
            leases.release(session, self.owned, self.owner, utc_now())
        self.owned.clear()

    def _run(self) -> None:
        failures = 0
        while not self._stop.is_set():
            try:
                self.poll_once()
                failures = 0
            except Exception:
                failures += 1
                log.exception("worker %s: poll %d failed; retrying", self.owner, failures)
            # exponential backoff while the database is down, capped at the jobs' longest wait
            wait_s = self.poll_s if not failures else min(DB_RETRY_S[-1], self.poll_s * 2**failures)
            self._stop.wait(wait_s)

    def poll_once(self) -> None:
        now = utc_now()
        with session_scope(self.sessions) as session:
            with unit_of_work(session):
                still = leases.renew(session, self.owner, now, self.lease_s)
            for building_id in self.owned - still:
                log.warning("worker %s: lost building %s", self.owner, building_id)
                self.workers.drop(building_id)
            self.owned = still
            rows = chunks.received_keys(session, self.cursor - self.lookback)
            fresh: dict[str, list[tuple[str, int]]] = defaultdict(list)
            for device_id, seq, received_at, building_id in rows:
                if (device_id, seq) not in self.seen:
                    self.seen[(device_id, seq)] = received_at
                    fresh[building_id].append((device_id, seq))
                if received_at > self.cursor:
                    self.cursor = received_at
            self.wanted |= set(fresh) - self.owned
            self.wanted |= set(leases.expired(session, self.owner, now))
            acquired = self._acquire(session, now)
            for building_id in acquired:
                self._feed_history(session, building_id, now)
            for building_id, keys in fresh.items():
                if building_id in self.owned and building_id not in acquired:
                    self._feed(session, building_id, keys)
            self._release_idle(session, now)
        horizon = self.cursor - self.lookback
        self.seen = {k: t for k, t in self.seen.items() if t >= horizon}
        if self.heartbeat_file is not None:
            self.heartbeat_file.touch()

    def _acquire(self, session: Session, now: datetime) -> set[str]:
        if not self.wanted:
            return set()
        loads = leases.loads(session, now)
        others = [n for owner, n in loads.items() if owner != self.owner]
        acquired: set[str] = set()
        candidates = list(self.wanted)
        random.shuffle(candidates)
        for building_id in candidates:
            mine = len(self.owned)
            if others and mine > min(others):
                break  # the least loaded other worker takes it; if it is dead, its leases expire
            with unit_of_work(session):
                won = leases.acquire(session, building_id, self.owner, now, self.lease_s)
            if won:
                log.info("worker %s: owns building %s", self.owner, building_id)
                self.owned.add(building_id)
                acquired.add(building_id)
            self.wanted.discard(building_id)  # taken by me, or another worker holds it
        return acquired

    def _feed_history(self, session: Session, building_id: str, now: datetime) -> None:
        """A newly acquired building (a start or a takeover): its unfinished events, then its
        stored chunks of the last ``buffer_s`` and of those events (:mod:`.recovery`)."""
        plan = recovery.plan(session, building_id, self.workers.config)
        history = self.workers.history_of(session, plan, now - self.history)
        for data in history:
            for frame in data.frames:
                self.seen.setdefault((frame.device_id, frame.seq), now)
        self.workers.resume(plan, history)
        self.last_fed[building_id] = time.monotonic()

    def _feed(self, session: Session, building_id: str, keys: list[tuple[str, int]]) -> None:
        """The building's new chunks to the workers, device by device in seq order."""
        frames_of = chunks.chunk_frames(session, keys)
        if not frames_of:
            return
        for device in devices.devices_by_id(session, frames_of):
            self.workers.on_ingest(device, frames_of[device.device_id])
            self.last_fed[building_id] = time.monotonic()

    def _release_idle(self, session: Session, now: datetime) -> None:
        """Give back buildings with nothing left to follow (their worker state is gone)."""
        active = set(self.workers.buildings.copy())  # copy(): atomic against the worker thread
        idle_since = time.monotonic() - self.release_idle_s
        done = [
            b
            for b in self.owned
            if b not in active and self.last_fed.get(b, -float("inf")) < idle_since
        ]
        if done:
            with unit_of_work(session):
                leases.release(session, done, self.owner, now)
            for b in done:
                self.owned.discard(b)
                self.last_fed.pop(b, None)
            log.info("worker %s: released %s (nothing left to follow)", self.owner, sorted(done))
