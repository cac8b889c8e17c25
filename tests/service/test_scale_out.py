"""The compose topology as local processes: zenoh router, PostgreSQL, one API, two workers.

The commands and ``QUAKETAG_*`` environment of ``deploy/docker-compose.yml``
are read from the file and mapped to this machine (``quaketag`` -> this
interpreter's ``python -m cli``, container host names -> loopback
ports, the database -> a fresh schema of the test PostgreSQL; the router runs
``deploy/zenoh-router.json5`` in zenoh-python with its listen endpoint moved
to a free loopback port). Two things differ from the file, on purpose:
``QUAKETAG_WORKER_LEASE_S`` is 3 s instead of 15 s, so the takeover after a
kill fits the test's time, and the heartbeat file lives under ``tmp_path``.

Ten small buildings (3 stories, 2 phones per floor, a 12 s stochastic motion;
one simulation, copied under ten building and device ids) are replayed over
zenoh through the router. Every building must be assessed exactly once (one
event, ``assessed``, one assessment row) with the tag and drifts of the direct
:func:`pipeline.chain.assess_folder` answer; the second test SIGKILLs the
worker holding an unassessed building mid-way and still gets all ten.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest
import yaml
from sqlalchemy import create_engine, text

from clients.replay import replay
from pipeline.chain import assess_folder
from service.demo import free_port
from service.workers.assessment import POOL_TORCH_THREADS
from tests.service.helpers import ADMIN_KEY, Topology, small_building, start, wait_for

REPO = Path(__file__).resolve().parents[2]
COMPOSE = REPO / "deploy" / "docker-compose.yml"
ROUTER_CONFIG = REPO / "deploy" / "zenoh-router.json5"
N_BUILDINGS = 10
TEST_LEASE_S = 3.0
START_TIMEOUT_S = 60.0
ASSESS_TIMEOUT_S = 120.0

ROUTER_SCRIPT = """
import sys, zenoh
config = zenoh.Config.from_file(sys.argv[1])
assert str(config.get_json("mode")).strip('"') == "router", config.get_json("mode")
config.insert_json5("listen/endpoints", '["' + sys.argv[2] + '"]')
session = zenoh.open(config)
print("router ready", flush=True)
sys.stdin.read()  # until the test closes the pipe
session.close()
"""


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """The direct answer on one torch thread, as in the workers' chain pool (same sums)."""
    torch = pytest.importorskip("torch")
    before = torch.get_num_threads()
    torch.set_num_threads(POOL_TORCH_THREADS)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def buildings(tmp_path_factory) -> list[Path]:
    """Ten contract folders: one simulation under ten building ids and device ids."""
    root = tmp_path_factory.mktemp("scale-out")
    first = small_building(root, "so-00")
    folders = [first]
    for k in range(1, N_BUILDINGS):
        folders.append(copy_with_ids(first, root / f"so-{k:02d}", f"so-{k:02d}"))
    return folders


def copy_with_ids(src: Path, dst: Path, building_id: str) -> Path:
    dst.mkdir()
    old = src.name
    for path in src.iterdir():
        name = path.name.replace(old, building_id, 1)
        if path.name == "building.json" or path.suffix == ".json":
            doc = json.loads(path.read_text())
            doc["building_id"] = building_id
            if "device_id" in doc:
                doc["device_id"] = doc["device_id"].replace(old, building_id, 1)
            (dst / name).write_text(json.dumps(doc))
        else:
            shutil.copyfile(path, dst / name)
    return dst


@pytest.fixture(scope="module")
def direct(buildings) -> dict:
    return assess_folder(buildings[0])


# --------------------------------------------------------------------------- the topology


def compose_services() -> dict:
    return yaml.safe_load(COMPOSE.read_text())["services"]


def local_env(service: dict, mapping: dict[str, str], extra: dict[str, str]) -> dict[str, str]:
    """The service's compose environment with host names and secrets mapped to this machine:
    ``${VAR:-default}`` is the test's admin key, and the default for the others; the phones
    the test replays are registered for it, so they are not on probation."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("QUAKETAG_")}
    for key, value in (service.get("environment") or {}).items():
        value = re.sub(
            r"\$\{(\w+):-([^}]*)\}",
            lambda m: ADMIN_KEY if m[1] == "QUAKETAG_ADMIN_KEY" else m[2],
            str(value),
        )
        for old, new in mapping.items():
            value = value.replace(old, new)
        env[key] = value
    env.update({"QUAKETAG_PROBATION_S": "0", **extra})
    return env


def local_command(service: dict, port: int | None = None) -> list[str]:
    command = list(service["command"])
    assert command[0] == "quaketag", command
    args = [a if a != "0.0.0.0" else "127.0.0.1" for a in command[1:]]
    if port is not None:
        args[args.index("--port") + 1] = str(port)
    return [sys.executable, "-m", "cli", *args]


@pytest.fixture
def topology(tmp_path, postgres_schemas):
    services = compose_services()
    router_port, api_port = free_port(), free_port()
    zenoh_endpoint = f"tcp/127.0.0.1:{router_port}"
    database_url = postgres_schemas.new()
    topo = Topology(f"http://127.0.0.1:{api_port}", zenoh_endpoint, database_url)
    compose_db = services["api"]["environment"]["QUAKETAG_DATABASE_URL"]
    mapping = {
        compose_db: database_url,
        "tcp/zenoh:7447": zenoh_endpoint,
        "tcp/0.0.0.0:7447": f"tcp/127.0.0.1:{free_port()}",
        "http://api:8000": topo.api_url,
    }
    try:
        start(
            topo,
            "zenoh",
            [sys.executable, "-c", ROUTER_SCRIPT, str(ROUTER_CONFIG), zenoh_endpoint],
            dict(os.environ),
            tmp_path,
        )
        wait_for(
            lambda: "router ready" in topo.logs["zenoh"].read_text(),
            "the zenoh router",
            START_TIMEOUT_S,
            topo,
        )
        api = services["api"]
        start(topo, "api", local_command(api, api_port), local_env(api, mapping, {}), tmp_path)

        def ready() -> bool:
            try:
                return httpx.get(f"{topo.api_url}/readyz", timeout=2.0).status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(ready, "the api's /readyz", START_TIMEOUT_S, topo)
        worker = services["worker"]
        replicas = int(worker.get("deploy", {}).get("replicas", 1))
        assert replicas >= 2, "the compose file runs at least two workers"
        for k in range(replicas):
            heartbeat = tmp_path / f"worker-{k}.alive"
            extra = {
                "QUAKETAG_WORKER_LEASE_S": str(TEST_LEASE_S),
                "QUAKETAG_WORKER_HEARTBEAT_FILE": str(heartbeat),
            }
            start(
                topo,
                f"worker-{k}",
                local_command(worker),
                local_env(worker, mapping, extra),
                tmp_path,
            )
        wait_for(
            lambda: all((tmp_path / f"worker-{k}.alive").exists() for k in range(replicas)),
            "the workers' first poll",
            START_TIMEOUT_S,
            topo,
        )
        yield topo
    finally:
        for proc in topo.procs.values():
            if proc.poll() is None:
                if proc.stdin is not None:
                    proc.stdin.close()
                proc.send_signal(signal.SIGTERM)
        for proc in topo.procs.values():
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


# --------------------------------------------------------------------------- checks


def replay_all(topo: Topology, folders: list[Path]) -> None:
    """Replay the folders one after another (concurrent replays time out on the API's status
    queryable on a 2-core machine)."""
    for folder in folders:
        report = replay(
            folder,
            transport="zenoh",
            api=topo.api_url,
            admin_key=ADMIN_KEY,
            zenoh_connect=topo.zenoh_endpoint,
            speed="max",
        )
        assert report.devices == 8 and report.chunks > 0


def assessed_ids(topo: Topology) -> set[str]:
    rows = httpx.get(f"{topo.api_url}/v1/buildings", timeout=5.0).json()
    return {r["building"]["building_id"] for r in rows if r["tag"] is not None}


def check_exactly_once(topo: Topology, folders: list[Path], direct: dict) -> None:
    for folder in folders:
        building_id = folder.name
        events = httpx.get(
            f"{topo.api_url}/v1/events", params={"building_id": building_id}, timeout=5.0
        ).json()
        history = httpx.get(
            f"{topo.api_url}/v1/buildings/{building_id}/assessments", timeout=5.0
        ).json()
        assert [e["status"] for e in events] == ["assessed"], (building_id, events)
        assert len(history) == 1, (building_id, len(history))
        served = history[0]["assessment"]
        assert served["tag"] == direct["tag"], building_id
        for got, want in zip(served["stories"], direct["stories"], strict=True):
            if want["peak_idr"] is None:
                assert got["peak_idr"] is None
            else:
                assert got["peak_idr"] == pytest.approx(want["peak_idr"], rel=0.01)


def owners(topo: Topology) -> dict[str, set[str]]:
    engine = create_engine(topo.database_url)
    try:
        with engine.connect() as conn:
            rows = conn.execute(
                text("SELECT owner, building_id FROM building_leases WHERE owner IS NOT NULL")
            ).all()
    finally:
        engine.dispose()
    out: dict[str, set[str]] = {}
    for owner, building_id in rows:
        out.setdefault(owner, set()).add(building_id)
    return out


def test_two_workers_assess_ten_buildings_exactly_once(topology, buildings, direct):
    replay_all(topology, buildings)
    everything = {f.name for f in buildings}
    wait_for(
        lambda: assessed_ids(topology) == everything,
        "ten assessments",
        ASSESS_TIMEOUT_S,
        topology,
    )
    time.sleep(2 * TEST_LEASE_S)  # a second assessment, if any were coming, has time to land
    check_exactly_once(topology, buildings, direct)


def test_a_killed_workers_buildings_move_to_the_other(topology, buildings, direct):
    everything = {f.name for f in buildings}
    failure: list[BaseException] = []

    def replays() -> None:
        try:
            replay_all(topology, buildings)
        except BaseException as exc:
            failure.append(exc)

    thread = threading.Thread(target=replays, daemon=True)
    thread.start()
    names = topology.worker_names()
    victim: dict[str, object] = {}

    def pick_victim() -> bool:
        assessed = assessed_ids(topology)
        if not assessed:
            return False
        for owner, held in owners(topology).items():
            pending = held - assessed
            if owner in names and pending:
                victim.update(owner=owner, pending=pending)
                return True
        return False

    wait_for(pick_victim, "a worker holding an unassessed building", ASSESS_TIMEOUT_S, topology)
    proc = topology.procs[names[victim["owner"]]]
    proc.killed_by_test = True  # type: ignore[attr-defined]
    os.killpg(proc.pid, signal.SIGKILL)  # the worker and its chain pool process
    proc.wait(timeout=10)
    thread.join(timeout=ASSESS_TIMEOUT_S)
    assert not failure, failure
    wait_for(
        lambda: assessed_ids(topology) == everything,
        f"all ten after killing {victim['owner']} (it held {sorted(victim['pending'])})",
        ASSESS_TIMEOUT_S,
        topology,
    )
    time.sleep(2 * TEST_LEASE_S)
    check_exactly_once(topology, buildings, direct)
    survivors = set(owners(topology))
    assert victim["owner"] not in survivors  # its leases moved (or were released)
