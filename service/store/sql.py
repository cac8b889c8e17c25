"""The store's driver-level SQL, shared by its resource modules.

Where a batch is too big for the ORM (the ingest's chunks, a thousand devices' token
lookup) the store sends the driver's own statements: positional parameter markers of the
engine's paramstyle (:func:`placeholder`, :func:`marks`), values pre-converted as the
column's type would (:func:`bind_value`), multi-row ``INSERT`` on SQLite and binary
``COPY`` on PostgreSQL (:func:`insert_rows`). Also the dialect's ``INSERT ... ON
CONFLICT`` (:func:`dialect_insert`) and what a JSON column may hold (:func:`json_safe`).
Nothing here commits: everything runs in the caller's transaction.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from sqlalchemy import BigInteger, DateTime, Integer, LargeBinary, String
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session

from service.store.models import Base

STORED_LOOKUP_BATCH = 500
"""Pairs (or token hashes) per query when a batch looks up what is stored."""


ROWS_PER_INSERT = 500
"""Rows per multi-row ``INSERT`` (8 parameters each: well under SQLite's 32,766)."""


_PLACEHOLDERS = {"qmark": "?", "format": "%s", "pyformat": "%s"}
"""The positional parameter marker of each DBAPI paramstyle the store's drivers use
(sqlite3: ``qmark``; psycopg: ``pyformat``, which takes ``%s`` for positional values)."""


def placeholder(session: Session) -> str:
    """The positional parameter marker of the session's driver."""
    dialect = session.get_bind().dialect
    try:
        return _PLACEHOLDERS[dialect.paramstyle]
    except KeyError:
        raise ValueError(
            f"the {dialect.name} driver's paramstyle {dialect.paramstyle!r} is not one of "
            f"{sorted(_PLACEHOLDERS)}"
        ) from None


def bind_value(session: Session, column, value: Any) -> Any:
    """``value`` as the column's type hands it to the driver (a SQLite ``DATETIME`` is text):
    what SQLAlchemy would send, computed once for a value every row of a batch shares."""
    dialect = session.get_bind().dialect
    process = column.type.dialect_impl(dialect).bind_processor(dialect)
    return value if process is None else process(value)


def marks(mark: str, n: int) -> str:
    """``(?, ?, ?)``: ``n`` parameter markers in parentheses."""
    return f"({', '.join([mark] * n)})"


def insert_rows(session: Session, table: str, columns: Sequence[str], rows: list[tuple]) -> None:
    """``rows`` into ``table`` in the session's transaction.

    On SQLite a multi-row ``INSERT ... VALUES (...), (...)``, :data:`ROWS_PER_INSERT` a
    statement, with the driver's own parameters, not an ``executemany``: SQLite steps (and
    releases the GIL) once per statement instead of once per row, and a thread that gives
    the GIL up a thousand times a batch waits for it as often while the workers run. On
    PostgreSQL (psycopg) a binary ``COPY`` (:func:`copy_rows`). The values must be what
    the driver takes as they are (:func:`bind_value` for the others).
    """
    if not rows:
        return
    if session.get_bind().dialect.driver == "psycopg":
        copy_rows(session, table, columns, rows)
        return
    conn, one = session.connection(), marks(placeholder(session), len(columns))
    for i in range(0, len(rows), ROWS_PER_INSERT):
        part = rows[i : i + ROWS_PER_INSERT]
        sql = f"INSERT INTO {table} ({', '.join(columns)}) VALUES {', '.join([one] * len(part))}"
        conn.exec_driver_sql(sql, tuple(v for row in part for v in row))


_COPY_TYPES = {
    BigInteger: "int8",
    Integer: "int4",
    String: "text",  # varchar(n) shares text's binary form; the column's limit still applies
    LargeBinary: "bytea",
}
"""PostgreSQL's name for each column type a binary ``COPY`` writes (SQLAlchemy type classes)."""


def _copy_type(column) -> str:
    impl = getattr(column.type, "impl", column.type)  # a TypeDecorator's underlying type
    if isinstance(impl, DateTime):
        return "timestamptz" if impl.timezone else "timestamp"
    for kind, name in _COPY_TYPES.items():
        if isinstance(impl, kind):
            return name
    raise ValueError(f"column {column.name} of type {column.type!r} has no binary COPY type here")


def copy_rows(session: Session, table: str, columns: Sequence[str], rows: list[tuple]) -> None:
    """``rows`` into ``table`` with one binary ``COPY ... FROM STDIN`` on the session's
    connection, inside its transaction.

    Measured on this machine's PostgreSQL (1000 rows of a 4 KB payload, one commit): 26-44 ms
    and 3 ms of client CPU, against 54-65 ms and 17-27 ms for the multi-row ``INSERT``. A
    driver error becomes SQLAlchemy's exception (``IntegrityError`` for a key stored
    meanwhile, which :func:`service.store.transactions.commit_chunks` retries;
    ``OperationalError`` for a server that went away, which the callers answer 503), as if
    SQLAlchemy had run it; a lost connection is invalidated so that the pool does not hand
    it out again.
    """
    table_columns = Base.metadata.tables[table].c
    types = [_copy_type(table_columns[name]) for name in columns]
    sql = f"COPY {table} ({', '.join(columns)}) FROM STDIN (FORMAT BINARY)"
    conn = session.connection()
    dialect = conn.dialect
    raw = conn.connection.driver_connection
    try:
        with raw.cursor() as cursor, cursor.copy(sql) as copy:
            copy.set_types(types)
            for row in rows:
                copy.write_row(row)
    except dialect.loaded_dbapi.Error as exc:
        lost = dialect.is_disconnect(exc, raw, None)
        if lost:
            conn.invalidate(exc)
        raise DBAPIError.instance(
            sql,
            None,
            exc,
            dialect.loaded_dbapi.Error,
            connection_invalidated=lost,
            dialect=dialect,
        ) from exc


def json_safe(value: Any) -> Any:
    """Plain JSON: numpy scalars to Python, tuples to lists, non-finite floats to None."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return value if math.isfinite(value) else None
    return value


def dialect_insert(session: Session, model):
    """``INSERT`` into ``model``'s table with the dialect's ``ON CONFLICT`` clauses."""
    dialect = session.get_bind().dialect.name
    if dialect == "postgresql":
        return postgresql.insert(model)
    if dialect == "sqlite":
        return sqlite.insert(model)
    raise ValueError(f"the store supports sqlite and postgresql, not the {dialect!r} dialect")
