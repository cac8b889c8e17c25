"""Faults of service/DURABILITY.md (RELIABILITY_TESTS B3-B5, C1-C4), on SQLite and PostgreSQL.

- B3-B5 (in process): gaps and overlaps are reported from the store; of
  overlapping chunks the rows of the earlier seq reach the chain; chunks sent
  shuffled give the chain the same input as chunks sent in order. (B1/B2,
  duplicates and a changed payload, are ``test_api_ingest.py``'s.)
- C1: ``quaketag serve`` is SIGKILLed while an event is open and restarted;
  the phones resend from their last acknowledged seq; the event is assessed
  exactly once and every acknowledged ``(device_id, seq)`` is stored once.
- C2: the process dies (``os._exit(9)``) inside the result transaction, after
  the assessment's INSERT and before its commit (a SQLAlchemy ``after_flush``
  hook installed by the wrapper script :data:`SERVE_SCRIPT`, test code only);
  after the restart there is one assessment row and the event is ``assessed``.
- C3: the database becomes unreachable for the API under test (PostgreSQL: a
  TCP proxy in front of the shared server is stopped; SQLite: another
  connection holds the write lock): ingest answers 503 with a JSON detail and
  stores nothing, and the sender's retry after the outage stores every chunk once.
  The HTTP sender waits out 503s (``Retry-After`` and a doubling backoff) within
  its retry budget, against a real HTTP server that answers 503 twice.
- C4: the service's zenoh peer is closed and opened again on its endpoint
  while a phone publishes; the replay client's confirm-and-resend
  (:func:`clients.replay.confirm_all`) gets every chunk stored, none twice.

The two process tests run on one backend each, to keep the file near 90 s on
a 2-core machine: C1 on PostgreSQL (the deployment's database), C2 on SQLite
(the embedded default, whose WAL keeps the dead transaction's frames).
"""

from __future__ import annotations

import asyncio
import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from sqlalchemy import func, select
from sqlalchemy.engine import make_url

from clients.replay import (
    Phone,
    confirm_all,
    phones_for,
    read_recordings,
    replay,
)
from clients.replay import register as register_phones
from pipeline import resample
from protocol import wire
from protocol.http_sender import HttpSender, backoff_s
from protocol.senders import DeliveryError, DeviceRef
from protocol.zenoh_sender import ZenohSender, zenoh_config
from service.api.app import create_app
from service.demo import free_port
from service.store.buildings import register_building
from service.store.chunks import stored_seqs
from service.store.db import make_engine, make_sessionmaker, session_scope
from service.store.devices import register_device
from service.store.models import Assessment, Chunk, Event
from service.store.transactions import unit_of_work
from service.transport import Ingestor
from service.transport.zenoh_transport import ZenohTransport
from service.workers import Workers
from service.workers.assessment import load_reading
from service.workers.owned import OwnedWorkers, StorePoller
from tests.service.helpers import (
    ADMIN_KEY,
    BUILDING,
    T0_NS,
    TestClient,
    Topology,
    admin,
    bearer,
    device_doc,
    make_frame,
    register,
    small_building,
    start,
    wait_for,
)
from tests.service.test_workers import BURST, DURATION_S, events, four_phones, n_assessments, rig

__all__ = ["rig"]  # the memory-transport rig of test_workers.py, a fixture here too

FRAMES = {"Content-Type": wire.MEDIA_TYPE}
START_TIMEOUT_S = 60.0
ASSESS_TIMEOUT_S = 90.0

SERVE_SCRIPT = """
import os, sys
if os.environ.get("FAULT_EXIT_IN_RESULT_TX"):
    from sqlalchemy import event
    from sqlalchemy.orm import Session
    from service.store.models import Assessment

    @event.listens_for(Session, "after_flush")
    def _die_before_commit(session, _context):
        if any(isinstance(obj, Assessment) for obj in session.new):
            print("fault: exiting inside the result transaction", flush=True)
            os._exit(9)

from cli.main import main
sys.exit(main(["serve", "--host", "127.0.0.1", "--port", sys.argv[1]]))
"""
"""``quaketag serve`` on a port, with the C2 fault when ``FAULT_EXIT_IN_RESULT_TX`` is set."""


def post(client, token, frames):
    return client.post(
        "/v1/ingest/chunks", content=wire.encode_frames(frames), headers={**bearer(token), **FRAMES}
    )


# --------------------------------------------------------------------------- B3-B5


def test_gaps_and_overlaps_are_reported_and_the_first_seq_wins(client, sessions):
    a, b = "b17-f1-p01", "b17-f2-p01"
    tokens = register(client, a, b)
    frames = [make_frame(a, s) for s in range(10) if s not in (3, 4, 5)]  # B4: 3..5 dropped
    # B5: seq 10 starts 100 ms (20 samples at 200 Hz) before seq 9 ends, with other data
    nine = frames[-1]
    overlapping = make_frame(a, 10, t0_ns=int(nine.time_ns[-1]) - 100_000_000, seed=42)
    assert post(client, tokens[a], [*frames, overlapping]).status_code == 200

    assert client.get(f"/v1/devices/{a}/gaps").status_code == 401
    report = client.get(f"/v1/devices/{a}/gaps", headers=admin()).json()
    assert (report["n_stored"], report["first_seq"], report["last_seq"]) == (8, 0, 10)
    assert not report["complete"] and report["n_missing"] == 3
    [gap] = report["gaps"]
    assert (gap["from_seq"], gap["to_seq"], gap["n_missing"]) == (3, 5, 3)
    assert gap["after_t_ns"] == int(frames[2].time_ns[-1])
    assert gap["before_t_ns"] == int(frames[3].time_ns[0])  # seq 6
    [overlap] = report["overlaps"]
    assert (overlap["seq"], overlap["next_seq"]) == (9, 10)
    assert overlap["overlap_s"] == pytest.approx(0.1)
    assert client.get("/v1/devices/nobody/gaps", headers=admin()).status_code == 404

    # the chain's input: rows in seq order; stamp cleaning keeps seq 9's rows, drops seq 10's
    # 21 rows that do not advance past seq 9's last stamp, and leaves the gap missing
    with session_scope(sessions) as session:
        reading = load_reading(session, "b17", T0_NS, T0_NS + 10**10)
    rec = {r.device_id: r for r in reading.recordings}[a]
    cleaning = resample.clean_stamps(rec.time_s, 200.0)
    n = nine.n
    kept = np.zeros(rec.time_s.size, dtype=bool)
    kept[cleaning.kept] = True
    start_10 = rec.time_s.size - n
    assert kept[start_10 - n : start_10].all()  # seq 9
    assert not kept[start_10 : start_10 + 21].any() and kept[start_10 + 21 :].all()
    uniform = resample.resample_uniform(
        cleaning.time_s, rec.acc_m_s2[cleaning.kept], fs=200.0, max_gap_periods=2.0
    )
    t = uniform.time_s
    in_gap = (t > frames[2].time_ns[-1] / 1e9 + 0.01) & (t < frames[3].time_ns[0] / 1e9 - 0.01)
    assert in_gap.sum() > 100 and not uniform.valid[in_gap].any()
    assert uniform.valid[~in_gap].sum() > 0

    # B3: the same stream sent shuffled (in 3 requests) is the same chain input
    again = [make_frame(b, s) for s in range(10)]
    shuffled = again[:]
    random.Random(3).shuffle(shuffled)
    for part in (shuffled[:4], shuffled[4:7], shuffled[7:]):
        assert post(client, tokens[b], part).status_code == 200
    in_order = [make_frame("b17-f2-p02", s) for s in range(10)]
    token_c = register(client, "b17-f2-p02")["b17-f2-p02"]
    assert post(client, token_c, in_order).status_code == 200
    register(client, "b17-f3-p01")  # registered, never sent
    with session_scope(sessions) as session:
        reading = load_reading(session, "b17", T0_NS, T0_NS + 10**10)
    # a phone with no data is rejected on its own floor, not outside the building's floors
    [(floor, device, reason)] = reading.rejections()
    assert (floor, device) == (3, "b17-f3-p01") and "no data stored" in reason
    recs = {r.device_id: r for r in reading.recordings}
    assert recs[b].time_s.tobytes() == recs["b17-f2-p02"].time_s.tobytes()
    assert recs[b].acc_m_s2.tobytes() == recs["b17-f2-p02"].acc_m_s2.tobytes()


# --------------------------------------------------------------------------- recovery


def restarted(rig) -> Workers:
    """The rig's workers after a crash: a fresh instance on the same store, recovered."""
    workers = Workers(rig.sessions, rig.workers.config, assess_fn=rig.chain, clock=rig.clock)
    assert workers.recover() == ["b17"]
    return workers


def test_an_open_event_is_resumed_after_a_restart_and_assessed_once(rig):
    phones = four_phones(rig, shaken_floors=(0, 2))
    rig.play(phones, BURST[0] + 6.0)
    (event,) = events(rig.sessions)
    assert event.status == "open"
    workers = restarted(rig)  # the first instance dies without a word
    assert workers.buildings["b17"].event.event_id == event.id
    rig.clock.now += 5.1  # no data since: the building is idle, the event ends and is assessed
    workers.tick()
    (event,) = events(rig.sessions)
    assert event.status == "assessed" and n_assessments(rig.sessions, event.id) == 1
    (reading,) = rig.chain.readings
    assert sorted(r.device_id for r in reading.recordings) == sorted(phones)
    # the stored history brought the triggers back: the end is after the shaking began
    assert event.end_time.timestamp() - T0_NS / 1e9 > BURST[0] + 1.0
    again = restarted(rig)  # a second restart finds nothing unfinished (assessed is final)
    assert again.buildings["b17"].event is None and not again.buildings["b17"].past
    rig.clock.now += 10.0
    again.tick()
    assert len(rig.chain.readings) == 1 and n_assessments(rig.sessions, event.id) == 1


def test_a_closed_event_is_assessed_after_a_restart_by_the_lease_holder(rig):
    phones = four_phones(rig, shaken_floors=(0, 2))
    rig.play(phones, DURATION_S)
    (event,) = events(rig.sessions)
    assert event.status == "closed" and rig.chain.readings == []
    # `quaketag worker` this time: it acquires the building, resumes through its queue
    workers = OwnedWorkers(
        rig.sessions,
        rig.workers.config,
        owner="w-after",
        lease_s=10.0,
        assess_fn=rig.chain,
        clock=rig.clock,
    )
    poller = StorePoller(rig.sessions, workers, poll_s=0.5, lookback_s=2.0, history_s=600.0)
    poller.poll_once()
    assert poller.owned == {"b17"}
    workers.tick()
    rig.clock.now += 5.1
    workers.tick()
    (event,) = events(rig.sessions)
    assert event.status == "assessed" and n_assessments(rig.sessions, event.id) == 1
    assert len(rig.chain.readings) == 1
    assert workers.counts["assessments"] == 1


def test_assessment_jobs_wait_for_the_database(rig, monkeypatch):
    """C3 for the workers: a job whose reads fail with OperationalError is retried, not failed."""
    from sqlalchemy.exc import OperationalError

    import service.workers.jobs as jobs

    phones = four_phones(rig, shaken_floors=(0, 2))
    rig.play(phones, DURATION_S)
    real = jobs.load_reading
    outages = iter([True, True])

    def flaky(session, *args):
        if next(outages, False):
            raise OperationalError("SELECT 1", {}, ConnectionRefusedError("the database is down"))
        return real(session, *args)

    waits: list[float] = []
    monkeypatch.setattr(jobs, "load_reading", flaky)
    monkeypatch.setattr(rig.workers.jobs.stopping, "wait", lambda s: waits.append(s) or False)
    rig.clock.now += 5.1
    rig.workers.tick()
    (event,) = events(rig.sessions)
    assert event.status == "assessed" and n_assessments(rig.sessions, event.id) == 1
    assert waits == [0.5, 1.0] and rig.workers.counts["db_retries"] == 2
    assert rig.workers.counts["failed_assessments"] == 0


def test_an_assessment_that_raises_marks_its_event_failed_once(rig, monkeypatch):
    """A chain error is not retried as an outage: the event is marked failed, counted once."""
    phones = four_phones(rig, shaken_floors=(0, 2))
    rig.play(phones, DURATION_S)

    def broken(reading, on_probation):
        raise RuntimeError("the chain broke")

    monkeypatch.setattr(rig.workers.jobs, "chain", broken)
    rig.clock.now += 5.1
    rig.workers.tick()
    (event,) = events(rig.sessions)
    assert event.status == "failed" and n_assessments(rig.sessions, event.id) == 0
    assert rig.workers.counts["failed_assessments"] == 1


# --------------------------------------------------------------------------- C3


class TcpProxy:
    """A loopback TCP proxy to ``target`` that the test stops (refuses, cuts) and restarts."""

    def __init__(self, target: tuple[str, int]) -> None:
        self.target = target
        self.port = free_port()
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.server = None
        self.writers: set[asyncio.StreamWriter] = set()

    def _call(self, coro):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout=10)

    async def _pipe(self, reader, writer) -> None:
        try:
            while data := await reader.read(65536):
                writer.write(data)
                await writer.drain()
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            writer.close()

    async def _handle(self, reader, writer) -> None:
        up_reader, up_writer = await asyncio.open_connection(*self.target)
        self.writers |= {writer, up_writer}
        await asyncio.gather(self._pipe(reader, up_writer), self._pipe(up_reader, writer))

    async def _start(self) -> None:
        self.server = await asyncio.start_server(self._handle, "127.0.0.1", self.port)

    async def _stop(self) -> None:
        self.server.close()
        await self.server.wait_closed()
        for writer in self.writers:
            writer.transport.abort()  # the database "disappears" mid-connection
        self.writers.clear()

    def start(self) -> None:
        self._call(self._start())

    def stop(self) -> None:
        self._call(self._stop())

    async def _cancel_all(self) -> None:
        tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    def close(self) -> None:
        if self.server is not None and self.server.is_serving():
            self.stop()
        self._call(self._cancel_all())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(timeout=5)
        self.loop.close()


def n_stored(sessions, device_id: str) -> list[int]:
    with session_scope(sessions) as session:
        return stored_seqs(session, device_id)


def test_ingest_answers_503_while_the_database_is_unreachable(db, db_backend, settings, sessions):
    device = "b17-f1-p01"
    frames = [make_frame(device, s) for s in range(10)]
    proxy = holder = None
    if db_backend == "postgresql":
        url = make_url(db.url.render_as_string(hide_password=False))
        proxy = TcpProxy((url.host, url.port))
        proxy.start()
        engine = make_engine(
            url.set(host="127.0.0.1", port=proxy.port).render_as_string(hide_password=False)
        )
    else:
        engine = db
    try:
        with TestClient(create_app(settings, engine=engine)) as client:
            token = register(client, device)[device]
            assert post(client, token, frames[:5]).json()["accepted"] == [0, 1, 2, 3, 4]
            if proxy is not None:
                proxy.stop()
            else:  # a writer that does not let go: SQLite waits busy_timeout (5 s), then fails
                holder = db.connect()
                holder.exec_driver_sql("BEGIN EXCLUSIVE")
            r = post(client, token, frames[5:])
            assert r.status_code == 503, r.text
            assert r.json()["code"] == "unavailable" and "database" in r.json()["detail"]
            assert r.headers["Retry-After"]
            if holder is not None:
                holder.rollback()
                holder.close()
                holder = None
            else:
                assert n_stored(sessions, device) == [0, 1, 2, 3, 4]
                proxy.start()
            assert n_stored(sessions, device) == [0, 1, 2, 3, 4]  # nothing of the 503
            # the sender's retry (idempotent): what was acknowledged once stays once
            r = post(client, token, frames[3:])
            assert r.status_code == 200
            assert (r.json()["accepted"], r.json()["duplicate"]) == ([5, 6, 7, 8, 9], [3, 4])
            assert n_stored(sessions, device) == list(range(10))
    finally:
        if holder is not None:
            holder.close()
        if proxy is not None:
            engine.dispose()
            proxy.close()


class Flaky:
    """A real HTTP server on loopback: 503 (with ``Retry-After`` from ``retry_after``)
    for the first ``failures`` POSTs, then 200 with the chunks of the body accepted."""

    def __init__(self, failures: int, retry_after: list[str | None]) -> None:
        import http.server

        flaky = self
        self.bodies: list[bytes] = []

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_POST(self) -> None:
                body = self.rfile.read(int(self.headers["Content-Length"]))
                flaky.bodies.append(body)
                k = len(flaky.bodies) - 1
                if k < failures:
                    doc, status = {"detail": "database down", "code": "unavailable"}, 503
                    extra = retry_after[min(k, len(retry_after) - 1)]
                else:
                    seqs = [f.seq for f in wire.decode_frames(body)]
                    doc, status, extra = {"accepted": seqs, "duplicate": []}, 200, None
                data = json.dumps(doc).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                if extra is not None:
                    self.send_header("Retry-After", extra)
                self.end_headers()
                self.wfile.write(data)

            def log_message(self, *args) -> None:  # quiet
                pass

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


class FakeTime:
    """``sleep`` and ``clock`` for the sender: sleeping moves the clock, nobody waits."""

    def __init__(self) -> None:
        self.now, self.waits = 0.0, []

    def sleep(self, seconds: float) -> None:
        self.waits.append(seconds)
        self.now += seconds

    def clock(self) -> float:
        return self.now


def test_the_http_sender_waits_out_503s_with_retry_after_and_backoff():
    device = DeviceRef("b17-f1-p01", "b17", 1, "token")
    frames = [make_frame("b17-f1-p01", s) for s in range(3)]
    server, fake = Flaky(2, ["2", None]), FakeTime()
    try:
        sender = HttpSender(server.url, sleep=fake.sleep, clock=fake.clock)
        sender.send_chunks(device, frames)
        sender.close()
    finally:
        server.close()
    # Retry-After 2 s is above the first backoff (0.5 s); without it the doubled 1 s
    assert fake.waits == [2.0, 1.0]
    assert len(server.bodies) == 3 and len(set(server.bodies)) == 1  # the same request again
    assert sender.confirm(device, {0, 1, 2}) == set()


def test_the_http_sender_gives_up_at_its_retry_budget():
    device = DeviceRef("b17-f1-p01", "b17", 1, "token")
    server, fake = Flaky(100, ["10"]), FakeTime()
    try:
        sender = HttpSender(server.url, retry_budget_s=25.0, sleep=fake.sleep, clock=fake.clock)
        with pytest.raises(DeliveryError, match=r"HTTP 503 \(unavailable: database down\)"):
            sender.send_chunks(device, [make_frame("b17-f1-p01", 0)])
        sender.close()
    finally:
        server.close()
    assert fake.waits == [10.0, 10.0]  # a third wait would end past 25 s
    assert len(server.bodies) == 3
    # no server at all: connection errors back off too (0.5 s, 1 s, then 2 s would pass 3 s)
    fake = FakeTime()
    sender = HttpSender(
        f"http://127.0.0.1:{free_port()}", retry_budget_s=3.0, sleep=fake.sleep, clock=fake.clock
    )
    with pytest.raises(DeliveryError, match="3 attempt"):
        sender.send_chunks(device, [make_frame("b17-f1-p01", 0)])
    sender.close()
    assert fake.waits == [0.5, 1.0]
    assert [backoff_s(k) for k in range(7)] == [0.5, 1.0, 2.0, 4.0, 8.0, 15.0, 15.0]
    assert backoff_s(0, retry_after_s=120.0) == 15.0  # a Retry-After is bounded too


# --------------------------------------------------------------------------- C4


def test_phones_resume_after_the_zenoh_peer_restarts(settings, sessions, monkeypatch):
    # the replay waits this long without progress before it resends; 2 s is plenty on loopback
    monkeypatch.setattr("clients.replay.CONFIRM_TIMEOUT_S", 2.0)
    with session_scope(sessions) as session, unit_of_work(session):
        register_building(session, BUILDING)
        _, token, _ = register_device(session, device_doc("b17-f1-p01", 1))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    ingestor = Ingestor(sessions, settings)

    def peer() -> ZenohTransport:
        transport = ZenohTransport(
            ingestor, zenoh_config(listen=[endpoint], connect=[], multicast_scouting=False)
        )
        transport.start()
        return transport

    service = peer()
    phone = ZenohSender([endpoint])
    device = DeviceRef("b17-f1-p01", "b17", 1, token)
    frames = [make_frame("b17-f1-p01", s) for s in range(30)]
    try:
        phone.send_chunks(device, frames[:10])
        assert phone.confirm(device, set(range(10)), timeout_s=10.0) == set()
        service.close()  # the peer goes away; what the phone publishes now reaches nobody
        phone.send_chunks(device, frames[10:20])
        service = peer()
        deadline = time.monotonic() + 20.0
        while True:  # the phone's session reconnects to the configured endpoint by itself
            try:
                phone.status(device)
                break
            except Exception:
                assert time.monotonic() < deadline, "the phone did not reconnect in 20 s"
                time.sleep(0.1)
        phone.send_chunks(device, frames[20:])
        confirm_all(phone, [Phone(device, None, frames)], "zenoh")  # resends what is missing
        assert n_stored(sessions, "b17-f1-p01") == list(range(30))
        assert ingestor.counts["stored"] == 30
    finally:
        phone.close()
        service.close()


# --------------------------------------------------------------------------- C1, C2


def serve(topo: Topology, name: str, tmp_path: Path, *, fault: bool = False) -> str:
    """Start ``quaketag serve`` (:data:`SERVE_SCRIPT`) on the topology's database; its URL."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("QUAKETAG_", "FAULT_"))}
    env.update(
        QUAKETAG_DATABASE_URL=topo.database_url,
        QUAKETAG_ADMIN_KEY=ADMIN_KEY,
        QUAKETAG_ZENOH_LISTEN=f"tcp/127.0.0.1:{free_port()}",
    )
    if fault:
        env["FAULT_EXIT_IN_RESULT_TX"] = "1"
    start(topo, name, [sys.executable, "-c", SERVE_SCRIPT, str(port)], env, tmp_path)
    url = f"http://127.0.0.1:{port}"

    def ready() -> bool:
        try:
            return httpx.get(f"{url}/readyz", timeout=2.0).status_code == 200
        except httpx.HTTPError:
            return False

    wait_for(ready, f"{name}'s /readyz", START_TIMEOUT_S, topo)
    return url


def kill(topo: Topology, name: str) -> None:
    proc = topo.procs[name]
    proc.killed_by_test = True  # type: ignore[attr-defined]
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)  # the service and its chain pool process
    proc.wait(timeout=10)


def stop_all(topo: Topology) -> None:
    for proc in topo.procs.values():
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    for proc in topo.procs.values():
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def counts(database_url: str) -> tuple[list[tuple[str, str]], int, int]:
    """``([(event status, ...)], assessment rows, stored chunks)`` read from the store."""
    engine = make_engine(database_url)
    try:
        with session_scope(make_sessionmaker(engine)) as session:
            events = [(e.status, e.building_id) for e in session.scalars(select(Event))]
            n_assessments = session.scalar(select(func.count()).select_from(Assessment))
            n_chunks = session.scalar(select(func.count()).select_from(Chunk))
    finally:
        engine.dispose()
    return events, n_assessments, n_chunks


def assessed_once(url: str, building_id: str) -> bool:
    events = httpx.get(f"{url}/v1/events", params={"building_id": building_id}).json()
    return [e["status"] for e in events] == ["assessed"]


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    return small_building(tmp_path_factory.mktemp("faults"), "ft-01")


@pytest.fixture
def topo(db_backend, fresh_database_url):
    topology = Topology("", "", fresh_database_url(db_backend))
    yield topology
    stop_all(topology)


@pytest.mark.parametrize("db_backend", ["postgresql"])  # one backend each: the file's time
def test_serve_killed_mid_event_resumes_it_and_assesses_it_once(topo, folder, tmp_path):
    url = serve(topo, "serve-1", tmp_path)
    building_doc, recordings, _ = read_recordings(folder)
    docs = [{k: v for k, v in r.doc.items() if k != "start_epoch_s"} for r in recordings]
    tokens = register_phones(url, ADMIN_KEY, building_doc, docs)
    t_last = max(float(r.recording.time_s.max()) for r in recordings)
    shift_s = int(np.floor(time.time() - t_last))
    phones = phones_for(recordings, tokens, shift_s, 10.0, 1.0, 10_000)
    acked: dict[str, set[int]] = {p.device.device_id: set() for p in phones}

    def send(sender: HttpSender, k: int) -> None:
        for p in phones:
            if k < len(p.chunks):
                sender.send_chunks(p.device, [p.chunks[k]])
                acked[p.device.device_id] |= {p.chunks[k].seq} - sender.confirm(
                    p.device, {p.chunks[k].seq}
                )

    sender = HttpSender(url)
    for p in phones:
        sender.send_noise(p.device, p.noise)
    k = 0
    while not httpx.get(f"{url}/v1/events").json():  # one-second chunks until an event opens
        send(sender, k)
        k += 1
        assert k < max(len(p.chunks) for p in phones), "no event detected"
        time.sleep(0.05)  # a pace the worker thread keeps up with (it steps every 0.25 s)
    sender.close()
    assert [e["status"] for e in httpx.get(f"{url}/v1/events").json()] == ["open"]
    kill(topo, "serve-1")
    events, n_assessments, n_chunks = counts(topo.database_url)
    assert [s for s, _ in events] == ["open"] and n_assessments == 0
    assert n_chunks == sum(len(s) for s in acked.values())  # acknowledged = stored

    url = serve(topo, "serve-2", tmp_path)
    sender = HttpSender(url)
    for j in range(k - 1, max(len(p.chunks) for p in phones)):  # resend the last acked too
        send(sender, j)
    sender.close()
    wait_for(
        lambda: assessed_once(url, "ft-01"),
        "the resumed event's assessment",
        ASSESS_TIMEOUT_S,
        topo,
    )
    time.sleep(1.5)  # a second assessment, if one were coming, has time to land
    events, n_assessments, n_chunks = counts(topo.database_url)
    assert [s for s, _ in events] == ["assessed"] and n_assessments == 1
    assert n_chunks == sum(len(p.chunks) for p in phones) == sum(len(s) for s in acked.values())


@pytest.mark.parametrize("db_backend", ["sqlite"])  # the uncommitted frames left in its WAL
def test_a_death_inside_the_result_transaction_is_all_or_nothing(topo, folder, tmp_path):
    url = serve(topo, "serve-1", tmp_path, fault=True)
    report = replay(folder, transport="http", api=url, admin_key=ADMIN_KEY, speed="max")
    proc = topo.procs["serve-1"]
    proc.killed_by_test = True  # type: ignore[attr-defined]
    try:
        proc.wait(timeout=ASSESS_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        pytest.fail(f"the fault did not fire\n{topo.log_tails()}")
    kill(topo, "serve-1")  # its chain pool process, if it outlived it
    assert proc.returncode == 9, topo.log_tails()
    assert "inside the result transaction" in topo.logs["serve-1"].read_text()
    events, n_assessments, n_chunks = counts(topo.database_url)
    assert [s for s, _ in events] == ["closed"] and n_assessments == 0  # nothing of it
    assert n_chunks == report.chunks

    url = serve(topo, "serve-2", tmp_path)
    wait_for(
        lambda: assessed_once(url, "ft-01"),
        "the assessment after the restart",
        ASSESS_TIMEOUT_S,
        topo,
    )
    time.sleep(1.5)
    events, n_assessments, _ = counts(topo.database_url)
    assert [s for s, _ in events] == ["assessed"] and n_assessments == 1
