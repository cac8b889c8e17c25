"""Group commit of HTTP ingest: concurrent requests in one transaction, each answered after
it with its own outcome; the database down fails the whole group with 503; a close drains.

The HTTP tests run the app under uvicorn (real concurrent requests) and hold the committer
thread inside its first commit (an engine ``commit`` hook), so that the requests sent
meanwhile queue up and form the next group. The committer's own tests hold it in its
``notify`` (after a commit) instead.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
from sqlalchemy import event

from protocol import wire
from service.errors import Forbidden
from service.store.buildings import register_building
from service.store.chunks import chunks_in_range
from service.store.db import session_scope
from service.store.devices import register_device
from service.store.group_commit import THREAD_NAME, GroupCommitter
from service.store.transactions import unit_of_work
from tests.service.helpers import BUILDING, bearer, device_doc, make_frame, register
from tests.service.live_server import LiveServer

A, B = "b17-f1-p01", "b17-f2-p01"
WAIT_S = 30.0
"""Hang guard of every wait (never reached when the code works)."""


class CommitGate:
    """Counts the committer thread's commits and, while ``hold``, holds the first one."""

    def __init__(self, engine, *, hold: bool) -> None:
        self.engine = engine
        self.commits = 0
        self.held = threading.Event()
        self.opened = threading.Event()
        if not hold:
            self.opened.set()
        event.listen(engine, "commit", self._commit)

    def _commit(self, _conn) -> None:
        if threading.current_thread().name != THREAD_NAME:
            return
        self.commits += 1
        if not self.opened.is_set():
            self.held.set()
            self.opened.wait(WAIT_S)

    def wait_held(self) -> None:
        assert self.held.wait(WAIT_S), "the committer never reached its commit"

    def open(self) -> None:
        self.opened.set()

    def remove(self) -> None:
        self.opened.set()
        event.remove(self.engine, "commit", self._commit)


@pytest.fixture
def gate(db):
    gate = CommitGate(db, hold=True)
    yield gate
    gate.remove()


@pytest.fixture
def counter(db):
    gate = CommitGate(db, hold=False)
    yield gate
    gate.remove()


class Submissions:
    """Wraps the committer's ``submit``: the test waits until a request is queued."""

    def __init__(self, committer: GroupCommitter, monkeypatch) -> None:
        self.n = 0
        self._cond = threading.Condition()
        submit = committer.submit

        def counted(device, frames):
            future = submit(device, frames)
            with self._cond:
                self.n += 1
                self._cond.notify_all()
            return future

        monkeypatch.setattr(committer, "submit", counted)

    def wait_for(self, n: int) -> None:
        with self._cond:
            assert self._cond.wait_for(lambda: self.n >= n, WAIT_S), f"{self.n} of {n} queued"


@pytest.fixture
def live(app):
    server = LiveServer(app)
    yield server
    server.stop()


@pytest.fixture
def http(live):
    with httpx.Client(base_url=live.url, timeout=WAIT_S) as client:
        yield client


@pytest.fixture
def pool():
    with ThreadPoolExecutor(8) as executor:
        yield executor


def post(client: httpx.Client, token: str, frames) -> httpx.Response:
    return client.post(
        "/v1/ingest/chunks",
        content=wire.encode_frames(frames),
        headers={**bearer(token), "Content-Type": wire.MEDIA_TYPE},
    )


def stored(sessions, device_id: str) -> dict[int, str]:
    """``{seq: payload sha256}`` of the device's stored chunks."""
    with session_scope(sessions) as session:
        return {c.seq: c.payload_sha256 for c in chunks_in_range(session, device_id)}


def outcome(response: httpx.Response) -> tuple[list[int], list[int], list[int]]:
    assert response.status_code == 200, response.text
    doc = response.json()
    return doc["accepted"], doc["duplicate"], [r["seq"] for r in doc["rejected"]]


# ----------------------------------------------------------------------------- over HTTP


def test_concurrent_requests_are_committed_together_each_with_its_own_outcome(
    app, http, pool, gate, sessions, monkeypatch
):
    tokens = register(http, A, B)
    seen = []
    app.state.listeners.append(
        lambda d, frames: seen.append((d.device_id, [f.seq for f in frames]))
    )
    queued = Submissions(app.state.group_commit, monkeypatch)
    forged = make_frame(A, 3, seed=99)
    first = pool.submit(post, http, tokens[A], [make_frame(A, 0), make_frame(A, 1)])
    gate.wait_held()  # the first request's group is inside its commit
    # queued one after the other while it commits: one group, in this order
    requests = [
        (A, [make_frame(A, 1), make_frame(A, 2)]),  # 1 committed by the first group
        (A, [make_frame(A, 2), make_frame(A, 3)]),  # 2 is the previous request's, same payload
        (A, [forged, make_frame(A, 4)]),  # 3 is the previous request's, another payload
        (B, [make_frame(B, 0)]),
    ]
    answers = []
    for i, (device, frames) in enumerate(requests):
        answers.append(pool.submit(post, http, tokens[device], frames))
        queued.wait_for(2 + i)
    assert not any(a.done() for a in [first, *answers])  # nothing answered before its commit
    gate.open()
    assert outcome(first.result(WAIT_S)) == ([0, 1], [], [])
    assert [outcome(a.result(WAIT_S)) for a in answers] == [
        ([2], [1], []),
        ([3], [2], []),
        ([4], [], [3]),
        ([0], [], []),
    ]
    assert "different payload" in answers[2].result().json()["rejected"][0]["reason"]
    assert gate.commits == 2  # the first request's transaction, then one for the other four
    assert stored(sessions, A) == {s: make_frame(A, s).payload_sha256() for s in range(5)}
    assert stored(sessions, B) == {0: make_frame(B, 0).payload_sha256()}
    assert seen == [(A, [0, 1]), (A, [2]), (A, [3]), (A, [4]), (B, [0])]


def test_a_request_is_answered_only_after_its_commit(http, pool, gate, sessions):
    tokens = register(http, A)
    answer = pool.submit(post, http, tokens[A], [make_frame(A, 0)])
    gate.wait_held()
    # the commit is under way and not done: no answer, and nothing another session can read
    with pytest.raises(TimeoutError):
        answer.result(timeout=0.5)
    assert stored(sessions, A) == {}
    gate.open()
    assert outcome(answer.result(WAIT_S)) == ([0], [], [])
    assert stored(sessions, A) == {0: make_frame(A, 0).payload_sha256()}


def test_the_database_down_answers_503_to_every_request_of_the_group(
    app, db, http, pool, gate, sessions, monkeypatch
):
    tokens = register(http, A, B)
    queued = Submissions(app.state.group_commit, monkeypatch)
    first = pool.submit(post, http, tokens[A], [make_frame(A, 0)])
    gate.wait_held()
    down = threading.Event()

    def outage(_conn, _cursor, statement, *_args):
        if down.is_set() and threading.current_thread().name == THREAD_NAME:
            raise db.dialect.loaded_dbapi.OperationalError("injected outage")

    event.listen(db, "before_cursor_execute", outage)
    try:
        down.set()  # from the next group on: the first one has sent all its statements
        group = [
            pool.submit(post, http, tokens[A], [make_frame(A, 1), make_frame(A, 2)]),
            pool.submit(post, http, tokens[B], [make_frame(B, 0)]),
        ]
        queued.wait_for(3)
        gate.open()
        assert outcome(first.result(WAIT_S)) == ([0], [], [])
        for answer in group:
            response = answer.result(WAIT_S)
            assert response.status_code == 503, response.text
            assert response.json()["code"] == "unavailable"
            assert "database" in response.json()["detail"]
            assert response.headers["Retry-After"]
        assert stored(sessions, A).keys() == {0} and stored(sessions, B) == {}
        down.clear()
        # the senders' resends, once the database is back
        assert outcome(post(http, tokens[A], [make_frame(A, s) for s in range(3)])) == (
            [1, 2],
            [0],
            [],
        )
        assert outcome(post(http, tokens[B], [make_frame(B, 0)])) == ([0], [], [])
    finally:
        event.remove(db, "before_cursor_execute", outage)
    assert gate.commits == 3  # the first group's, none for the failed one, the two resends


def test_a_bad_request_is_refused_before_it_is_queued(app, http, sessions, monkeypatch):
    tokens = register(http, A, B)
    queued = Submissions(app.state.group_commit, monkeypatch)
    r = post(http, tokens[A], [make_frame(B, 0)])  # another device's chunk
    assert r.status_code == 403 and r.json()["code"] == "device_mismatch"
    r = post(http, "not-a-token", [make_frame(A, 0)])
    assert r.status_code == 401
    assert queued.n == 0 and stored(sessions, A) == {} and stored(sessions, B) == {}


# ----------------------------------------------------------------------------- the committer


class HeldNotify:
    """An ingest listener that holds the committer after its first commit until opened."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, list[int]]] = []
        self.held = threading.Event()
        self.opened = threading.Event()

    def __call__(self, device, frames) -> None:
        self.calls.append((device.device_id, [f.seq for f in frames]))
        self.held.set()
        self.opened.wait(WAIT_S)

    def wait_held(self) -> None:
        assert self.held.wait(WAIT_S), "the committer never told the listener"


@pytest.fixture
def devices(sessions):
    with session_scope(sessions) as session, unit_of_work(session):
        register_building(session, BUILDING)
        return {
            d: register_device(session, device_doc(d, floor))[0] for d, floor in ((A, 1), (B, 2))
        }


@pytest.fixture
def held():
    notify = HeldNotify()
    yield notify
    notify.opened.set()


@pytest.fixture
def committer(sessions, held):
    committer = GroupCommitter(sessions, held)
    yield committer
    held.opened.set()
    committer.close()


def test_a_failure_not_of_the_database_is_retried_request_by_request(
    committer, held, devices, counter, sessions
):
    first = committer.submit(devices[A], [make_frame(A, 0)])
    held.wait_held()
    good_a = committer.submit(devices[A], [make_frame(A, 1)])
    bad = committer.submit(devices[A], [make_frame(B, 5)])  # fails the group's store
    good_b = committer.submit(devices[B], [make_frame(B, 0)])
    held.opened.set()
    assert first.result(WAIT_S).accepted == [0]
    assert good_a.result(WAIT_S).accepted == [1]
    assert isinstance(bad.exception(WAIT_S), Forbidden)
    assert good_b.result(WAIT_S).accepted == [0]
    assert stored(sessions, A).keys() == {0, 1} and stored(sessions, B).keys() == {0}
    assert counter.commits == 3  # the first group, then the two good requests alone


def test_close_drains_the_queue_and_a_later_request_starts_again(
    committer, held, devices, counter, sessions
):
    committer.submit(devices[A], [make_frame(A, 0)])
    held.wait_held()
    waiting = [committer.submit(devices[A], [make_frame(A, s)]) for s in (1, 2)]
    waiting.append(committer.submit(devices[B], [make_frame(B, 0)]))
    closing = threading.Thread(target=committer.close)
    closing.start()
    held.opened.set()
    closing.join(WAIT_S)
    assert not closing.is_alive()
    assert all(f.done() for f in waiting)  # resolved before close returned
    assert [f.result().accepted for f in waiting] == [[1], [2], [0]]
    assert counter.commits == 2
    assert committer.submit(devices[A], [make_frame(A, 3)]).result(WAIT_S).accepted == [3]
    assert stored(sessions, A).keys() == {0, 1, 2, 3}


def test_a_request_cancelled_while_queued_is_not_stored(committer, held, devices, sessions):
    committer.submit(devices[A], [make_frame(A, 0)])
    held.wait_held()
    gone = committer.submit(devices[A], [make_frame(A, 1)])
    kept = committer.submit(devices[A], [make_frame(A, 2)])
    assert gone.cancel()
    held.opened.set()
    assert kept.result(WAIT_S).accepted == [2]
    assert stored(sessions, A).keys() == {0, 2}


def test_a_group_holds_whole_requests_up_to_max_chunks(held, devices, counter, sessions):
    committer = GroupCommitter(sessions, held, max_chunks=4)
    try:
        committer.submit(devices[A], [make_frame(A, 0)])
        held.wait_held()
        futures = [
            committer.submit(devices[A], [make_frame(A, s), make_frame(A, s + 1)])
            for s in (1, 3, 5)
        ]
        held.opened.set()
        assert [f.result(WAIT_S).accepted for f in futures] == [[1, 2], [3, 4], [5, 6]]
    finally:
        held.opened.set()
        committer.close()
    assert counter.commits == 3  # the first; requests 1 and 2 (4 chunks); request 3


def test_max_chunks_must_be_positive(sessions):
    with pytest.raises(ValueError, match="max_chunks"):
        GroupCommitter(sessions, lambda d, f: None, max_chunks=0)
