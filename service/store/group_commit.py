"""Group commit of HTTP ingest: the chunks of concurrent requests in one transaction.

Why: each ``POST /v1/ingest/chunks`` used to be a transaction of its own, so one
``fdatasync`` of the WAL per request (SQLite ``synchronous=FULL``; PostgreSQL flushes
its WAL per commit likewise), and with a few senders in parallel the commits, not the
checks, set the pace (issue 7). Here one thread, the committer, takes every request
waiting (whole requests, up to :data:`GROUP_MAX_CHUNKS` chunks together), stores them
with :func:`~service.store.transactions.commit_chunks` (what the zenoh ingest
uses: one transaction for many devices), commits once, tells the ingest listeners, and
only then answers each request (its future) with its own
:class:`~service.store.chunks.IngestReport`. No request waits for others to come:
a group is whatever queued while the previous one committed.

A request's report is the one it would have got alone, committed in the order the
requests were queued: the store classifies a group's frames in that order, so a seq that
two requests of one group carry is ``accepted`` for the first and a ``duplicate`` (same
payload) or ``rejected`` (another payload) for the later one, as if each had been its
own transaction.

The durability rule (service/DURABILITY.md §1) holds: a future is resolved after the
commit that holds its chunks returned, or with the error that kept them from being
committed, never before:

- the database down, locked past ``busy_timeout`` or full (SQLAlchemy's
  ``OperationalError``): every request of the group gets that error, which the app
  answers 503 with ``Retry-After``; nothing of the group is stored (one transaction);
- any other error: the group's requests are committed again one by one, so that a
  request gets the outcome (or the error) it would have had alone.

The requests come checked (frames, token, stamps, rate limit: the route's work); the
committer only stores. Its thread starts with the first request and stops once
:meth:`GroupCommitter.close` has drained the queue (the app's shutdown).
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass

from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from protocol.wire import Frame
from service.store.chunks import IngestReport
from service.store.db import session_scope
from service.store.models import Device
from service.store.transactions import commit_chunks

log = logging.getLogger(__name__)

THREAD_NAME = "ingest-group-commit"
"""The committer thread's name (log lines, stack dumps)."""

GROUP_MAX_CHUNKS = 4096
"""Chunks committed together at most (whole requests; a bigger request is a group alone).
The zenoh ingest's batch bound: a transaction of 4,096 1-s chunks writes 18 MB."""

Notify = Callable[[Device, Sequence[Frame]], None]
"""The app's ``notify_ingest``: told of each request's newly stored chunks after commit."""


@dataclass
class _Pending:
    """A checked request waiting for its commit."""

    device: Device
    frames: Sequence[Frame]
    future: Future[IngestReport]


class GroupCommitter:
    """Commits the chunks of requests queued together in one transaction (module docstring).

    ``sessions`` are the app's (their commits clear the storage alarm); ``notify`` is
    called in the committer's thread after each commit, before the requests are answered
    (the answer then also says the listeners have the chunks). Thread-safe.
    """

    def __init__(
        self,
        sessions: sessionmaker[Session],
        notify: Notify,
        *,
        max_chunks: int = GROUP_MAX_CHUNKS,
    ) -> None:
        if max_chunks < 1:
            raise ValueError(f"max_chunks must be >= 1, got {max_chunks}")
        self.sessions = sessions
        self.notify = notify
        self.max_chunks = max_chunks
        self._queue: deque[_Pending] = deque()
        self._cond = threading.Condition()
        self._thread: threading.Thread | None = None
        self._closing = False

    def submit(self, device: Device, frames: Sequence[Frame]) -> Future[IngestReport]:
        """Queue a request's checked chunks of ``device``; the future is its report, set
        after the commit that holds them (or the error that kept them from commit).

        A future cancelled before the committer takes its request is dropped unstored.
        """
        pending = _Pending(device, list(frames), Future())
        with self._cond:
            self._queue.append(pending)
            if self._thread is None:
                self._closing = False
                self._thread = threading.Thread(target=self._run, name=THREAD_NAME, daemon=True)
                self._thread.start()
            self._cond.notify()
        return pending.future

    def close(self) -> None:
        """Commit what is queued (every future is resolved), then end the thread.

        A later :meth:`submit` starts a thread again (an app may be started twice, as
        tests do).
        """
        with self._cond:
            thread, self._closing = self._thread, True
            self._cond.notify()
        if thread is not None:
            thread.join()

    def _run(self) -> None:
        while (group := self._take()) is not None:
            try:
                self._commit(group)
            except Exception as exc:  # a bug here must not leave a request waiting forever
                log.exception("group commit of %d request(s) failed", len(group))
                for pending in group:
                    if not pending.future.done():
                        pending.future.set_exception(exc)

    def _take(self) -> list[_Pending] | None:
        """The requests waiting, whole, up to :attr:`max_chunks` chunks (at least one request);
        ``None`` when closing with nothing left."""
        with self._cond:
            while not self._queue:
                if self._closing:
                    self._thread = None
                    return None
                self._cond.wait()
            group: list[_Pending] = []
            n_chunks = 0
            while self._queue and (
                not group or n_chunks + len(self._queue[0].frames) <= self.max_chunks
            ):
                pending = self._queue.popleft()
                if pending.future.set_running_or_notify_cancel():
                    group.append(pending)
                    n_chunks += len(pending.frames)
            return group

    def _commit(self, group: list[_Pending]) -> None:
        """Store and commit ``group``, tell the listeners, resolve every future."""
        if not group:  # every request of it was cancelled
            return
        try:
            stored = self._store(group)
        except OperationalError as exc:  # down, locked or full: nothing of the group stored
            for pending in group:
                pending.future.set_exception(exc)
            return
        except Exception as exc:
            if len(group) == 1:
                group[0].future.set_exception(exc)
            else:  # not the database's state: each request gets what it would get alone
                for pending in group:
                    self._commit([pending])
            return
        reports = _split(group, stored)
        for pending, report in zip(group, reports, strict=True):
            if report.accepted_frames:
                try:
                    self.notify(pending.device, report.accepted_frames)
                except Exception:  # stored already: the answer stands
                    log.exception("ingest notify failed on device %s", pending.device.device_id)
        for pending, report in zip(group, reports, strict=True):
            pending.future.set_result(report)

    def _store(self, group: list[_Pending]) -> dict[str, IngestReport]:
        """The group's chunks in one transaction: a report per device."""
        by_device: dict[str, list[Frame]] = {}
        for pending in group:
            by_device.setdefault(pending.device.device_id, []).extend(pending.frames)
        with session_scope(self.sessions) as session:
            return commit_chunks(session, by_device)


def _split(group: list[_Pending], stored: dict[str, IngestReport]) -> list[IngestReport]:
    """Each request's report, cut out of its device's: a device's report lists its frames'
    outcomes in the order given, the requests' frames one request after the other."""
    outcomes = {device_id: iter(r.outcomes) for device_id, r in stored.items()}
    rejected = {device_id: iter(r.rejected) for device_id, r in stored.items()}
    reports = []
    for pending in group:
        device_id = pending.device.device_id
        report = IngestReport(device_id=device_id)
        for frame in pending.frames:
            what = next(outcomes[device_id])
            report.outcomes.append(what)
            if what == "accepted":
                report.accepted.append(frame.seq)
                report.accepted_frames.append(frame)
            elif what == "duplicate":
                report.duplicate.append(frame.seq)
            else:
                report.rejected.append(next(rejected[device_id]))
        reports.append(report)
    return reports
