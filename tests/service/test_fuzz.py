"""Fuzz: 10^5 broken payloads at the zenoh ingest path and the HTTP decoders, none stored.

Every payload is built to be invalid (random bytes, truncated frames, NaN/inf samples,
stamps that step back, corrupted header fields, trailing bytes), sent with a VALID token
on the right key so that it reaches past authentication into the frame checks. The zenoh
subscriber's :class:`service.transport.base.Ingestor` must refuse every one without raising,
and nothing may be stored. The HTTP ingest endpoint runs the same binary and JSON decoders
(:func:`protocol.wire.decode_frames`, :func:`protocol.wire.decode_json_chunks`): 10^5 through
the decoders directly, and 2,000 through the endpoint itself (an HTTP round trip costs ~1 ms,
10^5 would take minutes in CI).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from sqlalchemy import func, select

from protocol import wire
from protocol.errors import ServiceError
from protocol.keys import device_key
from service.store.buildings import register_building
from service.store.db import session_scope
from service.store.devices import register_device
from service.store.models import Chunk, NoiseProfile
from service.store.transactions import unit_of_work
from service.transport.base import Ingestor
from tests.service.helpers import BUILDING, bearer, device_doc, make_frame

N_PAYLOADS = 100_000
N_HTTP = 2_000
DEVICE = "b17-f1-p01"
KINDS = ("random", "truncated", "nonfinite", "backwards", "header", "trailing")


def broken_payload(rng: np.random.Generator, kind: str) -> bytes:
    """One payload of the given kind, invalid by construction."""
    if kind == "random":
        data = rng.bytes(int(rng.integers(0, 200)))
        return b"XX" + data if data[:4] == wire.MAGIC else data
    frame = make_frame(DEVICE, int(rng.integers(0, 50)), n=int(rng.integers(2, 60)))
    raw = bytearray(wire.encode_frame(frame))
    if kind == "truncated":
        return bytes(raw[: int(rng.integers(0, len(raw)))])
    if kind == "trailing":
        return bytes(raw) + rng.bytes(int(rng.integers(1, 30)))
    n = frame.n
    id_len = len(DEVICE.encode())
    stamps_at = wire.HEADER.size + id_len
    samples_at = stamps_at + 8 * n
    if kind == "nonfinite":
        k = int(rng.integers(0, 3 * n))
        bad = rng.choice([np.nan, np.inf, -np.inf])
        raw[samples_at + 4 * k : samples_at + 4 * k + 4] = np.float32(bad).tobytes()
        return bytes(raw)
    if kind == "backwards":
        k = int(rng.integers(1, n))
        stamps = np.frombuffer(bytes(raw[stamps_at:samples_at]), dtype="<i8").copy()
        stamps[k] = stamps[k - 1] - int(rng.integers(0, 10**9))
        raw[stamps_at:samples_at] = stamps.tobytes()
        return bytes(raw)
    # header: a field that no valid frame has (version, reserved, kind, or n/id_len too big)
    field = int(rng.integers(0, 4))
    if field == 0:
        raw[4] = int(rng.integers(2, 256))  # version
    elif field == 1:
        raw[6:8] = int(rng.integers(1, 2**16)).to_bytes(2, "little")  # reserved
    elif field == 2:
        raw[5] = int(rng.choice([0, *range(3, 256)]))  # kind
    else:
        raw[16:20] = (n + int(rng.integers(1, 10**6))).to_bytes(4, "little")  # n
    return bytes(raw)


def stored_rows(sessions) -> int:
    with session_scope(sessions) as session:
        chunks = session.scalar(select(func.count()).select_from(Chunk))
        noise = session.scalar(select(func.count()).select_from(NoiseProfile))
    return int(chunks) + int(noise)


@pytest.fixture
def token(sessions):
    with session_scope(sessions) as session, unit_of_work(session):
        register_building(session, BUILDING)
        _, token, _ = register_device(session, device_doc(DEVICE, 1))
    return token


@pytest.mark.parametrize("db_backend", ["sqlite"], indirect=True)
def test_zenoh_ingest_refuses_every_broken_payload(sessions, settings, token):
    announced = []
    ingestor = Ingestor(sessions, settings, notify=lambda _device, frames: announced.extend(frames))
    rng = np.random.default_rng(2026)
    keys = {what: device_key("b17", 1, DEVICE, what) for what in ("chunk", "noise")}
    refused: dict[str, int] = dict.fromkeys(KINDS, 0)
    for i in range(N_PAYLOADS):
        kind = KINDS[i % len(KINDS)]
        outcome = ingestor.handle(
            keys["chunk" if i % 7 else "noise"], broken_payload(rng, kind), token
        )
        assert isinstance(outcome.error, ServiceError), (kind, outcome)
        assert 400 <= outcome.error.status_code < 500
        refused[kind] += 1
    assert sum(refused.values()) == N_PAYLOADS
    assert stored_rows(sessions) == 0 and announced == []
    # the same path does store a valid frame: the refusals are the payloads' fault
    good = ingestor.handle(keys["chunk"], wire.encode_frame(make_frame(DEVICE, 0)), token)
    assert good.error is None and stored_rows(sessions) == 1 and len(announced) == 1


def test_http_decoders_refuse_every_broken_body():
    rng = np.random.default_rng(7)
    for i in range(N_PAYLOADS):
        body = broken_payload(rng, KINDS[i % len(KINDS)])
        with pytest.raises(ServiceError):
            wire.decode_frames(body)
        if i % 10 == 0:  # JSON bodies: broken documents and broken values
            doc = {"chunks": [{"device_id": DEVICE, "seq": i, "time_ns": [1, 0], "acc_m_s2": []}]}
            text = json.dumps(doc) if i % 20 else body.decode("latin-1")
            with pytest.raises(ServiceError):
                wire.decode_json_chunks(text.encode())


@pytest.mark.parametrize("db_backend", ["sqlite"], indirect=True)
def test_http_ingest_refuses_broken_bodies_with_4xx(client, sessions, token):
    rng = np.random.default_rng(11)
    for i in range(N_HTTP):
        body = broken_payload(rng, KINDS[i % len(KINDS)])
        r = client.post(
            "/v1/ingest/chunks",
            content=body,
            headers={**bearer(token), "Content-Type": wire.MEDIA_TYPE},
        )
        assert 400 <= r.status_code < 500, (i, r.status_code, r.text[:200])
        assert "detail" in r.json()
    assert stored_rows(sessions) == 0
