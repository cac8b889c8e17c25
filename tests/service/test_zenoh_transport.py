"""Loopback zenoh: a service peer listening on tcp/127.0.0.1:<free port>, multicast scouting off.

A phone peer publishes frames with its token as the attachment: a good token
is stored (and heard by the listeners), a bad token, another device's token
or a key that is not the token's device is stored nowhere, and the ``status``
queryable answers only the device's own token.
"""

from __future__ import annotations

import json
import time

import pytest

from service import wire
from service.demo import free_port
from service.store import repository
from service.store.db import session_scope
from service.transport import DeliveryError, DeviceRef, Ingestor, device_key
from service.transport.zenoh_transport import ZenohSender, ZenohTransport, zenoh_config
from tests.service.helpers import BUILDING, device_doc, make_frame

WAIT_S = 10.0


@pytest.fixture
def loopback(settings, sessions):
    with session_scope(sessions) as session:
        repository.register_building(session, BUILDING)
        tokens = {}
        for device_id, floor in (("b17-f1-p01", 1), ("b17-f2-p02", 2)):
            _, tokens[device_id], _ = repository.register_device(
                session, device_doc(device_id, floor)
            )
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
        return repository.stored_seqs(session, device_id)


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
    # noise has a subscriber (and a thread) of its own: wait for it separately
    assert wait_for(lambda: phone.status(right)["noise_stored"])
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
