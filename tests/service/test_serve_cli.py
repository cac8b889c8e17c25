"""``quaketag serve`` and ``quaketag replay`` as commands: start, refuse, accept, stop."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import numpy as np

from service.demo import free_port, wait_ready
from service.settings import DEV_ADMIN_KEY
from tests.service.helpers import BUILDING, device_doc

CLI = [sys.executable, "-m", "cli"]


def small_folder(tmp_path):
    """building.json and one phone: 12 s at 50 Hz, lying still (a contract folder)."""
    folder = tmp_path / "b17"
    folder.mkdir()
    (folder / "building.json").write_text(json.dumps(BUILDING))
    doc = device_doc("b17-f1-p01", 1, nominal_rate_hz=50.0)
    (folder / "b17-f1-p01.json").write_text(json.dumps(doc))
    t = 1_767_225_600.0 + np.arange(600) / 50.0
    rng = np.random.default_rng(0)
    rows = [
        f"{ti:.6f},{x:.6f},{y:.6f},{9.81 + z:.6f}"
        for ti, (x, y, z) in zip(t, rng.normal(0, 0.01, (600, 3)), strict=True)
    ]
    (folder / "b17-f1-p01.csv").write_text("time_s,ax_mps2,ay_mps2,az_mps2\n" + "\n".join(rows))
    return folder


def test_serve_replay_and_a_clean_stop(tmp_path):
    folder = small_folder(tmp_path)
    port, zenoh_port = free_port(), free_port()
    api, endpoint = f"http://127.0.0.1:{port}", f"tcp/127.0.0.1:{zenoh_port}"
    env = {k: v for k, v in os.environ.items() if k != "QUAKETAG_ADMIN_KEY"}
    serve = subprocess.Popen(
        [
            *CLI,
            "serve",
            "--port",
            str(port),
            "--zenoh-listen",
            endpoint,
            "--data-dir",
            str(tmp_path),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    try:
        wait_ready(api, serve, 60.0)
        wrong = subprocess.run(
            [*CLI, "replay", str(folder), "--transport", "http", "--api", api, "--admin-key", "no"],
            capture_output=True,
            text=True,
            env=env,
            timeout=60,
        )
        assert wrong.returncode == 1
        assert "HTTP 401" in wrong.stderr and "--admin-key" in wrong.stderr

        ok = subprocess.run(
            [*CLI, "replay", str(folder), "--api", api, "--zenoh-connect", endpoint],
            capture_output=True,
            text=True,
            env=env,
            timeout=60,
        )
        assert ok.returncode == 0, ok.stderr
        assert "replayed b17: 1 phones, 12 chunks (600 samples) accepted" in ok.stdout
    finally:
        serve.send_signal(signal.SIGTERM)
        out, _ = serve.communicate(timeout=30)
    assert serve.returncode == 0, out
    assert f"development admin key {DEV_ADMIN_KEY!r}" in out
    assert "SIGTERM received, shutting down" in out and out.rstrip().endswith("stopped")
