"""Storage faults of service/DURABILITY.md (RELIABILITY_TESTS C5, C6), on SQLite.

- C5, disk full: the store's SQLite file is capped with ``PRAGMA
  max_page_count`` on every connection the pool hands out (test code), so
  SQLite itself answers ``SQLITE_FULL`` "database or disk is full", the error
  a full disk gives. HTTP ingest answers 503 with a JSON ``detail`` for every
  chunk not committed, zenoh ingest (:class:`~service.transport.Ingestor`)
  refuses them ``unavailable``; the store passes ``PRAGMA integrity_check``
  and holds exactly the acknowledged chunks; the alarm is one ERROR line and
  ``/readyz`` reporting ``storage: full``; once the cap is lifted the resends
  are stored and the alarm clears.
- C6, power cut: every connection runs ``journal_mode=wal`` and
  ``synchronous=FULL`` (2), pooled, overflow and reconnected ones included.
  Then a writer process posting chunks over HTTP (the service's app and
  pragmas; it prints a seq once its 200 came back) runs under ``strace``,
  (a test system package: Makefile), which records every ``pwrite64``,
  ``ftruncate`` and ``fdatasync``/``fsync`` with the bytes written, and is
  SIGKILLed mid-stream. From that record the
  test rebuilds, after every sync, the files as a power cut would leave them
  if the OS page cache were lost (only synced bytes; a file created during
  the run only once its folder was synced) and opens each with SQLite: with
  FULL every image holds every chunk acknowledged before it; with NORMAL (the
  contrast, set by the writer script only) the last acknowledged chunks are
  missing after the cut.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import select
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import psycopg
import pytest
from sqlalchemy import event, text

from protocol import wire
from protocol.keys import device_key
from service import migrations
from service.api.app import create_app
from service.settings import Settings
from service.store.db import is_storage_full, make_engine, make_sessionmaker, storage_alarm
from service.transport import Ingestor
from tests.service.helpers import ADMIN_KEY, REPO, TestClient, bearer, make_frame, register

DEVICE = "b17-f1-p01"
FRAMES = {"Content-Type": wire.MEDIA_TYPE}


def post(client, token: str, frames: list[wire.Frame]):
    return client.post(
        "/v1/ingest/chunks", content=wire.encode_frames(frames), headers={**bearer(token), **FRAMES}
    )


def stored_rows(path: Path) -> dict[int, str]:
    """seq -> payload_sha256 of DEVICE's chunks, read with a plain sqlite3 connection."""
    with sqlite3.connect(path) as conn:
        rows = conn.execute(
            "SELECT seq, payload, payload_sha256 FROM chunks WHERE device_id = ?", (DEVICE,)
        ).fetchall()
    # a row whose payload is not the one its digest names would be half-written
    assert all(hashlib.sha256(payload).hexdigest() == digest for _, payload, digest in rows)
    return {seq: digest for seq, _, digest in rows}


def integrity(path: Path) -> str:
    with sqlite3.connect(path) as conn:
        return conn.execute("PRAGMA integrity_check").fetchone()[0]


# --------------------------------------------------------------------------- C5


class PageCap:
    """``PRAGMA max_page_count`` set on every checkout of ``engine``'s pool (test code).

    :meth:`fill` leaves the file a few pages of room (its free pages count: a migration
    that rebuilds a table leaves some), :meth:`free` restores SQLite's default; the pool's
    next checkout applies either.
    """

    def __init__(self, engine) -> None:
        self.engine = engine
        with engine.connect() as conn:
            self.default = self.max_pages = conn.exec_driver_sql(
                "PRAGMA max_page_count"
            ).scalar_one()
        event.listen(engine.pool, "checkout", self._apply)

    def _apply(self, dbapi_connection, _record, _proxy) -> None:
        dbapi_connection.execute(f"PRAGMA max_page_count={self.max_pages}")

    def fill(self, spare_pages: int) -> None:
        with self.engine.connect() as conn:
            pages = conn.exec_driver_sql("PRAGMA page_count").scalar_one()
            free = conn.exec_driver_sql("PRAGMA freelist_count").scalar_one()
        assert free <= spare_pages, f"{free} free pages already give more room than asked"
        self.max_pages = pages + spare_pages - free

    def free(self) -> None:
        self.max_pages = self.default


@dataclass
class FullStore:
    path: Path
    engine: object
    settings: Settings
    cap: PageCap


@pytest.fixture
def full_store(tmp_path) -> Iterator[FullStore]:
    path = tmp_path / "quaketag.db"
    engine = make_engine(f"sqlite:///{path}")
    migrations.upgrade(engine)
    settings = Settings(data_dir=tmp_path, database_url=f"sqlite:///{path}", admin_key=ADMIN_KEY)
    yield FullStore(path, engine, settings, PageCap(engine))
    engine.dispose()


def alarm_records(caplog) -> list[logging.LogRecord]:
    return [
        r for r in caplog.records if r.name == "service.store.db" and r.levelno >= logging.ERROR
    ]


def test_a_full_disk_answers_503_keeps_the_store_whole_and_raises_the_alarm(full_store, caplog):
    frames = [make_frame(DEVICE, seq) for seq in range(40)]
    with TestClient(create_app(full_store.settings, engine=full_store.engine)) as client:
        token = register(client, DEVICE)[DEVICE]
        assert client.get("/readyz").json()["storage"] == "ok"
        full_store.cap.fill(spare_pages=4)
        answers = {}
        with caplog.at_level(logging.INFO):
            for frame in frames[:30]:  # one chunk a request until well past full
                answers[frame.seq] = post(client, token, [frame])
            batch = post(client, token, frames[30:])  # a batch: all of it or nothing
        acked = sorted(s for s, r in answers.items() if r.status_code == 200)
        refused = sorted(s for s, r in answers.items() if r.status_code != 200)
        assert len(acked) >= 3 and len(refused) >= 10, (acked, refused)
        for seq in acked:
            assert answers[seq].json()["accepted"] == [seq]
        for response in [*(answers[s] for s in refused), batch]:
            assert response.status_code == 503, response.text
            assert response.json()["code"] == "unavailable"
            assert "storage is full" in response.json()["detail"]
            assert response.headers["Retry-After"]

        # nothing half-written: the store is whole and holds exactly what was acknowledged
        assert integrity(full_store.path) == "ok"
        sent = {f.seq: f.payload_sha256() for f in frames}
        assert stored_rows(full_store.path) == {s: sent[s] for s in acked}

        # the alarm: one ERROR line for the episode, and /readyz says so (reads still work)
        [line] = alarm_records(caplog)
        assert "storage full" in line.getMessage() and "disk is full" in line.getMessage()
        ready = client.get("/readyz")
        assert ready.status_code == 200
        doc = ready.json()
        assert (doc["status"], doc["storage"]) == ("degraded", "full")
        assert doc["failed_writes"] == len(refused) + 1 and doc["storage_full_since"]
        assert "disk is full" in doc["storage_detail"]
        assert client.get("/v1/buildings/b17").status_code == 200

        # space freed: the sender's resends are stored, the acknowledged ones stay once
        full_store.cap.free()
        with caplog.at_level(logging.INFO):
            r = post(client, token, [frames[s] for s in acked[-2:] + refused])
        assert r.status_code == 200, r.text
        assert (r.json()["accepted"], r.json()["duplicate"]) == (refused, acked[-2:])
        assert any("writable again" in rec.getMessage() for rec in caplog.records)
        r = post(client, token, frames[30:])
        assert r.json()["accepted"] == list(range(30, 40))
        doc = client.get("/readyz").json()
        assert (doc["status"], doc["storage"], doc["failed_writes"]) == ("ready", "ok", 0)
    assert integrity(full_store.path) == "ok"
    assert stored_rows(full_store.path) == sent


def sqlite_error(conn: sqlite3.Connection, sql: str) -> sqlite3.Error:
    try:
        conn.execute(sql)
    except sqlite3.Error as exc:
        return exc
    raise AssertionError(f"{sql!r} did not fail")


def test_storage_full_is_told_from_other_database_errors(tmp_path):
    conn = sqlite3.connect(tmp_path / "cap.db")
    conn.execute("CREATE TABLE t (x BLOB)")
    conn.execute("PRAGMA max_page_count=2")
    assert is_storage_full(sqlite_error(conn, "INSERT INTO t VALUES (zeroblob(100000))"))
    assert not is_storage_full(sqlite_error(conn, "SELECT * FROM missing"))
    conn.close()
    assert is_storage_full(psycopg.errors.DiskFull("could not extend file"))  # SQLSTATE 53100
    assert not is_storage_full(psycopg.errors.QueryCanceled("canceling statement"))
    assert not is_storage_full(psycopg.OperationalError("connection refused"))


def test_a_full_disk_is_unavailable_to_zenoh_senders(full_store):
    with TestClient(create_app(full_store.settings, engine=full_store.engine)) as client:
        token = register(client, DEVICE)[DEVICE]
    key = device_key("b17", 1, DEVICE, "chunk")
    frames = [make_frame(DEVICE, seq) for seq in range(40)]
    messages = [(key, wire.encode_frame(f), token) for f in frames]
    sessions = make_sessionmaker(full_store.engine)
    heard: list[int] = []
    ingestor = Ingestor(
        sessions, full_store.settings, lambda _d, fs: heard.extend(f.seq for f in fs)
    )
    alarm = storage_alarm(full_store.engine)

    full_store.cap.fill(spare_pages=4)
    outcomes = [ingestor.handle(*m) for m in messages[:30]]
    acked = [o.seq for o in outcomes if o.accepted]
    refused = [o for o in outcomes if not o.accepted]
    assert len(acked) >= 3 and len(refused) >= 10
    assert all(o.error is not None and o.error.code == "unavailable" for o in refused)
    assert "not stored" in refused[0].error.detail
    assert "storage is full" in refused[0].error.detail
    batch = ingestor.handle_many(messages[30:])  # received together: one transaction
    assert all(o.error is not None and o.error.code == "unavailable" for o in batch)
    assert ingestor.counts["unavailable"] == len(refused) + len(batch)
    assert heard == acked  # the workers heard of the committed chunks only
    assert alarm.state.full and alarm.state.failed_writes == len(refused) + 1
    with sessions() as session:  # a transaction that commits without writing clears nothing
        assert session.execute(text("SELECT count(*) FROM chunks")).scalar_one() == len(acked)
        session.commit()
    assert alarm.state.full
    # the status queryable reads, so it still answers while the disk is full
    assert ingestor.status(key, token)["n_stored"] == len(acked)
    assert integrity(full_store.path) == "ok"
    assert sorted(stored_rows(full_store.path)) == acked

    full_store.cap.free()
    resent = ingestor.handle_many([messages[o.seq] for o in refused] + messages[30:])
    assert [o.accepted for o in resent] == [[o.seq] for o in refused] + [[s] for s in range(30, 40)]
    assert not alarm.state.full
    assert sorted(stored_rows(full_store.path)) == list(range(40))
    assert integrity(full_store.path) == "ok"


# --------------------------------------------------------------------------- C6


def pragmas(conn) -> tuple:
    return tuple(
        conn.exec_driver_sql(f"PRAGMA {name}").scalar_one()
        for name in ("journal_mode", "synchronous", "foreign_keys", "busy_timeout")
    )


SERVICE_PRAGMAS = ("wal", 2, 1, 5000)
"""journal_mode, synchronous (2 = FULL), foreign_keys, busy_timeout."""


def test_every_sqlite_connection_runs_wal_with_synchronous_full(tmp_path):
    url = f"sqlite:///{tmp_path / 'quaketag.db'}"
    engine = make_engine(url)
    try:
        size = engine.pool.size()
        conns = [engine.connect() for _ in range(size + 3)]  # the pool's and overflow ones
        assert [pragmas(c) for c in conns] == [SERVICE_PRAGMAS] * len(conns)
        for conn in conns:
            conn.close()
        with engine.connect() as conn:  # a pooled one, handed out again
            assert pragmas(conn) == SERVICE_PRAGMAS
            dropped = conn.connection.dbapi_connection
            conn.invalidate()  # as after an error that loses the connection
        with engine.connect() as conn:  # reconnected: a new DBAPI connection
            assert conn.connection.dbapi_connection is not dropped
            assert pragmas(conn) == SERVICE_PRAGMAS
        engine.dispose()
        with engine.connect() as conn:
            assert pragmas(conn) == SERVICE_PRAGMAS
    finally:
        engine.dispose()
    app = create_app(Settings(data_dir=tmp_path, database_url=url))  # the app's own engine
    with TestClient(app), app.state.sessions() as session:
        assert pragmas(session.connection()) == SERVICE_PRAGMAS
        assert session.execute(text("PRAGMA synchronous")).scalar_one() == 2


WRITER_SCRIPT = """
import os, sys
from service.store import db

database_url, data_dir, token, synchronous, n_chunks, n_samples = sys.argv[1:7]
if synchronous != "FULL":  # the contrast of C6 only: the service runs FULL
    db.SQLITE_PRAGMAS = tuple(
        p.replace("synchronous=FULL", f"synchronous={synchronous}") for p in db.SQLITE_PRAGMAS
    )
from protocol import wire
from service.api.app import create_app
from service.settings import Settings
from tests.service.helpers import TestClient, make_frame

settings = Settings(database_url=database_url, data_dir=data_dir)
headers = {"Authorization": f"Bearer {token}", "Content-Type": wire.MEDIA_TYPE}
with TestClient(create_app(settings)) as client:
    os.write(1, f"pid {os.getpid()}\\n".encode())
    for seq in range(int(n_chunks)):
        frame = make_frame("b17-f1-p01", seq, n=int(n_samples))
        r = client.post("/v1/ingest/chunks", content=wire.encode_frames([frame]), headers=headers)
        if r.status_code == 200 and r.json()["accepted"] == [seq]:
            os.write(1, f"ack {seq}\\n".encode())  # one write(2): the acknowledgement
        else:
            os.write(1, f"refused {seq} {r.status_code}\\n".encode())
    sys.stdin.read()  # the test kills it
"""
"""Posts chunks to ``create_app`` (the service's engine and pragmas, ``synchronous``
replaced only when not FULL) and writes ``ack <seq>`` once the 200 came back."""

STRACE = [
    "strace",
    "-f",  # the app's worker threads commit, the main thread acknowledges
    "-qq",
    "--seccomp-bpf",  # only the traced calls stop the writer
    "-xx",  # every string in hex: the bytes written, the paths opened
    "-s",
    str(1 << 20),
    "-e",
    "trace=openat,close,pwrite64,write,ftruncate,fsync,fdatasync",
]
N_CHUNKS = 36
N_SAMPLES = 10_000
"""200 kB chunks (50 pages): the WAL passes SQLite's 1000-page autocheckpoint at about
the 20th commit."""
KILL_AFTER = 28
"""Acknowledgements read before the writer is SIGKILLed (the checkpoint lies before)."""
WRITER_TIMEOUT_S = 120.0
"""Bound on the writer's start and its acknowledgements (a hung writer fails the test)."""


def read_lines(proc: subprocess.Popen, n: int, log: Path) -> list[str]:
    """The first ``n`` lines of ``proc``'s stdout, within :data:`WRITER_TIMEOUT_S`."""
    buffer = b""
    deadline = time.monotonic() + WRITER_TIMEOUT_S
    while buffer.count(b"\n") < n:
        ready, _, _ = select.select([proc.stdout], [], [], max(0.0, deadline - time.monotonic()))
        chunk = os.read(proc.stdout.fileno(), 65536) if ready else b""
        if not chunk:
            tail = log.read_text(errors="replace")[-3000:]
            pytest.fail(f"the writer stopped or hung after {buffer!r}\n{tail}")
        buffer += chunk
    return buffer.decode().splitlines()[:n]


_LINE = re.compile(r"^(\d+)\s+(.*)$")
_CALL = re.compile(r"^(\w+)\((.*)\)\s+=\s+(-?\d+|\?)")
_RESUMED = re.compile(r"^<\.\.\. \w+ resumed>\s*(.*)$")
_STRING = re.compile(r'^"((?:\\x[0-9a-f]{2})*)"$')


def _arg(value: str) -> bytes | int | str:
    match = _STRING.match(value)
    if match:
        return bytes.fromhex(match.group(1).replace("\\x", ""))
    return int(value) if value.lstrip("-").isdigit() else value


def syscalls(trace: Path) -> Iterator[tuple[str, list, int | None]]:
    """``(name, args, result)`` of each call of an ``strace -f -xx`` log, in the order
    strace saw them end; a call cut by another thread's is joined back. ``result`` is
    None for a call the SIGKILL ended before strace saw its result."""
    pending: dict[str, str] = {}
    for line in trace.read_text().splitlines():
        match = _LINE.match(line)
        if match is None:
            continue
        tid, body = match.groups()
        resumed = _RESUMED.match(body)
        if resumed:
            body = pending.pop(tid) + resumed.group(1)
        elif body.endswith("<unfinished ...>"):
            pending[tid] = body[: -len("<unfinished ...>")].rstrip()
            continue
        call = _CALL.match(body)
        if call is None:  # a signal, an exit
            continue
        name, args, result = call.groups()
        assert '"...' not in args, f"strace cut a string: {body[:200]}"
        yield name, [_arg(a) for a in args.split(", ")], None if result == "?" else int(result)


@dataclass
class PowerCutModel:
    """Files as a power cut leaves them when the page cache is lost: what was synced.

    ``written`` is what the writer's calls made of each file (the page cache),
    ``synced`` its bytes at its last ``fsync``/``fdatasync``; a file the writer
    created exists after the cut only once its folder was synced after that.
    The ``-shm`` index is left out: SQLite rebuilds it from the WAL.
    """

    folder: Path
    written: dict[str, bytearray] = field(default_factory=dict)
    synced: dict[str, bytes] = field(default_factory=dict)
    linked: set[str] = field(default_factory=set)
    fds: dict[int, str] = field(default_factory=dict)

    @classmethod
    def of(cls, folder: Path) -> PowerCutModel:
        model = cls(folder)
        for path in folder.iterdir():
            data = path.read_bytes()
            model.written[str(path)], model.synced[str(path)] = bytearray(data), data
            model.linked.add(str(path))
        return model

    def apply(self, name: str, args: list, result: int | None) -> bool:
        """Replay one call; True when it changed what survives a cut (a sync).

        A call that failed, or whose result the SIGKILL hid, is taken as not done.
        """
        if result is None or result < 0:
            return False
        if name == "openat":
            path = args[1].decode()
            if Path(path).parent == self.folder and not path.endswith("-shm"):
                self.fds[result] = path
                self.written.setdefault(path, bytearray())
            elif Path(path) == self.folder:
                self.fds[result] = path
            return False
        path = self.fds.get(args[0]) if isinstance(args[0], int) else None
        if path is None:
            return False
        if name == "close":
            del self.fds[args[0]]
        elif name == "pwrite64":
            data, offset = args[1][:result], args[3]
            buf = self.written[path]
            buf.extend(b"\0" * max(0, offset + len(data) - len(buf)))
            buf[offset : offset + len(data)] = data
        elif name == "ftruncate":
            buf = self.written[path]
            del buf[args[1] :]
            buf.extend(b"\0" * (args[1] - len(buf)))
        elif name == "write":
            raise AssertionError(f"write(2) to {path}: the model replays pwrite64 only")
        elif name in ("fsync", "fdatasync"):
            if Path(path) == self.folder:
                self.linked.update(self.written)
            else:
                self.synced[path] = bytes(self.written[path])
            return True
        return False

    def image(self, into: Path) -> Path:
        """The surviving files written into the empty folder ``into``; the database's path."""
        into.mkdir()
        for path, data in self.synced.items():
            if path in self.linked:
                (into / Path(path).name).write_bytes(data)
        return into / "quaketag.db"


@dataclass
class PowerCuts:
    acked: list[int]
    """Seqs in the order the writer acknowledged them."""
    lost_at_some_cut: set[int]
    """Acknowledged seqs missing from the image of a cut after their acknowledgement."""
    final: set[int]
    """Seqs in the image of a cut at the SIGKILL."""
    images: int
    checkpointed: bool
    """Whether the run wrote the database file (an autocheckpoint)."""


def run_and_cut(tmp_path: Path, synchronous: str) -> PowerCuts:
    """Register, run :data:`WRITER_SCRIPT` under strace, kill it, check every power-cut image."""
    folder = tmp_path / f"store-{synchronous.lower()}"
    folder.mkdir()
    url = f"sqlite:///{folder / 'quaketag.db'}"
    migrations.upgrade(url)
    settings = Settings(data_dir=tmp_path, database_url=url, admin_key=ADMIN_KEY)
    with TestClient(create_app(settings)) as client:
        token = register(client, DEVICE)[DEVICE]
    # the app's engine is disposed: its last connection checkpointed and removed the WAL
    assert [p.name for p in folder.iterdir()] == ["quaketag.db"]
    model = PowerCutModel.of(folder)
    trace = tmp_path / f"strace-{synchronous.lower()}.txt"
    argv = [sys.executable, "-c", WRITER_SCRIPT, url, str(tmp_path), token, synchronous]
    log = tmp_path / f"writer-{synchronous.lower()}.log"
    with log.open("wb") as stderr:
        strace = subprocess.Popen(
            [*STRACE, "-o", str(trace), *argv, str(N_CHUNKS), str(N_SAMPLES)],
            cwd=REPO,
            env={**os.environ, "PYTHONPATH": str(REPO)},
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=stderr,
            start_new_session=True,
        )
    try:
        lines = read_lines(strace, 1 + KILL_AFTER, log)
        assert lines[0].startswith("pid ") and all(x.startswith("ack ") for x in lines[1:])
        os.kill(int(lines[0].split()[1]), signal.SIGKILL)  # the writer; strace records its end
        assert strace.wait(timeout=WRITER_TIMEOUT_S) != 0
    finally:
        if strace.poll() is None:
            os.killpg(strace.pid, signal.SIGKILL)
            strace.wait()
        strace.stdin.close()
        strace.stdout.close()

    acked: list[int] = []
    lost: set[int] = set()
    images = 0
    checkpointed = False
    survivors: set[int] = set()
    db_path = str(folder / "quaketag.db")
    for name, args, result in syscalls(trace):
        if name == "write" and args[0] == 1 and args[1].startswith(b"ack "):
            # an acknowledgement the test read, even when the kill hid its result
            acked.append(int(args[1].decode().split()[1]))
            lost |= set(acked) - survivors  # a cut right after this acknowledgement
            continue
        checkpointed |= name == "pwrite64" and model.fds.get(args[0]) == db_path
        if model.apply(name, args, result):
            images += 1
            image = model.image(tmp_path / f"cut-{synchronous.lower()}-{images}")
            assert integrity(image) == "ok"
            survivors = set(stored_rows(image))
            lost |= set(acked) - survivors
            shutil.rmtree(image.parent)
    assert acked == list(range(len(acked))) and len(acked) >= KILL_AFTER
    trace.unlink()  # some 40 MB
    return PowerCuts(acked, lost, survivors, images, checkpointed)


def test_a_power_cut_loses_no_acknowledged_chunk_with_synchronous_full(tmp_path):
    if shutil.which("strace") is None:
        pytest.fail("strace is needed (make test-system-deps installs it)")
    full = run_and_cut(tmp_path, "FULL")
    assert full.lost_at_some_cut == set()
    assert full.checkpointed and full.images >= len(full.acked)  # a sync per commit at least
    assert set(full.acked) <= full.final

    # the contrast: NORMAL syncs the WAL only at checkpoints, so the last acknowledged
    # chunks are gone after the cut, while those a checkpoint synced survive
    normal = run_and_cut(tmp_path, "NORMAL")
    assert normal.checkpointed
    lost = set(normal.acked) - normal.final
    assert lost and normal.final
    assert min(lost) > max(normal.final & set(normal.acked))
