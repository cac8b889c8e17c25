"""Helpers of the service tests: a building, devices, chunks, headers."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import time
import warnings
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from protocol import wire

with warnings.catch_warnings():
    # starlette's TestClient asks for httpx2; httpx is what the project installs
    warnings.filterwarnings("ignore", message="Using `httpx` with `starlette.testclient`")
    from fastapi.testclient import TestClient

__all__ = ["TestClient"]

REPO = Path(__file__).resolve().parents[2]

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


def small_building(root: Path, building_id: str) -> Path:
    """A CONTRACT folder: 3 stories, 2 phones per floor, a 12 s stochastic motion (seed 7)."""
    from clients.sim import groundmotion, scenario
    from pipeline.units import G_TO_M_S2

    doc = json.loads(
        (resources.files("clients.sim") / "buildings" / "demo-4story.json").read_text()
    )
    doc.update(building_id=building_id, story_heights_m=doc["story_heights_m"][:3])
    motion = groundmotion.stochastic_ground_motion(
        duration_s=12.0, pga_m_s2=0.35 * G_TO_M_S2, seed=7
    )
    result = scenario.simulate_scenario(motion, doc, scenario.default_phones(3, 2), seed=7)
    folder = scenario.write_scenario(result, root / building_id)
    shutil.rmtree(folder / "truth")
    return folder


# --------------------------------------------------------------------------- processes


@dataclass
class Topology:
    api_url: str
    zenoh_endpoint: str
    database_url: str
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)
    logs: dict[str, Path] = field(default_factory=dict)

    def worker_names(self) -> dict[str, str]:
        """Lease owner name (``<hostname>-<pid>``, the default) -> process key."""
        host = socket.gethostname()
        return {f"{host}-{p.pid}": k for k, p in self.procs.items() if k.startswith("worker")}

    def log_tails(self) -> str:
        out = []
        for name, path in self.logs.items():
            lines = path.read_text(errors="replace").splitlines()[-15:]
            out.append(f"--- {name} ---\n" + "\n".join(lines))
        return "\n".join(out)


def start(topology: Topology, name: str, argv: list[str], env: dict, tmp_path: Path):
    log = tmp_path / f"{name}.log"
    topology.logs[name] = log
    handle = log.open("w")
    topology.procs[name] = subprocess.Popen(
        argv,
        env=env,
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=handle,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    handle.close()


def wait_for(predicate, what: str, timeout_s: float, topology: Topology) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for name, proc in topology.procs.items():
            if proc.poll() is not None and not getattr(proc, "killed_by_test", False):
                pytest.fail(f"{name} exited with {proc.returncode}\n{topology.log_tails()}")
        if predicate():
            return
        time.sleep(0.2)
    pytest.fail(f"{what} not within {timeout_s:g} s\n{topology.log_tails()}")
