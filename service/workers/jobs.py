"""Assessment jobs: the one runner of ``quaketag serve``'s and ``quaketag worker``'s workers.

A job (:class:`~service.workers.building.AssessmentJob`) runs in the runner's job thread
(one job at a time; inline when the runner is not started, as tests drive it):

1. its input, read from the store: the event window's chunks as the chain's reading
   (:func:`~service.workers.assessment.load_reading`) and the devices on probation;
2. the chain, in ``chain_executor`` (a process pool in production; ``None``: in the job
   thread), with a broken pool degrading loudly to the job thread; a warning when the
   phones on probation would have changed the tag;
3. the result transaction (:meth:`JobRunner.write_result`): the assessment row and the
   event ``assessed``, one commit (service/DURABILITY.md §3);
4. :class:`~service.workers.messages.JobDone` to the worker thread.

Steps 1 and 3 are retried while the database is unreachable (:data:`DB_RETRY_S`), so an
outage delays an assessment and never fails it; any other error marks the event
``failed``. What differs between the two commands is the guard of the writes:
``quaketag worker`` passes a :class:`LeaseGuard`, under which every write renews the
building's lease in its transaction (or is rolled back with :class:`LeaseLost`) and an
event's first assessment is written only while the event is not ``assessed`` yet, so that
each event is assessed exactly once whichever worker runs it.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter
from collections.abc import Callable, Mapping
from concurrent.futures import Executor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any

from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from pipeline.io import FolderReading
from service.store import assessments, events, leases
from service.store.db import session_scope
from service.store.models import Assessment, utc_now
from service.store.transactions import unit_of_work
from service.workers.assessment import devices_on_probation, load_reading, run_chain
from service.workers.building import AssessmentJob, WorkerConfig
from service.workers.messages import JobDone

log = logging.getLogger(__name__)

DB_RETRY_S = (0.5, 1.0, 2.0, 4.0, 8.0, 15.0, 30.0)
"""Waits between attempts of a job's database work while the database is unreachable; the
last one repeats until it answers (or the service stops)."""

AssessFn = Callable[[Any, dict[str, Any], Mapping[str, str]], dict[str, Any]]
"""``(reading, chain config, devices on probation) -> assessment`` (:func:`run_chain`)."""


class LeaseLost(RuntimeError):
    """The building is owned by another worker now; the write was rolled back."""


@dataclass(frozen=True)
class LeaseGuard:
    """The writes of ``owner`` (a ``quaketag worker``) need the building's lease."""

    owner: str
    lease_s: float

    def hold(self, session: Session, building_id: str) -> None:
        """Renew and lock the lease in the session's transaction, or raise :class:`LeaseLost`."""
        if not leases.hold_for_write(session, building_id, self.owner, utc_now(), self.lease_s):
            raise LeaseLost(f"building {building_id!r} is no longer owned by {self.owner!r}")


@dataclass(frozen=True)
class ChainInput:
    """A job's stored data as the chain's input, and its devices on probation."""

    reading: FolderReading
    on_probation: dict[str, str]


class JobRunner:
    """Runs assessment jobs (module docstring); thread-safe :meth:`submit`.

    ``done`` gets each job's :class:`JobDone` (in the job thread); ``counts`` and
    ``stopping`` are the owner's (a stop ends the database retries).
    """

    def __init__(
        self,
        sessions: sessionmaker[Session],
        config: WorkerConfig,
        *,
        done: Callable[[JobDone], None],
        counts: Counter[str],
        stopping: threading.Event,
        guard: LeaseGuard | None = None,
        chain_executor: Executor | None = None,
        assess_fn: AssessFn = run_chain,
    ) -> None:
        self.sessions = sessions
        self.config = config
        self.done = done
        self.counts = counts
        self.stopping = stopping
        self.guard = guard
        self.chain_executor = chain_executor
        self.assess_fn = assess_fn
        self._thread: ThreadPoolExecutor | None = None
        self._idle = threading.Condition()
        self._busy = 0

    # ---------------------------------------------------------------- running

    def start(self) -> None:
        """Run the jobs submitted from now on in a job thread (not started: inline)."""
        self._thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="assess")

    def stop(self) -> None:
        """Wait for the running job; the queued ones are cancelled."""
        if self._thread is not None:
            self._thread.shutdown(wait=True, cancel_futures=True)

    @property
    def busy(self) -> bool:
        """Some job is queued or running."""
        with self._idle:
            return self._busy > 0

    def wait_idle(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for every job to end."""
        with self._idle:
            self._idle.wait_for(lambda: self._busy == 0, timeout=timeout_s)

    def submit(self, job: AssessmentJob) -> None:
        with self._idle:
            self._busy += 1
        if self._thread is None:  # synchronous mode
            self.run(job)
        else:
            self._thread.submit(self.run, job)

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
                if self.stopping.wait(wait_s):
                    raise

    # ---------------------------------------------------------------- a job

    def run(self, job: AssessmentJob) -> None:
        """One job, start to end (module docstring); never raises."""
        ok = False
        what = f"{job.building_id}: event {job.event_id}"
        try:
            chain_input = self.with_db_retry(lambda s: self.chain_input(s, job), what)
            if chain_input is None:
                log.info(
                    "%s: event %s was assessed already (by an earlier owner); not re-run",
                    job.building_id,
                    job.event_id,
                )
                self.counts["already_assessed"] += 1
                ok = True
                return
            result = self.chain(chain_input.reading, chain_input.on_probation)
            written = self.with_db_retry(lambda s: self.write_result(s, job, result), what)
            ok = True
            if written is None:
                self.counts["already_assessed"] += 1
                log.info("%s: event %s was assessed meanwhile", job.building_id, job.event_id)
                return
            self.counts["assessments"] += 1
            log.info(
                "%s: event %s assessed%s (run %d): tag %s, max peak IDR %s",
                job.building_id,
                job.event_id,
                "" if self.guard is None else f" by {self.guard.owner}",
                job.attempt,
                written.tag,
                written.max_peak_idr,
            )
        except LeaseLost as exc:
            self.counts["lease_lost"] += 1
            log.warning(
                "%s: assessment of event %s not written: %s", job.building_id, job.event_id, exc
            )
        except Exception:
            self.mark_failed(job)
        finally:
            self.done(JobDone(job.building_id, job.event_id, ok))
            with self._idle:
                self._busy -= 1
                self._idle.notify_all()

    def chain_input(self, session: Session, job: AssessmentJob) -> ChainInput | None:
        """The job's input; ``None`` when, under a lease, its event's first assessment is
        stored already (an earlier owner wrote it)."""
        if self.guard is not None and job.attempt == 1:
            event = events.get_event(session, job.event_id)
            if event is not None and event.status == "assessed":
                return None
        return ChainInput(
            load_reading(session, job.building_id, job.start_ns, job.end_ns),
            devices_on_probation(session, job.building_id, job.start_ns, self.config.probation_s),
        )

    def chain(self, reading: FolderReading, on_probation: Mapping[str, str]) -> dict[str, Any]:
        """The chain's result for the reading, the probation alert raised."""
        result = self._run_chain(reading, on_probation)
        self._alert_probation(reading.building.building_id, result)
        return result

    def write_result(
        self, session: Session, job: AssessmentJob, result: dict[str, Any]
    ) -> Assessment | None:
        """The result transaction, committed: the assessment and its event ``assessed``.

        Under a lease the transaction also renews it (:class:`LeaseLost` when it moved)
        and, for a first run, claims the event; ``None`` (the lease renewal committed, no
        row) when the event was assessed meanwhile.
        """
        with unit_of_work(session):
            if self.guard is not None:
                self.guard.hold(session, job.building_id)
                if job.attempt == 1 and not events.claim_first_assessment(session, job.event_id):
                    return None
            _, assessment = assessments.save_assessment(
                session, job.building_id, result, event_id=job.event_id
            )
            return assessment

    def mark_failed(self, job: AssessmentJob) -> None:
        """Count and log the job's exception (call it in the handler) and mark its event
        ``failed``, best effort."""
        self.counts["failed_assessments"] += 1
        log.exception("%s: assessment of event %s failed", job.building_id, job.event_id)
        try:
            with session_scope(self.sessions) as session, unit_of_work(session):
                if self.guard is not None:
                    self.guard.hold(session, job.building_id)
                events.update_event(session, job.event_id, status="failed")
        except Exception:
            log.exception("could not mark event %s failed", job.event_id)

    def _run_chain(self, reading: FolderReading, on_probation: Mapping[str, str]) -> dict:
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
