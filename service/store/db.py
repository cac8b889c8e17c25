"""Engine and sessions for the store, SQLite (embedded default) or PostgreSQL.

SQLite connections get, on every connect:

- ``journal_mode=WAL``: readers do not block the writer;
- ``synchronous=FULL``: a committed transaction survives a power cut, so a
  chunk acknowledged with a 2xx is on disk (with ``NORMAL`` in WAL mode the
  last commits may be lost, RELIABILITY_TESTS C6);
- ``foreign_keys=ON``: SQLite leaves them off unless asked;
- ``busy_timeout=5000``: a writer waits up to 5 s for another writer.

PostgreSQL needs nothing special; URLs are ``postgresql+psycopg://user@host:port/db``
(``?options=-csearch_path%3Dschema`` selects a schema, as the tests do).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

SQLITE_PRAGMAS = (
    "PRAGMA journal_mode=WAL",
    "PRAGMA synchronous=FULL",
    "PRAGMA foreign_keys=ON",
    "PRAGMA busy_timeout=5000",
)


def make_engine(database_url: str, *, echo: bool = False) -> Engine:
    """An engine for ``database_url``; a SQLite file's folder is created when missing."""
    url = make_url(database_url)
    if url.get_backend_name() == "sqlite":
        if url.database and url.database != ":memory:" and not url.database.startswith("file:"):
            Path(url.database).expanduser().parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, echo=echo, connect_args={"check_same_thread": False})
        event.listen(engine, "connect", _sqlite_pragmas)
        return engine
    return create_engine(url, echo=echo, pool_pre_ping=True)


def _sqlite_pragmas(dbapi_connection, _record) -> None:
    cursor = dbapi_connection.cursor()
    try:
        for pragma in SQLITE_PRAGMAS:
            cursor.execute(pragma)
    finally:
        cursor.close()


def make_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    """Sessions that keep loaded objects usable after commit (the API returns them)."""
    return sessionmaker(engine, expire_on_commit=False)


@contextmanager
def session_scope(sessions: sessionmaker[Session]) -> Iterator[Session]:
    """A session for one unit of work, closed afterwards (rolled back if not committed)."""
    session = sessions()
    try:
        yield session
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()
