"""Helpers of the service tests: a building, devices, chunks, headers."""

from __future__ import annotations

import warnings

import numpy as np

from service import wire

with warnings.catch_warnings():
    # starlette's TestClient asks for httpx2; httpx is what the project installs
    warnings.filterwarnings("ignore", message="Using `httpx` with `starlette.testclient`")
    from fastapi.testclient import TestClient

__all__ = ["TestClient"]

ADMIN_KEY = "test-admin-key"
T0_NS = 1_767_225_600 * 1_000_000_000
"""2026-01-01T00:00:00Z: stamps of test chunks (in the past, after 2000)."""

BUILDING = {
    "building_id": "b17",
    "name": "Example Hall",
    "story_heights_m": [4.57, 3.96, 3.96, 3.96],
    "structure_type": "steel-moment-frame",
    "location": {"lat": 34.05, "lon": -118.25},
}


def admin(key: str = ADMIN_KEY) -> dict[str, str]:
    return {"X-Admin-Key": key}


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def device_doc(device_id: str = "b17-f1-p01", floor: int = 1, **extra) -> dict:
    return {
        "device_id": device_id,
        "building_id": BUILDING["building_id"],
        "floor": floor,
        "model": "galaxy-s7",
        "nominal_rate_hz": 200.0,
        "surface": "shell",
        **extra,
    }


def register(client, *device_ids: str) -> dict[str, str]:
    """Register BUILDING and devices (floor from the id's ``-f<k>-`` part); tokens by id."""
    assert client.post("/v1/buildings", json=BUILDING, headers=admin()).status_code in (200, 201)
    tokens = {}
    for device_id in device_ids:
        floor = int(device_id.split("-f")[1].split("-")[0])
        r = client.post("/v1/devices", json=device_doc(device_id, floor), headers=admin())
        assert r.status_code == 201, r.text
        tokens[device_id] = r.json()["token"]
    return tokens


def make_frame(
    device_id: str,
    seq: int,
    *,
    n: int = 50,
    fs_hz: float = 200.0,
    t0_ns: int | None = None,
    kind: wire.FrameKind = wire.FrameKind.CHUNK,
    seed: int | None = None,
) -> wire.Frame:
    """``n`` samples at ``fs_hz``, starting where chunk ``seq`` of such a stream starts."""
    rng = np.random.default_rng(seq if seed is None else seed)
    step_ns = round(1e9 / fs_hz)
    start = T0_NS + seq * n * step_ns if t0_ns is None else t0_ns
    acc = rng.normal(0.0, 0.02, size=(n, 3)) + np.array([0.0, 0.0, 9.81])
    return wire.Frame(kind, device_id, seq, start + step_ns * np.arange(n), acc)
