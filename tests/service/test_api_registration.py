"""Registration over REST: buildings and devices, the admin key, device tokens."""

from __future__ import annotations

import hashlib
import json

import pytest
from sqlalchemy import func, select

from pipeline import io
from protocol.wire import frame_to_json
from service.store.models import Building, Device
from service.workers.assessment import load_reading
from tests.service.helpers import BUILDING, admin, bearer, device_doc, make_frame, register

CALIBRATION = {
    "format": "quaketag-calibration",
    "version": 1,
    "scale": [[0.02, 0.0, 0.0], [0.0, -0.015, 0.0], [0.0, 0.0, 0.01]],
    "bias_m_s2": [0.1, -0.2, 0.15],
}
"""A ``quaketag calibrate --out`` document (scale and bias only, as one written by hand)."""


def post_json(client, path: str, doc: dict):
    """POST with the admin key; NaN and Infinity written as JavaScript literals, as some do."""
    headers = {**admin(), "Content-Type": "application/json"}
    return client.post(path, content=json.dumps(doc, allow_nan=True), headers=headers)


def count(sessions, model) -> int:
    with sessions() as session:
        return session.scalar(select(func.count()).select_from(model))


def test_building_registration_is_idempotent(client, sessions):
    r = client.post("/v1/buildings", json=BUILDING, headers=admin())
    assert r.status_code == 201
    assert r.json()["building"] == BUILDING
    assert r.json()["tag"] is None
    again = client.post("/v1/buildings", json=BUILDING, headers=admin())
    assert again.status_code == 200
    assert again.json() == r.json()
    changed = {**BUILDING, "story_heights_m": [4.57, 3.96]}
    r = client.post("/v1/buildings", json=changed, headers=admin())
    assert r.status_code == 409
    assert r.json()["code"] == "building_conflict"
    assert count(sessions, Building) == 1
    assert client.get("/v1/buildings/b17").json()["building"] == BUILDING


@pytest.mark.parametrize(
    "change",
    [
        {"story_heights_m": []},
        {"story_heights_m": [4.0, -3.0]},
        {"story_heights_m": [4.0, "3.0"]},
        {"story_heights_m": [4.0, True]},
        {"building_id": "b 17"},
        {"structure_type": "adobe"},  # no drift limits configured for it
        {"location": {"lat": 95.0, "lon": 0.0}},
        {"location": {"lat": 1.0, "lon": 0.0, "alt": 3.0}},
        {"first_period_s": float("nan")},
        {"notes": {"deep": [1.0, float("inf")]}},
        {"bad key": 1},
        {f"extra_{i}": i for i in range(33)},
        {"axes_azimuth_deg": 360.0},
        {"axes_azimuth_deg": "30"},
        {"floor_masses_kg": [4e5, 4e5]},  # the building has 4 stories: floors 1..4
        {"floor_masses_kg": [4e5, 4e5, 4e5, 0.0]},
        {"priority": 0},
        {"priority": 1.0},
    ],
)
def test_invalid_building_is_422_and_not_stored(client, sessions, change):
    r = post_json(client, "/v1/buildings", {**BUILDING, **change})
    assert r.status_code == 422, r.text
    assert "detail" in r.json()
    assert count(sessions, Building) == 0


def test_fields_beyond_the_contract_are_kept(client):
    # a simulator building.json as written: with the model's first period
    doc = {**BUILDING, "first_period_s": 1.0, "notes": {"retrofit": [1994, "braces"]}}
    r = client.post("/v1/buildings", json=doc, headers=admin())
    assert r.status_code == 201
    assert r.json()["building"] == doc
    assert client.post("/v1/buildings", json=doc, headers=admin()).status_code == 200
    r = client.post("/v1/devices", json=device_doc(case="blue"), headers=admin())
    assert r.status_code == 201
    assert (
        client.get("/v1/devices/b17-f1-p01", headers=admin()).json()["metadata"]["case"] == "blue"
    )


def test_nan_height_is_422(client, sessions):
    body = (
        '{"building_id": "b17", "story_heights_m": [4.0, NaN], '
        '"structure_type": "steel-moment-frame"}'
    )
    r = client.post(
        "/v1/buildings", content=body, headers={**admin(), "Content-Type": "application/json"}
    )
    assert r.status_code == 422
    assert r.json()["detail"][0]["type"] == "finite_number"
    assert count(sessions, Building) == 0


@pytest.mark.parametrize("headers", [{}, admin("wrong"), admin("")])
def test_registration_needs_the_admin_key(client, sessions, headers):
    r = client.post("/v1/buildings", json=BUILDING, headers=headers)
    assert r.status_code == 401
    assert r.headers["WWW-Authenticate"] == "X-Admin-Key"
    r = client.post("/v1/devices", json=device_doc(), headers=headers)
    assert r.status_code == 401
    assert count(sessions, Building) == 0


def test_no_admin_key_configured_refuses_every_admin_request(app, client, settings):
    app.state.settings = settings.model_copy(update={"admin_key": None})
    r = client.post("/v1/buildings", json=BUILDING, headers=admin())
    assert r.status_code == 401
    assert r.json()["code"] == "admin_key_unset"


def test_device_registration_returns_a_token_stored_only_hashed(client, sessions):
    register(client)
    r = client.post("/v1/devices", json=device_doc(), headers=admin())
    assert r.status_code == 201
    body = r.json()
    token = body["token"]
    assert body == {
        "device_id": "b17-f1-p01",
        "building_id": "b17",
        "floor": 1,
        "token": token,
        "rotated": False,
    }
    assert len(token) >= 43  # 32 random bytes, URL-safe base64
    with sessions() as session:
        device = session.get(Device, "b17-f1-p01")
        assert device.token_hash == hashlib.sha256(token.encode()).hexdigest()
        stored = [str(getattr(device, c.key)) for c in Device.__table__.columns]
        assert not any(token in value for value in stored)
    info = client.get("/v1/devices/b17-f1-p01", headers=admin()).json()
    assert info["metadata"] == device_doc()
    assert "token" not in info


def test_reregistering_rotates_the_token(client):
    token = register(client, "b17-f1-p01")["b17-f1-p01"]
    r = client.post("/v1/devices", json=device_doc(floor=2), headers=admin())
    assert r.status_code == 200
    assert r.json()["rotated"] is True
    assert r.json()["floor"] == 2
    new_token = r.json()["token"]
    assert new_token != token
    body = {"chunks": [_chunk_json()]}
    assert client.post("/v1/ingest/chunks", json=body, headers=bearer(token)).status_code == 401
    r = client.post("/v1/ingest/chunks", json=body, headers=bearer(new_token))
    assert r.status_code == 200
    assert r.json()["accepted"] == [0]


def test_a_phones_probation_restarts_when_it_moves_not_when_its_token_rotates(client, sessions):
    """``placed_at`` (the start of its probation, pipeline/probation.py) is the registration
    on its current building and floor."""

    def placed_at(device_id: str):
        with sessions() as session:
            return session.get(Device, device_id).placed_at

    register(client, "b17-f1-p01")
    first = placed_at("b17-f1-p01")
    assert client.post("/v1/devices", json=device_doc(floor=1), headers=admin()).status_code == 200
    assert placed_at("b17-f1-p01") == first  # same floor: a new token, the same record
    assert client.post("/v1/devices", json=device_doc(floor=2), headers=admin()).status_code == 200
    assert placed_at("b17-f1-p01") > first  # another floor: what it measured before says nothing


def _chunk_json():
    return frame_to_json(make_frame("b17-f1-p01", 0))


@pytest.mark.parametrize(
    ("doc", "status", "code"),
    [
        (device_doc(floor=5), 422, "invalid_device"),  # the building has floors 0..4
        (device_doc(floor=-1), 422, "invalid_input"),
        (device_doc(building_id="b99"), 404, "unknown_building"),
        (device_doc(nominal_rate_hz=0.0), 422, "invalid_input"),
        (device_doc(nominal_rate_hz="200"), 422, "invalid_input"),
        (device_doc(floor=1.0), 422, "invalid_input"),
        (device_doc(colour=float("nan")), 422, "invalid_input"),
        (device_doc(**{f"extra_{i}": i for i in range(33)}), 422, "invalid_input"),
        (device_doc(device_id="b17/f1"), 422, "invalid_input"),
        (device_doc(calibration={"format": "other", "version": 1}), 422, "invalid_input"),
        (device_doc(calibration=dict(CALIBRATION, scale=[[0.0]])), 422, "invalid_input"),
        (device_doc(calibration="six positions"), 422, "invalid_input"),
        (device_doc(heading_deg=360.0), 422, "invalid_input"),
        (device_doc(heading_deg=-1.0), 422, "invalid_input"),
        (device_doc(heading_deg="212"), 422, "invalid_input"),
        (device_doc(position_m=["a", 4.0]), 422, "invalid_input"),
        (device_doc(position_m=[12.5]), 422, "invalid_input"),
        (device_doc(position_m="12.5,4"), 422, "invalid_input"),
    ],
)
def test_invalid_device_is_refused_and_not_stored(client, sessions, doc, status, code):
    register(client)
    r = post_json(client, "/v1/devices", doc)
    assert r.status_code == status, r.text
    assert r.json()["code"] == code
    assert count(sessions, Device) == 0


def test_v2_keys_are_stored_and_reach_the_chains_metadata(client, sessions):
    building = {**BUILDING, "axes_azimuth_deg": 30.0, "floor_masses_kg": [4e5] * 4}
    r = client.post("/v1/buildings", json={**building, "priority": 1}, headers=admin())
    assert r.status_code == 201, r.text
    doc = device_doc(heading_deg=212.0, position_m=[12.5, 4.0])
    assert client.post("/v1/devices", json=doc, headers=admin()).status_code == 201
    assert client.get("/v1/devices/b17-f1-p01", headers=admin()).json()["metadata"] == doc
    with sessions() as session:
        reading = load_reading(session, "b17", 0, 1)
        stored = session.get(Device, "b17-f1-p01").doc
    assert (reading.building.axes_azimuth_deg, reading.building.priority) == (30.0, 1)
    metadata = io.PhoneMetadata.from_dict(stored)
    assert (metadata.heading_deg, metadata.position_m) == (212.0, (12.5, 4.0))


def test_unknown_resources_are_404(client):
    assert client.get("/v1/buildings/nope").status_code == 404
    assert client.get("/v1/devices/nope", headers=admin()).status_code == 404
    r = client.get("/v1/no/such/path")
    assert r.status_code == 404
    assert "detail" in r.json()


def test_a_registered_calibration_is_applied_to_the_devices_data(client, sessions):
    """Seed Eq. 3-12 per axis on what the worker hands the chain; others untouched."""
    import numpy as np

    from protocol import wire
    from service.store.db import session_scope
    from service.workers.assessment import load_reading
    from tests.service.helpers import T0_NS

    tokens = register(client, "b17-f2-p01")
    r = client.post(
        "/v1/devices", json=device_doc("b17-f1-p01", calibration=CALIBRATION), headers=admin()
    )
    assert r.status_code == 201, r.text
    tokens["b17-f1-p01"] = r.json()["token"]
    got = client.get("/v1/devices/b17-f1-p01", headers=admin()).json()["metadata"]
    assert got["calibration"] == CALIBRATION
    frames = {d: make_frame(d, 0) for d in tokens}
    for d, frame in frames.items():
        r = client.post(
            "/v1/ingest/chunks",
            content=wire.encode_frames([frame]),
            headers={**bearer(tokens[d]), "Content-Type": wire.MEDIA_TYPE},
        )
        assert r.status_code == 200, r.text
    with session_scope(sessions) as session:
        reading = load_reading(session, "b17", T0_NS, T0_NS + 10**10)
    rec = {x.device_id: x for x in reading.recordings}
    stored = {d: f.acc_m_s2.astype(np.float64) for d, f in frames.items()}  # stored as float32
    scale = np.diag(CALIBRATION["scale"])
    np.testing.assert_allclose(
        rec["b17-f1-p01"].acc_m_s2,
        (stored["b17-f1-p01"] - CALIBRATION["bias_m_s2"]) / (1.0 + scale),
        rtol=0,
        atol=1e-9,
    )
    assert rec["b17-f1-p01"].calibration_source == "calibration of its registration"
    np.testing.assert_array_equal(rec["b17-f2-p01"].acc_m_s2, stored["b17-f2-p01"])
    assert rec["b17-f2-p01"].calibration_source is None
