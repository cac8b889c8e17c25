"""Engine and sessions for the store, SQLite (embedded default) or PostgreSQL.

SQLite connections get, on every connect:

- ``journal_mode=WAL``: readers do not block the writer;
- ``synchronous=FULL``: a committed transaction survives a power cut, so a
  chunk acknowledged with a 2xx is on disk (with ``NORMAL`` in WAL mode the
  last commits may be lost, RELIABILITY_TESTS C6);
- ``foreign_keys=ON``: SQLite leaves them off unless asked;
- ``busy_timeout=5000``: a writer waits up to 5 s for another writer.

and no prepared-statement cache (:data:`SQLITE_CACHED_STATEMENTS`).

Every engine of :func:`make_engine` carries a :class:`StorageAlarm`
(:func:`storage_alarm`): a statement or commit that fails because the
database's storage is full (SQLite ``SQLITE_FULL``, PostgreSQL ``53100
disk_full``) raises it, with one ERROR log line; the next committed write
through a :func:`make_sessionmaker` session clears it. ``/readyz`` reports
it (RELIABILITY_TESTS C5).

PostgreSQL needs nothing special; URLs are ``postgresql+psycopg://user@host:port/db``
(``?options=-csearch_path%3Dschema`` selects a schema, as the tests do).
"""

from __future__ import annotations

import logging
import sqlite3
import threading
import weakref
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from sqlalchemy import Connection, Engine, create_engine, event, text
from sqlalchemy.engine import ExceptionContext, make_url
from sqlalchemy.orm import Session, sessionmaker

log = logging.getLogger(__name__)

SQLITE_PRAGMAS = (
    "PRAGMA journal_mode=WAL",
    "PRAGMA synchronous=FULL",
    "PRAGMA foreign_keys=ON",
    "PRAGMA busy_timeout=5000",
)

SQLITE_CACHED_STATEMENTS = 0
"""Prepared statements each SQLite connection keeps (the driver's ``cached_statements``,
128 by default): none. A statement keeps the values last bound to it, copied into
SQLite's memory, as long as it stays prepared, and the ingest's multi-row statements
(``INSERT ... VALUES`` of up to 500 chunks, ``IN`` lists of up to 500 keys;
:mod:`service.store.chunks`) have a new SQL text for every row count: the cache
held the payloads (4.4 kB a 1-s chunk) of its last 128 batch sizes, up to 280 MiB a
connection. ``bench.soak`` zenoh 1000 phones: the serve at 450-490 MiB with the cache,
about 240-280 without (tests/service/test_store_memory.py measures it). Preparing anew
costs about 1 ms per 500-row chunk ``INSERT`` (0.1 ms per 500-key ``IN``), some 2.5 us
per stored chunk: a few per cent of the ingest's time per chunk."""

POSTGRES_DISK_FULL = "53100"
"""PostgreSQL's SQLSTATE ``disk_full``."""

_WROTE = "quaketag_wrote"
"""DBAPI connection ``info`` key: its transaction ran an INSERT, UPDATE or DELETE."""
_CONNECTIONS = "quaketag_connections"
"""``Session.info`` key: the ``info`` of the connections of the session's transaction."""


def make_engine(database_url: str, *, echo: bool = False) -> Engine:
    """An engine for ``database_url``; a SQLite file's folder is created when missing."""
    url = make_url(database_url)
    if url.get_backend_name() == "sqlite":
        if url.database and url.database != ":memory:" and not url.database.startswith("file:"):
            Path(url.database).expanduser().parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(
            url,
            echo=echo,
            connect_args={
                "check_same_thread": False,
                "cached_statements": SQLITE_CACHED_STATEMENTS,
            },
        )
        event.listen(engine, "connect", _sqlite_pragmas)
    else:
        engine = create_engine(url, echo=echo, pool_pre_ping=True)
    storage_alarm(engine)
    return engine


def _sqlite_pragmas(dbapi_connection, _record) -> None:
    cursor = dbapi_connection.cursor()
    try:
        for pragma in SQLITE_PRAGMAS:
            cursor.execute(pragma)
    finally:
        cursor.close()


def is_storage_full(error: BaseException | None) -> bool:
    """Whether a driver exception says the database's storage is full.

    SQLite answers ``SQLITE_FULL`` ("database or disk is full") when a write
    to the database or its WAL hits ENOSPC, or the file hits
    ``max_page_count``; PostgreSQL answers SQLSTATE 53100 when it cannot
    extend a file.
    """
    if isinstance(error, sqlite3.Error):
        return (getattr(error, "sqlite_errorcode", 0) & 0xFF) == sqlite3.SQLITE_FULL
    return getattr(error, "sqlstate", None) == POSTGRES_DISK_FULL


@dataclass(frozen=True)
class StorageState:
    """What :class:`StorageAlarm` says: ``full_since`` is None while writes succeed."""

    full_since: datetime | None = None
    failed_writes: int = 0
    detail: str | None = None

    @property
    def full(self) -> bool:
        return self.full_since is not None


class StorageAlarm:
    """Raised while the database's storage is full (every write fails, reads still work).

    Raised by the first statement or commit that fails for lack of space, with
    one ERROR log line for the whole episode (later failures are counted);
    cleared, with an INFO line, by the next transaction that writes and
    commits, i.e. once space was freed and a sender's retry got through.
    Thread-safe.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._state = StorageState()

    @property
    def state(self) -> StorageState:
        return self._state

    def set(self, detail: str) -> None:
        with self._lock:
            first = not self._state.full
            since = self._state.full_since or datetime.now(UTC)
            self._state = StorageState(since, self._state.failed_writes + 1, detail)
        if first:
            log.error(
                "database storage full (%s): writes fail, ingest answers 503, until space is freed",
                detail,
            )

    def clear(self) -> None:
        with self._lock:
            old, self._state = self._state, StorageState()
        if old.full:
            log.info(
                "database storage writable again, after %d failed write(s) since %s",
                old.failed_writes,
                old.full_since.isoformat(),
            )


_ALARMS: weakref.WeakKeyDictionary[Engine, StorageAlarm] = weakref.WeakKeyDictionary()
_ALARMS_LOCK = threading.Lock()
_WRITE_VERBS = ("INSERT", "UPDATE", "DELETE", "REPLACE")


def storage_alarm(engine: Engine) -> StorageAlarm:
    """The engine's :class:`StorageAlarm`, listening to its errors from the first call on
    (:func:`make_engine` makes that call).

    It also marks, in the DBAPI connection's ``info``, a transaction that ran
    a write statement (whatever API sent it: ORM, Core or driver SQL), for
    :func:`make_sessionmaker`'s sessions to clear the alarm when it commits.
    """
    with _ALARMS_LOCK:
        alarm = _ALARMS.get(engine)
        if alarm is None:
            alarm = _ALARMS[engine] = StorageAlarm()

            def on_error(context: ExceptionContext) -> None:
                if is_storage_full(context.original_exception):
                    alarm.set(str(context.original_exception))

            def on_begin(conn: Connection) -> None:
                conn.info.pop(_WROTE, None)

            def on_statement(conn: Connection, _cursor, statement: str, *_args) -> None:
                if statement.lstrip()[:7].upper().startswith(_WRITE_VERBS):
                    conn.info[_WROTE] = True

            event.listen(engine, "handle_error", on_error)
            event.listen(engine, "begin", on_begin)
            event.listen(engine, "after_cursor_execute", on_statement)
    return alarm


def make_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    """Sessions that keep loaded objects usable after commit (the API returns them).

    A committed transaction that wrote clears the engine's :class:`StorageAlarm`.
    """
    sessions = sessionmaker(engine, expire_on_commit=False)
    alarm = storage_alarm(engine)

    def began(session: Session, _transaction, connection: Connection) -> None:
        session.info.setdefault(_CONNECTIONS, []).append(connection.info)

    def committed(session: Session) -> None:
        wrote = [info.pop(_WROTE, False) for info in session.info.pop(_CONNECTIONS, [])]
        if any(wrote):
            alarm.clear()

    def rolled_back(session: Session) -> None:
        session.info.pop(_CONNECTIONS, None)

    event.listen(sessions, "after_begin", began)
    event.listen(sessions, "after_commit", committed)
    event.listen(sessions, "after_rollback", rolled_back)
    return sessions


@contextmanager
def session_scope(sessions: sessionmaker[Session]) -> Iterator[Session]:
    """A session, closed afterwards (rolled back if not committed); the transaction is the
    caller's (:func:`service.store.transactions.unit_of_work`)."""
    session = sessions()
    try:
        yield session
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


def ping(session: Session) -> None:
    """Raise unless the database answers a trivial query."""
    session.execute(text("SELECT 1"))
