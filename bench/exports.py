"""Bench of the floor-record exports: 20 parallel anonymous ``GET .../export.mseed``.

The demo building (``demo-4story.json``, the demo's stochastic ground motion, 3 phones per
floor) is simulated into a folder, a ``quaketag serve`` child process (SQLite under a
temporary data dir, zenoh on a free loopback port, probation off, as ``make demo``) is fed
the folder by the replay client over HTTP at ``--speed max``, and once the workers have
assessed the event (storing its fused floor records with the assessment,
:mod:`service.store.records`) 20 threads released by one barrier each send one anonymous
``GET /v1/buildings/demo-hall/export.mseed``. Reported: how many answered 200, the p50 and
max latency of the 20, and one lone request's latency before them.

Run: ``.venv/bin/python -m bench.exports`` (writes bench/results/exports.md and .json).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from importlib import resources
from pathlib import Path

import httpx
import numpy as np

from bench.ingest import describe_machine, machine_text
from bench.paths import RESULTS_DIR
from service.demo import free_port, stop, wait_assessment, wait_ready
from service.settings import DEV_ADMIN_KEY

PARALLEL = 20
BUILDING_ID = "demo-hall"
SIMULATE = [
    "simulate",
    "--ground-motion",
    "stochastic:seed=7,pga_g=0.35,duration_s=25",
    "--building",
    str(resources.files("clients.sim") / "buildings" / "demo-4story.json"),
    "--phones-per-floor",
    "3",
    "--seed",
    "7",
    "--quiet",
]
"""``quaketag simulate`` arguments of the demo building (``quaketag demo``'s)."""


def parallel_gets(url: str, n: int) -> list[tuple[int, float, int]]:
    """``n`` GETs of ``url`` released together: (status, seconds, bytes) each."""
    out: list[tuple[int, float, int]] = []
    lock = threading.Lock()
    go = threading.Barrier(n)

    def fetch() -> None:
        go.wait()
        t0 = time.perf_counter()
        try:
            r = httpx.get(url, timeout=180.0)
            status, size = r.status_code, len(r.content)
        except httpx.HTTPError:
            status, size = 0, 0
        with lock:
            out.append((status, time.perf_counter() - t0, size))

    threads = [threading.Thread(target=fetch) for _ in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return out


def run(workdir: Path) -> dict:
    """Simulate, serve, replay, assess, then the parallel exports (module docstring)."""
    from clients.replay import replay

    folder = workdir / BUILDING_ID
    cli = [sys.executable, "-m", "cli"]
    subprocess.run([*cli, *SIMULATE, "--out", str(folder)], check=True)
    http_port, zenoh_port = free_port(), free_port()
    api = f"http://127.0.0.1:{http_port}"
    serve = [
        *cli,
        "serve",
        "--port",
        str(http_port),
        "--zenoh-listen",
        f"tcp/127.0.0.1:{zenoh_port}",
        "--data-dir",
        str(workdir / "service-data"),
    ]
    env = {**os.environ, "QUAKETAG_PROBATION_S": "0"}
    proc = subprocess.Popen(serve, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_ready(api, proc, 60.0)
        replay(
            folder,
            transport="http",
            api=api,
            admin_key=os.environ.get("QUAKETAG_ADMIN_KEY") or DEV_ADMIN_KEY,
            speed="max",
        )
        result = wait_assessment(api, BUILDING_ID, 180.0)
        url = f"{api}/v1/buildings/{BUILDING_ID}/export.mseed"
        ((lone_status, lone_s, size),) = parallel_gets(url, 1)
        answers = parallel_gets(url, PARALLEL)
    finally:
        stop(proc)
    latencies = np.array([s for _, s, _ in answers])
    return {
        "building": BUILDING_ID,
        "tag": result["tag"],
        "mseed_bytes": size,
        "lone": {"status": lone_status, "latency_s": round(lone_s, 4)},
        "parallel": PARALLEL,
        "ok_200": sum(1 for status, _, _ in answers if status == 200),
        "statuses": sorted(status for status, _, _ in answers),
        "p50_s": round(float(np.median(latencies)), 4),
        "max_s": round(float(latencies.max()), 4),
        "machine": describe_machine(),
    }


def render(doc: dict) -> str:
    return "\n".join(
        [
            "# Floor-record exports: 20 parallel anonymous `GET .../export.mseed`",
            "",
            "`.venv/bin/python -m bench.exports` (bench/exports.py): the demo building "
            "replayed into a `quaketag serve` child (SQLite), assessed by its workers, then "
            f"{doc['parallel']} anonymous GETs of its miniSEED released together. The "
            "records are the ones the worker stored with the assessment.",
            "",
            "| answered 200 | p50 latency | max latency | lone request | miniSEED |",
            "|---|---|---|---|---|",
            f"| {doc['ok_200']} of {doc['parallel']} | {doc['p50_s'] * 1000:.0f} ms | "
            f"{doc['max_s'] * 1000:.0f} ms | {doc['lone']['latency_s'] * 1000:.0f} ms "
            f"({doc['lone']['status']}) | {doc['mseed_bytes'] / 1024:.0f} KiB |",
            "",
            f"Statuses: {doc['statuses']}. Machine: {machine_text(doc['machine'])}.",
            "",
        ]
    )


def main() -> int:
    with tempfile.TemporaryDirectory(prefix="bench-exports-") as tmp:
        doc = run(Path(tmp))
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    (RESULTS_DIR / "exports.json").write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    (RESULTS_DIR / "exports.md").write_text(render(doc), encoding="utf-8")
    print(render(doc))
    return 0 if doc["ok_200"] == doc["parallel"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
