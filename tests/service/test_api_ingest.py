"""HTTP ingest: storage once per (device, seq), auth, size limits, and bad input stores nothing."""

from __future__ import annotations

import asyncio
import hashlib
import json
from datetime import UTC, datetime

import numpy as np
import pytest
from sqlalchemy import func, select

from protocol import wire
from service.api.app import BodySizeLimit
from service.store import sql
from service.store.chunks import chunks_in_range, stored_seqs
from service.store.models import Chunk, NoiseProfile
from service.store.noise import latest_noise_profile
from service.store.transactions import commit_chunks
from tests.service.helpers import T0_NS, bearer, make_frame, register

A, B = "b17-f1-p01", "b17-f2-p01"
FRAMES = {"Content-Type": wire.MEDIA_TYPE}
JSON = {"Content-Type": "application/json"}


@pytest.fixture
def tokens(client):
    return register(client, A, B)


def post_frames(client, token, frames, path="/v1/ingest/chunks"):
    return client.post(
        path, content=wire.encode_frames(frames), headers={**bearer(token), **FRAMES}
    )


def post_json(client, token, frames):
    return client.post(
        "/v1/ingest/chunks",
        content=wire.encode_json_chunks(frames),
        headers={**bearer(token), **JSON},
    )


def n_chunks(sessions) -> int:
    with sessions() as session:
        return session.scalar(select(func.count()).select_from(Chunk))


def stored(sessions, device_id):
    with sessions() as session:
        return chunks_in_range(session, device_id)


@pytest.mark.parametrize("form", ["binary", "json"])
def test_chunks_are_stored_as_sent(client, sessions, tokens, form):
    frames = [make_frame(A, s, n=40) for s in range(3)]
    post = post_frames if form == "binary" else post_json
    r = post(client, tokens[A], frames)
    assert r.status_code == 200, r.text
    assert r.json() == {"device_id": A, "accepted": [0, 1, 2], "duplicate": [], "rejected": []}
    rows = stored(sessions, A)
    assert [c.seq for c in rows] == [0, 1, 2]
    for row, frame in zip(rows, frames, strict=True):
        time_ns, acc = wire.decode_payload(row.payload, row.n_samples)
        assert np.array_equal(time_ns, frame.time_ns)
        assert np.array_equal(acc, frame.acc_m_s2)
        assert (row.t_first_ns, row.t_last_ns) == (int(frame.time_ns[0]), int(frame.time_ns[-1]))


def test_a_batch_is_stored_column_for_column_as_the_orm_reads_it(sessions, tokens, monkeypatch):
    # the store writes rows with the driver's own multi-row INSERTs: what the ORM reads back,
    # and what a query on received_at finds, must be what it was given; three statements here
    monkeypatch.setattr(sql, "ROWS_PER_INSERT", 4)
    frames = {A: [make_frame(A, s, n=20) for s in range(7)], B: [make_frame(B, 3, n=30)]}
    when = datetime(2027, 1, 2, 3, 4, 5, 678901, tzinfo=UTC)
    with sessions() as session:
        reports = commit_chunks(session, frames, received_at=when)
    assert {d: r.accepted for d, r in reports.items()} == {A: list(range(7)), B: [3]}
    with sessions() as session:
        rows = session.scalars(
            select(Chunk).where(Chunk.received_at == when).order_by(Chunk.device_id, Chunk.seq)
        ).all()
    sent = [*frames[A], *frames[B]]
    assert [(r.device_id, r.seq) for r in rows] == [(f.device_id, f.seq) for f in sent]
    for row, frame in zip(rows, sent, strict=True):
        assert row.received_at == when
        assert (row.t_first_ns, row.t_last_ns, row.n_samples) == (
            int(frame.time_ns[0]),
            int(frame.time_ns[-1]),
            frame.n,
        )
        assert row.payload == frame.payload()
        assert row.payload_sha256 == hashlib.sha256(row.payload).hexdigest()


def test_resend_is_a_duplicate_and_a_changed_payload_is_rejected(client, sessions, tokens):
    first = make_frame(A, 7, seed=1)
    assert post_frames(client, tokens[A], [first]).json()["accepted"] == [7]
    # the same chunk in the other form is the same chunk
    r = post_json(client, tokens[A], [first])
    assert r.json() == {"device_id": A, "accepted": [], "duplicate": [7], "rejected": []}
    forged = make_frame(A, 7, seed=2)
    r = post_frames(client, tokens[A], [forged, make_frame(A, 8)])
    assert r.status_code == 200
    body = r.json()
    assert body["accepted"] == [8]
    assert [x["seq"] for x in body["rejected"]] == [7]
    assert "different payload" in body["rejected"][0]["reason"]
    [row] = [c for c in stored(sessions, A) if c.seq == 7]
    assert row.payload == first.payload()  # never overwritten


def test_repeated_seq_inside_one_request(client, sessions, tokens):
    chunk = make_frame(A, 3)
    r = post_frames(client, tokens[A], [chunk, chunk, make_frame(A, 3, seed=9)])
    assert r.json()["accepted"] == [3]
    assert r.json()["duplicate"] == [3]
    assert [x["seq"] for x in r.json()["rejected"]] == [3]
    assert n_chunks(sessions) == 1


def test_out_of_order_seqs_are_accepted(client, sessions, tokens):
    frames = {s: make_frame(A, s) for s in range(6)}
    assert post_frames(client, tokens[A], [frames[5], frames[2]]).json()["accepted"] == [5, 2]
    assert post_json(client, tokens[A], [frames[4], frames[0]]).json()["accepted"] == [4, 0]
    assert post_frames(client, tokens[A], [frames[3], frames[1]]).json()["accepted"] == [3, 1]
    rows = stored(sessions, A)
    assert [c.seq for c in rows] == list(range(6))
    with sessions() as session:
        assert stored_seqs(session, A) == list(range(6))
        # a time window picks the overlapping chunks only (50 samples at 200 Hz = 250 ms each)
        window = chunks_in_range(session, A, T0_NS + 300_000_000, T0_NS + 600_000_000)
        assert [c.seq for c in window] == [1, 2]


def test_listeners_see_new_chunks_once(app, client, tokens):
    seen = []
    app.state.listeners.append(lambda device, frames: seen.append((device.device_id, frames)))
    post_frames(client, tokens[A], [make_frame(A, 0), make_frame(A, 1)])
    post_frames(client, tokens[A], [make_frame(A, 1), make_frame(A, 2)])
    assert [(d, [f.seq for f in fs]) for d, fs in seen] == [(A, [0, 1]), (A, [2])]


def test_a_failing_listener_does_not_change_the_answer(app, client, sessions, tokens):
    def broken(device, frames):
        raise RuntimeError("worker queue full")

    app.state.listeners.append(broken)
    assert post_frames(client, tokens[A], [make_frame(A, 0)]).status_code == 200
    assert n_chunks(sessions) == 1


# --------------------------------------------------------------------------- auth


@pytest.mark.parametrize(
    ("headers", "code"),
    [
        ({}, "unauthorized"),
        ({"Authorization": "Basic dXNlcjpwYXNz"}, "unauthorized"),
        (bearer("not-a-token-anyone-issued"), "invalid_token"),
    ],
)
def test_missing_or_unknown_token_is_401(client, sessions, tokens, headers, code):
    r = client.post(
        "/v1/ingest/chunks",
        content=wire.encode_frames([make_frame(A, 0)]),
        headers={**headers, **FRAMES},
    )
    assert r.status_code == 401
    assert r.json()["code"] == code
    assert r.headers["WWW-Authenticate"] == "Bearer"
    assert n_chunks(sessions) == 0


def test_another_devices_data_is_403(client, sessions, tokens):
    r = post_frames(client, tokens[A], [make_frame(B, 0)])
    assert r.status_code == 403
    assert r.json()["code"] == "device_mismatch"
    # one foreign chunk refuses the whole batch
    r = post_json(client, tokens[A], [make_frame(A, 0), make_frame(B, 1)])
    assert r.status_code == 403
    # an unregistered device id with a valid token is still another device
    assert post_frames(client, tokens[A], [make_frame("b17-f3-p09", 0)]).status_code == 403
    assert n_chunks(sessions) == 0


# --------------------------------------------------------------------------- bad input


def _batch(**change) -> bytes:
    doc = wire.frame_to_json(make_frame(A, 1, n=3))
    doc.update(change)
    return json.dumps({"chunks": [wire.frame_to_json(make_frame(A, 0)), doc]}).encode()


def _binary_with_nan() -> bytes:
    acc = make_frame(A, 1).acc_m_s2.copy()
    good = wire.encode_frame(make_frame(A, 0))
    bad = bytearray(wire.encode_frame(make_frame(A, 1)))
    samples_at = len(bad) - acc.nbytes
    bad[samples_at + 4 : samples_at + 8] = np.float32(np.inf).tobytes()
    return good + bytes(bad)


SENTINEL = [[0.0, 1.25, 9.5]] * 3
"""Samples with a number (1.25) that no make_frame sample prints, to replace by NaN."""
NOW_NS = 1_800_000_000 * 10**9  # 2027-01-15: the server clock of the skew cases


@pytest.mark.parametrize(
    ("body", "content_type", "status", "code"),
    [
        (_batch(acc_m_s2=SENTINEL).replace(b"1.25", b"NaN", 1), JSON, 422, "non_finite_sample"),
        (_batch(acc_m_s2=SENTINEL).replace(b"1.25", b"-Infinity"), JSON, 422, "non_finite_sample"),
        (_binary_with_nan(), FRAMES, 422, "non_finite_sample"),
        (_batch(time_ns=[T0_NS, T0_NS + 10, T0_NS + 5]), JSON, 422, "stamps_not_increasing"),
        (_batch(time_ns=[T0_NS, T0_NS + 10]), JSON, 422, "axis_length_mismatch"),
        (_batch(seq="1"), JSON, 422, "invalid_input"),
        (_batch(acc_m_s2=[[0, 0, True]] * 3), JSON, 422, "invalid_input"),
        (_batch(extra_field=1), JSON, 422, "invalid_input"),
        (_batch(time_ns=[-3, -2, -1]), JSON, 422, "timestamp_out_of_range"),
        (
            _batch(time_ns=[NOW_NS + 10**12, NOW_NS + 10**12 + 1, NOW_NS + 10**12 + 2]),
            JSON,
            422,
            "timestamp_out_of_range",
        ),
        (b'{"chunks": [', JSON, 400, "invalid_json"),
        (wire.encode_frame(make_frame(A, 0))[:-3], FRAMES, 400, "truncated_frame"),
        (wire.encode_frame(make_frame(A, 0, kind=wire.FrameKind.NOISE)), FRAMES, 422, "bad_kind"),
        (_batch(), {"Content-Type": "text/csv"}, 415, "unsupported_media_type"),
        (_batch(), {}, 415, "unsupported_media_type"),
    ],
)
def test_bad_input_is_4xx_and_stores_nothing(
    app, client, sessions, tokens, body, content_type, status, code
):
    from service.api.deps import get_now_ns

    app.dependency_overrides[get_now_ns] = lambda: NOW_NS
    r = client.post(
        "/v1/ingest/chunks", content=body, headers={**bearer(tokens[A]), **content_type}
    )
    assert r.status_code == status, r.text
    assert r.json()["code"] == code
    assert "detail" in r.json()
    assert n_chunks(sessions) == 0


def test_limits_from_settings(app, client, sessions, tokens, settings):
    app.state.settings = settings.model_copy(
        update={"max_samples_per_chunk": 49, "max_chunks_per_request": 2}
    )
    r = post_frames(client, tokens[A], [make_frame(A, 0, n=50)])
    assert (r.status_code, r.json()["code"]) == (422, "too_many_samples")
    r = post_json(client, tokens[A], [make_frame(A, 0, n=50)])
    assert (r.status_code, r.json()["code"]) == (422, "too_many_samples")
    r = post_frames(client, tokens[A], [make_frame(A, s, n=10) for s in range(3)])
    assert (r.status_code, r.json()["code"]) == (422, "too_many_chunks")
    r = post_json(client, tokens[A], [make_frame(A, s, n=10) for s in range(3)])
    assert (r.status_code, r.json()["code"]) == (422, "too_many_chunks")
    assert n_chunks(sessions) == 0
    assert (
        post_frames(client, tokens[A], [make_frame(A, s, n=49) for s in range(2)]).status_code
        == 200
    )


def test_future_skew_check_can_be_disabled(app, client, sessions, tokens, settings):
    from service.api.deps import get_now_ns

    app.dependency_overrides[get_now_ns] = lambda: T0_NS - 10**15  # 11 days before the data
    assert post_frames(client, tokens[A], [make_frame(A, 0)]).status_code == 422
    app.state.settings = settings.model_copy(update={"max_future_skew_s": None})
    assert post_frames(client, tokens[A], [make_frame(A, 0)]).status_code == 200


# --------------------------------------------------------------------------- body size


def test_oversized_body_is_413_by_content_length(client, sessions, tokens, settings):
    size = settings.max_request_bytes + 1
    r = client.post(
        "/v1/ingest/chunks", content=b"\0" * size, headers={**bearer(tokens[A]), **FRAMES}
    )
    assert r.status_code == 413
    assert r.json()["code"] == "body_too_large"
    assert n_chunks(sessions) == 0


def test_oversized_streamed_body_is_413_after_the_limit(client, sessions, tokens, settings):
    # a chunked upload (no Content-Length): counted as it streams
    def parts():
        for _ in range(settings.max_request_bytes // 4096 + 2):
            yield b"\0" * 4096

    r = client.post("/v1/ingest/chunks", content=parts(), headers={**bearer(tokens[A]), **FRAMES})
    assert r.status_code == 413
    assert n_chunks(sessions) == 0


def test_body_limit_stops_reading_at_the_limit():
    calls = {"app": 0, "received": 0}

    async def app(scope, receive, send):
        calls["app"] += 1

    async def receive():
        calls["received"] += 1
        return {"type": "http.request", "body": b"x" * 100, "more_body": True}  # endless

    sent = []

    async def send(message):
        sent.append(message)

    scope = {"type": "http", "headers": []}
    asyncio.run(BodySizeLimit(app, max_bytes=1000)(scope, receive, send))
    assert calls == {"app": 0, "received": 11}  # 1100 bytes read, then refused
    assert sent[0]["status"] == 413
    assert json.loads(sent[1]["body"])["code"] == "body_too_large"


def test_body_under_the_limit_reaches_the_app_whole():
    seen = []

    async def app(scope, receive, send):
        seen.append(await receive())

    parts = [b"ab", b"cd", b""]

    async def receive():
        body = parts.pop(0)
        return {"type": "http.request", "body": body, "more_body": bool(parts)}

    async def send(message):
        raise AssertionError("nothing to send")

    asyncio.run(BodySizeLimit(app, max_bytes=4)({"type": "http", "headers": []}, receive, send))
    assert seen == [{"type": "http.request", "body": b"abcd", "more_body": False}]


# --------------------------------------------------------------------------- noise


@pytest.mark.parametrize("form", ["binary", "json"])
def test_noise_window_is_stored_with_its_statistics(client, sessions, tokens, form):
    frame = make_frame(A, 0, n=400, fs_hz=100.0, kind=wire.FrameKind.NOISE)
    if form == "binary":
        body, headers = wire.encode_frame(frame), FRAMES
    else:
        body, headers = wire.encode_json_noise(frame), JSON
    r = client.post("/v1/ingest/noise", content=body, headers={**bearer(tokens[A]), **headers})
    assert r.status_code == 201, r.text
    out = r.json()
    acc = frame.acc_m_s2.astype(np.float64)
    assert out["n_samples"] == 400
    assert out["fs_hz"] == pytest.approx(100.0, rel=1e-12)  # 399 steps of exactly 10 ms
    np.testing.assert_allclose(out["mean_m_s2"], acc.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(out["std_m_s2"], acc.std(axis=0, ddof=1), rtol=1e-12)
    with sessions() as session:
        profile = latest_noise_profile(session, A)
        assert profile.id == out["noise_profile_id"]
        assert profile.payload == frame.payload()
        assert latest_noise_profile(session, B) is None


def test_newest_noise_window_is_the_profile(client, sessions, tokens):
    for seed in (1, 2):
        frame = make_frame(A, 0, kind=wire.FrameKind.NOISE, seed=seed)
        r = client.post(
            "/v1/ingest/noise",
            content=wire.encode_frame(frame),
            headers={**bearer(tokens[A]), **FRAMES},
        )
        assert r.status_code == 201
    with sessions() as session:
        assert latest_noise_profile(session, A).id == r.json()["noise_profile_id"]


@pytest.mark.parametrize(
    ("frame", "status", "code"),
    [
        (make_frame(A, 0), 422, "bad_kind"),  # a chunk frame
        (make_frame(A, 0, n=1, kind=wire.FrameKind.NOISE), 422, "noise_too_short"),
        (make_frame(B, 0, kind=wire.FrameKind.NOISE), 403, "device_mismatch"),
    ],
)
def test_bad_noise_stores_nothing(client, sessions, tokens, frame, status, code):
    r = client.post(
        "/v1/ingest/noise",
        content=wire.encode_frame(frame),
        headers={**bearer(tokens[A]), **FRAMES},
    )
    assert (r.status_code, r.json()["code"]) == (status, code)
    with sessions() as session:
        assert session.scalar(select(func.count()).select_from(NoiseProfile)) == 0


def test_noise_json_needs_two_samples_and_no_extras(client, tokens):
    doc = wire.frame_to_json(make_frame(A, 0, n=1, kind=wire.FrameKind.NOISE))
    r = client.post("/v1/ingest/noise", json=doc, headers=bearer(tokens[A]))
    assert r.status_code == 422
    doc = wire.frame_to_json(make_frame(A, 0, kind=wire.FrameKind.NOISE)) | {"fs_hz": 200.0}
    r = client.post("/v1/ingest/noise", json=doc, headers=bearer(tokens[A]))
    assert r.status_code == 422


def test_a_concurrent_insert_of_the_same_seq_is_resolved(sessions, tokens, monkeypatch):
    # another writer stores seq 4 between this request's read and its write (an INSERT
    # on SQLite, a binary COPY on PostgreSQL: the write itself is wrapped)
    frame, forged = make_frame(A, 4), make_frame(A, 5)
    other = sessions()
    raced = []
    write = sql.insert_rows

    def race(session, table, columns, rows):
        if table == "chunks" and not raced:
            raced.append(True)
            commit_chunks(other, {A: [frame, make_frame(A, 5, seed=99)]})
        write(session, table, columns, rows)

    monkeypatch.setattr(sql, "insert_rows", race)
    with sessions() as session:
        report = commit_chunks(session, {A: [frame, forged]})[A]
    other.close()
    assert raced
    assert report.accepted == []
    assert report.duplicate == [4]
    assert [r.seq for r in report.rejected] == [5]  # the other writer's seq 5 is kept
    assert n_chunks(sessions) == 2
