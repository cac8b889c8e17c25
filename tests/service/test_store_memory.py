"""SQLite's own memory stays bounded under the ingest's statements (issue 7, the soak's RSS).

The ingest stores a batch with multi-row ``INSERT ... VALUES`` statements whose SQL text
depends on the row count (:func:`service.store.sql.insert_rows`). The driver's
default statement cache (128 statements a connection) kept every such statement prepared,
with the blobs last bound to it copied into SQLite's memory: 128 batches of payloads. The
measure is SQLite's ``sqlite3_memory_used()`` (memory SQLite allocated and has not freed),
read through ctypes from the library the ``sqlite3`` module is linked to; it does not see
Python's allocations, and ``tracemalloc`` does not see SQLite's.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sqlite3
from pathlib import Path

from service.store.db import make_engine

PAYLOAD = os.urandom(4400)
"""About one 1-s chunk at 200 Hz (200 stamps + 200 x 3 float32 + header)."""

ROW_COUNTS = range(1, 151)
"""Distinct statements, one per batch size: 150 x 75 rows x 4.4 kB = 50 MB bound in all."""

BOUND_BYTES = 8 * 2**20
"""What SQLite may still hold after the statements: its page cache (2 MiB a connection by
default) and the schema, not the payloads."""


def _sqlite_library() -> ctypes.CDLL:
    """The SQLite library this process's ``sqlite3`` module uses (its mapped file on Linux)."""
    path = None
    maps = Path("/proc/self/maps")
    if maps.exists():
        for line in maps.read_text().splitlines():
            if "libsqlite3" in line:
                path = line.split()[-1]
                break
    lib = ctypes.CDLL(path or ctypes.util.find_library("sqlite3"))
    lib.sqlite3_memory_used.restype = ctypes.c_int64
    lib.sqlite3_libversion.restype = ctypes.c_char_p
    version = lib.sqlite3_libversion().decode()
    assert version == sqlite3.sqlite_version, (
        f"measured SQLite {version} is not the sqlite3 module's {sqlite3.sqlite_version}"
    )
    return lib


def _insert_batches(execute) -> None:
    """One multi-row insert per row count, each binding ``PAYLOAD`` per row."""
    for rows in ROW_COUNTS:
        marks = ", ".join(["(?, ?)"] * rows)
        params = tuple(v for i in range(rows) for v in (f"{rows}-{i}", PAYLOAD))
        execute(f"INSERT INTO c (k, p) VALUES {marks}", params)


def test_distinct_insert_statements_do_not_pin_their_blobs(tmp_path):
    lib = _sqlite_library()
    engine = make_engine(f"sqlite:///{tmp_path}/store.db")
    try:
        with engine.begin() as conn:
            conn.exec_driver_sql("CREATE TABLE c (k TEXT PRIMARY KEY, p BLOB)")
        before = lib.sqlite3_memory_used()
        with engine.begin() as conn:
            _insert_batches(conn.exec_driver_sql)
        held = lib.sqlite3_memory_used() - before  # the connection is back in the pool, open
        with engine.connect() as conn:
            stored = conn.exec_driver_sql("SELECT count(*) FROM c").scalar_one()
    finally:
        engine.dispose()
    assert stored == sum(ROW_COUNTS)
    assert held < BOUND_BYTES, f"SQLite holds {held / 2**20:.1f} MiB after the inserts"


def test_the_measure_sees_the_default_statement_cache_pin_blobs(tmp_path):
    """The contrast: the driver's default cache keeps the last 128 statements' blobs."""
    lib = _sqlite_library()
    con = sqlite3.connect(tmp_path / "plain.db")
    try:
        con.execute("CREATE TABLE c (k TEXT PRIMARY KEY, p BLOB)")
        before = lib.sqlite3_memory_used()
        _insert_batches(con.execute)
        con.commit()
        held = lib.sqlite3_memory_used() - before
    finally:
        con.close()
    cached = ROW_COUNTS[-128:]  # the statements still in the default cache
    assert held > 0.9 * len(PAYLOAD) * sum(cached), f"only {held / 2**20:.1f} MiB held"
