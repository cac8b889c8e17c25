"""Loopback zenoh: a service peer listening on tcp/127.0.0.1:<free port>, multicast scouting off.

A phone peer publishes frames with its token as the attachment: a good token
is stored (and heard by the listeners), a bad token, another device's token
or a key that is not the token's device is stored nowhere, and the ``status``
queryable answers only the device's own token.
"""

from __future__ import annotations

import json
import logging
import time

import pytest
from sqlalchemy.exc import OperationalError

from protocol import wire
from protocol.keys import device_key
from protocol.senders import DeliveryError, DeviceRef
from protocol.zenoh_sender import ZenohSender, zenoh_config
from service.demo import free_port
from service.ratelimit import RateLimiter
from service.store.buildings import register_building
from service.store.chunks import stored_seqs
from service.store.db import make_engine, make_sessionmaker, session_scope
from service.store.devices import register_device
from service.store.transactions import unit_of_work
from service.transport import Ingestor, base
from service.transport.zenoh_transport import ZenohTransport
from tests.service.helpers import BUILDING, device_doc, make_frame

WAIT_S = 10.0


@pytest.fixture
def loopback(settings, sessions):
    with session_scope(sessions) as session, unit_of_work(session):
        register_building(session, BUILDING)
        tokens = {}
        for device_id, floor in (("b17-f1-p01", 1), ("b17-f2-p02", 2)):
            _, tokens[device_id], _ = register_device(session, device_doc(device_id, floor))
    heard = []
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    service = ZenohTransport(
        Ingestor(sessions, settings, lambda device, frames: heard.extend(frames)),
        zenoh_config(listen=[endpoint], connect=[], multicast_scouting=False),
    )
    service.start()
    phone = ZenohSender([endpoint])
    yield phone, tokens, heard, sessions
    phone.close()
    service.close()


def stored(sessions, device_id: str) -> list[int]:
    with session_scope(sessions) as session:
        return stored_seqs(session, device_id)


def wait_for(predicate) -> bool:
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return False


def test_a_chunk_with_a_good_token_is_stored_and_one_with_a_bad_token_is_not(loopback):
    phone, tokens, heard, sessions = loopback
    good = DeviceRef("b17-f1-p01", "b17", 1, tokens["b17-f1-p01"])
    forged = DeviceRef("b17-f1-p01", "b17", 1, "forged-token")
    stolen = DeviceRef("b17-f1-p01", "b17", 1, tokens["b17-f2-p02"])  # another device's
    phone.send_chunks(forged, [make_frame("b17-f1-p01", 7)])
    phone.send_chunks(stolen, [make_frame("b17-f1-p01", 8)])
    phone.send_chunks(good, [make_frame("b17-f1-p01", 0), make_frame("b17-f1-p01", 1)])
    # same publisher, in order: once the good ones are stored the bad ones were handled
    assert wait_for(lambda: stored(sessions, "b17-f1-p01") == [0, 1])
    assert [f.seq for f in heard] == [0, 1]
    assert phone.confirm(good, {0, 1}, timeout_s=1.0) == set()
    codes = [r["code"] for r in phone.refusals(good)]
    assert codes == ["invalid_token", "key_mismatch"]
    with pytest.raises(DeliveryError, match="invalid_token"):
        phone.status(forged)


def test_a_key_that_is_not_the_tokens_device_is_refused(loopback):
    phone, tokens, _, sessions = loopback
    token = tokens["b17-f2-p02"]
    on_wrong_floor = DeviceRef("b17-f2-p02", "b17", 3, token)  # registered on floor 2
    phone.send_chunks(on_wrong_floor, [make_frame("b17-f2-p02", 0)])
    right = DeviceRef("b17-f2-p02", "b17", 2, token)
    phone.send_noise(right, make_frame("b17-f2-p02", 0, kind=wire.FrameKind.NOISE))
    phone.send_chunks(right, [make_frame("b17-f1-p01", 5)])  # frame names another device
    phone.send_chunks(right, [make_frame("b17-f2-p02", 3)])
    assert wait_for(lambda: stored(sessions, "b17-f2-p02") == [3])
    assert stored(sessions, "b17-f1-p01") == []
    # noise has a subscriber (and a thread) of its own: confirmed separately
    assert phone.confirm_noise(right, timeout_s=WAIT_S)
    assert not phone.confirm_noise(
        DeviceRef("b17-f1-p01", "b17", 1, tokens["b17-f1-p01"]), timeout_s=0.2
    )
    status = phone.status(right)
    assert status["stored_seqs"] == [[3, 3]]
    assert [r["code"] for r in status["rejected"]] == ["key_mismatch", "device_mismatch"]
    assert device_key("b17", 2, "b17-f2-p02", "chunk") == "quaketag/v1/b17/2/b17-f2-p02/chunk"


def test_a_resend_is_stored_once_and_a_conflicting_one_fails_the_confirmation(loopback):
    phone, tokens, heard, sessions = loopback
    good = DeviceRef("b17-f1-p01", "b17", 1, tokens["b17-f1-p01"])
    phone.send_chunks(good, [make_frame("b17-f1-p01", 0)] * 2)  # the same chunk twice
    other = make_frame("b17-f1-p01", 0, seed=99)  # same seq, other samples
    phone.send_chunks(good, [other, make_frame("b17-f1-p01", 1)])
    assert wait_for(lambda: stored(sessions, "b17-f1-p01") == [0, 1])
    assert [f.seq for f in heard] == [0, 1]  # the listeners hear of new data only
    with pytest.raises(DeliveryError, match="stored with another payload"):
        phone.confirm(good, {0, 1}, timeout_s=1.0)


def test_the_service_config_is_the_file_then_explicit_settings(tmp_path):
    from service.serve import service_zenoh_config
    from service.settings import Settings

    path = tmp_path / "zenoh.json5"
    path.write_text(
        '{ listen: { endpoints: ["tcp/127.0.0.1:17771"] },'
        ' connect: { endpoints: ["tcp/127.0.0.1:17772"] } }'
    )
    from_file = service_zenoh_config(Settings(zenoh_config_file=path))
    assert json.loads(from_file.get_json("listen/endpoints")) == ["tcp/127.0.0.1:17771"]
    assert json.loads(from_file.get_json("connect/endpoints")) == ["tcp/127.0.0.1:17772"]
    assert json.loads(from_file.get_json("scouting/multicast/enabled")) is False
    overridden = service_zenoh_config(
        Settings(zenoh_config_file=path, zenoh_listen=["tcp/127.0.0.1:17773"])
    )
    assert json.loads(overridden.get_json("listen/endpoints")) == ["tcp/127.0.0.1:17773"]
    default = service_zenoh_config(Settings())
    assert json.loads(default.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(default.get_json("mode")) == "peer"


def test_a_rotated_token_and_a_moved_device_are_seen_past_the_device_cache(loopback):
    # the ingestor keeps device objects by token hash between batches: a re-registration
    # (new token, new floor) must reach it at the next message
    phone, tokens, heard, sessions = loopback
    old = DeviceRef("b17-f1-p01", "b17", 1, tokens["b17-f1-p01"])
    phone.send_chunks(old, [make_frame("b17-f1-p01", 0)])
    assert wait_for(lambda: stored(sessions, "b17-f1-p01") == [0])  # cached now
    with session_scope(sessions) as session, unit_of_work(session):
        _, new_token, created = register_device(session, device_doc("b17-f1-p01", 3))
    assert not created
    old_token_old_key = old
    new_token_old_key = DeviceRef("b17-f1-p01", "b17", 1, new_token)
    moved = DeviceRef("b17-f1-p01", "b17", 3, new_token)
    phone.send_chunks(old_token_old_key, [make_frame("b17-f1-p01", 1)])
    phone.send_chunks(new_token_old_key, [make_frame("b17-f1-p01", 2)])
    phone.send_chunks(moved, [make_frame("b17-f1-p01", 3)])
    assert wait_for(lambda: stored(sessions, "b17-f1-p01") == [0, 3])

    def refusals() -> list[str]:  # refused before the frame is read: no seq
        return sorted(r["code"] for r in phone.status(moved)["rejected"])

    # three publishers (three keys): wait until both refusals are in
    assert wait_for(lambda: len(refusals()) == 2)
    assert refusals() == ["invalid_token", "key_mismatch"]
    assert [f.seq for f in heard] == [0, 3]
    with pytest.raises(DeliveryError, match="invalid_token"):
        phone.status(old)
    with pytest.raises(DeliveryError, match="key_mismatch"):
        phone.status(new_token_old_key)


def dead_database() -> tuple:
    """Sessions on a PostgreSQL port nobody listens on: every query fails to connect
    (``OperationalError``), as when the database is down."""
    engine = make_engine(f"postgresql+psycopg://postgres@127.0.0.1:{free_port()}/test")
    return engine, make_sessionmaker(engine)


def test_the_database_down_is_unavailable_to_the_sender_not_an_ingest_bug(
    loopback, settings, sessions, monkeypatch, caplog
):
    _, tokens, _, _ = loopback
    device = DeviceRef("b17-f1-p01", "b17", 1, tokens["b17-f1-p01"])
    key = device_key("b17", 1, "b17-f1-p01", "chunk")
    heard_here = []
    ingestor = Ingestor(sessions, settings, lambda d, frames: heard_here.extend(frames))

    def down(*args, **kwargs):
        raise OperationalError("INSERT", {}, ConnectionRefusedError("the database is down"))

    # the commit fails: the checked chunk is unavailable, the bad token stays invalid_token
    monkeypatch.setattr(base, "commit_chunks", down)
    messages = [
        (key, wire.encode_frame(make_frame("b17-f1-p01", 0)), device.token),
        (key, wire.encode_frame(make_frame("b17-f1-p01", 1)), "forged-token"),
    ]
    with caplog.at_level(logging.WARNING):
        outcomes = ingestor.handle_many(messages)
    assert [o.error.code for o in outcomes] == ["unavailable", "invalid_token"]
    assert "database is unavailable" in outcomes[0].error.detail
    assert not any(r.exc_info for r in caplog.records)  # refusals, not tracebacks
    assert ingestor.counts["unavailable"] == 1 and heard_here == []
    assert stored(sessions, "b17-f1-p01") == []
    monkeypatch.undo()
    assert ingestor.handle(*messages[0]).accepted == [0]  # the sender's retry is stored
    assert [f.seq for f in heard_here] == [0]

    # no connection at all: ingest and the status queryable answer unavailable
    engine, dead = dead_database()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = zenoh_config(listen=[endpoint], connect=[], multicast_scouting=False)
    service = ZenohTransport(Ingestor(dead, settings), config)
    service.start()
    phone_of_dead = ZenohSender([endpoint])
    try:
        outcome = service.ingestor.handle(key, messages[0][1], device.token)
        assert outcome.error is not None and outcome.error.code == "unavailable"
        with pytest.raises(DeliveryError, match=r"status refused \(unavailable\)"):
            phone_of_dead.status(device)
    finally:
        phone_of_dead.close()
        service.close()
        engine.dispose()


def test_a_device_over_its_rate_is_refused_on_zenoh_too(loopback, settings, sessions):
    _, tokens, _, _ = loopback
    now = [0.0]
    limiter = RateLimiter(1.0, 2, clock=lambda: now[0])  # 1 chunk/s after a burst of 2
    ingestor = Ingestor(sessions, settings, limiter=limiter)
    key = device_key("b17", 1, "b17-f1-p01", "chunk")

    def send(seq: int, token: str):
        return ingestor.handle(key, wire.encode_frame(make_frame("b17-f1-p01", seq)), token)

    token = tokens["b17-f1-p01"]
    assert [send(s, token).accepted for s in range(2)] == [[0], [1]]
    over = send(2, token)
    assert over.error.code == "rate_limited" and stored(sessions, "b17-f1-p01") == [0, 1]
    assert send(3, "forged-token").error.code == "invalid_token"  # spends no one's bucket
    other = ingestor.handle(
        device_key("b17", 2, "b17-f2-p02", "chunk"),
        wire.encode_frame(make_frame("b17-f2-p02", 0)),
        tokens["b17-f2-p02"],
    )
    assert other.accepted == [0]  # another device is not affected
    now[0] += 1.0
    assert send(2, token).accepted == [2]  # the refused chunk, sent again later
