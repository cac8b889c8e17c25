"""``quaketag demo`` (``make demo``): the main job end to end on the embedded default.

1. simulate the demo building (``clients/sim/buildings/demo-4story.json``, a
   stochastic ground motion) into a contract folder, with its truth;
2. start ``quaketag serve`` as a child process: SQLite under the folder's
   ``service-data/`` (removed first, so every run starts empty), zenoh
   listening on a free loopback port (multicast scouting off), HTTP on a free
   loopback port, probation off (``QUAKETAG_PROBATION_S=0``: the replay registers
   its phones just before it sends their recording);
3. replay the folder into it over zenoh at ``--speed max``;
4. poll ``GET /v1/buildings/{id}/assessment`` until the workers have detected
   the event, ended it and assessed it;
5. print the tag and the story drifts fetched over REST beside the truth;
6. stop the service with SIGTERM and check that it exits 0.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

from service.settings import DEV_ADMIN_KEY

ASSESSMENT_TIMEOUT_S = 120.0
SERVE_START_TIMEOUT_S = 60.0


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_ready(api: str, proc: subprocess.Popen | None, timeout_s: float) -> None:
    """Wait for ``/readyz`` to answer 200 (or the process to die)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"quaketag serve exited with status {proc.returncode}")
        try:
            if httpx.get(f"{api}/readyz", timeout=2.0).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise RuntimeError(f"quaketag serve was not ready at {api} within {timeout_s:.0f} s")


def wait_assessment(api: str, building_id: str, timeout_s: float) -> dict:
    """Poll the CONTRACT §3 assessment of a building until it exists."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        r = httpx.get(f"{api}/v1/buildings/{building_id}/assessment", timeout=5.0)
        if r.status_code == 200:
            return r.json()
        time.sleep(0.5)
    raise RuntimeError(f"no assessment of {building_id} over REST within {timeout_s:.0f} s")


def stop(proc: subprocess.Popen, timeout_s: float = 30.0) -> int:
    """SIGTERM ``proc``, kill it if it has not exited within ``timeout_s``; its exit status."""
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def run_demo(folder: Path, simulate) -> int:
    """The demo (module docstring); ``simulate(out)`` writes the contract folder."""
    from clients.replay import replay

    started = time.monotonic()
    simulate(str(folder))
    data_dir = folder / "service-data"
    shutil.rmtree(data_dir, ignore_errors=True)
    http_port, zenoh_port = free_port(), free_port()
    api = f"http://127.0.0.1:{http_port}"
    endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    admin_key = os.environ.get("QUAKETAG_ADMIN_KEY") or DEV_ADMIN_KEY
    command = [
        sys.executable,
        "-m",
        "cli",
        "serve",
        "--port",
        str(http_port),
        "--zenoh-listen",
        endpoint,
        "--data-dir",
        str(data_dir),
    ]
    # the replay registers the phones seconds before it sends their recording: on probation
    # (pipeline/probation.py) they could not carry a tag, so the demo turns it off
    env = {**os.environ, "QUAKETAG_PROBATION_S": "0"}
    print(
        f"\nstarting: QUAKETAG_PROBATION_S=0 quaketag {' '.join(command[3:])}\n"
        "  (probation off: the replayed phones are registered just before their recording)",
        flush=True,
    )
    proc = subprocess.Popen(command, env=env)
    try:
        wait_ready(api, proc, SERVE_START_TIMEOUT_S)
        building_id = json.loads((folder / "building.json").read_text())["building_id"]
        print(f"replaying {folder} over zenoh ({endpoint}) at --speed max", flush=True)
        report = replay(
            folder,
            transport="zenoh",
            api=api,
            admin_key=admin_key,
            zenoh_connect=endpoint,
            speed="max",
            log=lambda line: print(f"  {line}", flush=True),
        )
        print(report.line(), flush=True)
        print("waiting for the workers to detect, end and assess the event ...", flush=True)
        result = wait_assessment(api, building_id, ASSESSMENT_TIMEOUT_S)
        events = httpx.get(f"{api}/v1/events", params={"building_id": building_id}).json()
    finally:
        if proc.poll() is None:
            stop(proc)
    if proc.returncode != 0:
        raise RuntimeError(f"quaketag serve exited with status {proc.returncode} on SIGTERM")

    truth = json.loads((folder / "truth" / "truth.json").read_text())
    if events:
        ev = events[0]
        print(f"\nevent {ev['id']} detected: {ev['start']} to {ev['end']} ({ev['status']})")
    print("\nassessment over REST (GET /v1/buildings/{id}/assessment) vs truth:")
    print(f"  tag: {result['tag']} (true {truth['tag']})")
    for est, true in zip(result["stories"], truth["stories"], strict=True):
        value = "unknown" if est["peak_idr"] is None else f"{est['peak_idr']:.4f}"
        band = ""
        if est.get("peak_idr_low") is not None:
            band = f"  90 % band {est['peak_idr_low']:.4f}-{est['peak_idr_high']:.4f}"
        print(f"  story {est['story']}: {value} (true {true['peak_idr']:.4f}){band}")
    print(f"\ndemo finished in {time.monotonic() - started:.0f} s; the service stopped cleanly")
    return 0
