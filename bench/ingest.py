"""Bench of the ingest path: N phones' 1-s chunks into a running ``quaketag serve``, at full speed.

For ``--transport zenoh`` or ``http`` and ``--phones N --seconds T``:

1. start ``quaketag serve`` as a subprocess (``python -m cli serve``) on free ports,
   SQLite in a temporary folder by default or ``--database-url`` (PostgreSQL in a fresh
   schema the bench creates and drops). The per-device HTTP rate limit is turned off for
   the run (``QUAKETAG_INGEST_RATE_CHUNKS_PER_S=0``), and so is the registration limit
   (``QUAKETAG_ENROLL_RATE_PER_MIN=0``): the bench asks how fast the service stores, not
   how fast one phone may send;
2. register buildings of ``--phones-per-building`` phones (10 floors) and the N devices
   through the admin REST API;
3. build every phone's T chunks of 200 samples (1 s at 200 Hz, quiet noise around gravity,
   stamps in the last T seconds) with :class:`protocol.wire.Frame`, then send them phone
   group by phone group (``--rss-group`` phones, second by second inside a group) with the
   project's senders: :class:`protocol.zenoh_sender.ZenohSender` (one
   publisher per key, ``CongestionControl.BLOCK`` + ``Reliability.RELIABLE``) or
   :class:`protocol.http_sender.HttpSender` (binary frames, one request per phone holding
   its T chunks, ``--http-clients`` senders in parallel; an answer comes after commit);
4. count every ``(device_id, seq)`` in the store with SQLAlchemy. Over zenoh (fire and
   forget) the store is polled every 10 ms until it holds every chunk sent (or nothing
   new arrives for 15 s): the last chunk is committed when the poll first sees the full
   count. ``chunks_per_s`` = stored chunks / (first send -> last chunk committed);
5. the same payloads through a bare baseline in the same run: a zenoh subscriber in its own
   process that only counts samples (same sender code, same keys), or a FastAPI endpoint
   on uvicorn that reads the body and answers ``{}`` (same sender code, same bodies);
   ``ratio`` = service / baseline;
6. the serve process's ``VmRSS`` (``/proc/<pid>/status``) after registration (0 phones have
   sent) and each time another group of phones has sent, and its ``VmHWM`` (peak) at the
   end: memory per 1,000 phones buffered by the workers;
7. after the last commit, the serve's CPU time (``/proc/<pid>/stat``) polled until it is idle
   (:func:`wait_idle`: the workers have run every queued chunk through the detectors):
   ``end_to_end_chunks_per_s`` = stored / (first send -> idle), the rate the whole service
   sustains, and the serve's CPU seconds per stored chunk (ingest, store and workers;
   with ``--serve api+worker`` the api's and its one worker process's together).

The last line printed is
``ingest transport=<t> phones=<N> chunks=<sent> stored=<stored> lost=<sent-stored>
chunks_per_s=<x> raw_chunks_per_s=<y> ratio=<x/y>``. With ``--repeat K`` the whole run is
made K times and the one of the median ratio is kept, with every run's rates beside it
(the table shows the ratios' range): on this 2-core machine one run's rate moves by a third
from the next. Each run is merged into
bench/results/ingest.json under its label, and bench/results/ingest.md is rewritten from it.

Run: ``.venv/bin/python -m bench.ingest --phones 1000 --seconds 10 --transport zenoh``.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shlex
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np

from bench.assess import machine
from bench.paths import REPO, RESULTS_DIR, save_run

FS_HZ = 200.0
CHUNK_S = 1.0
FLOORS = 10
STEP_NS = round(1e9 / FS_HZ)
SAMPLES_PER_CHUNK = round(FS_HZ * CHUNK_S)
POLL_S = 0.01
"""Interval of the store poll that finds the last commit over zenoh, s."""
STALL_S = 15.0
"""Stop waiting for more stored chunks after this long without progress, s."""
IDLE_WINDOW_S = 0.5
IDLE_CPU_SHARE = 0.1
"""The serve counts as idle (workers caught up) while it uses under this share of one core
over :data:`IDLE_WINDOW_S` (its idle ticks take about 1 %)."""
STARTUP_S = 120.0
PYTHON = sys.executable
RATE_LIMITS_OFF = {"QUAKETAG_INGEST_RATE_CHUNKS_PER_S": "0", "QUAKETAG_ENROLL_RATE_PER_MIN": "0"}
"""The serve's per-device ingest and per-admin/IP registration rate limits, off for the run."""
LAST_LINE = (
    "ingest transport={transport} phones={phones} chunks={sent} stored={stored} "
    "lost={lost} chunks_per_s={rate:.1f} raw_chunks_per_s={raw:.1f} ratio={ratio:.3f}"
)


def last_line(
    transport: str, phones: int, sent: int, stored: int, rate: float, raw_rate: float
) -> str:
    """The bench's last line (module docstring); ``ratio`` is 0 when the baseline is 0."""
    ratio = rate / raw_rate if raw_rate > 0 else 0.0
    return LAST_LINE.format(
        transport=transport,
        phones=phones,
        sent=sent,
        stored=stored,
        lost=sent - stored,
        rate=rate,
        raw=raw_rate,
        ratio=ratio,
    )


# ----------------------------------------------------------------------------- phones


@dataclass(frozen=True)
class Phone:
    device_id: str
    building_id: str
    floor: int


def phones_of(n_phones: int, per_building: int) -> list[Phone]:
    """``n_phones`` phones, ``per_building`` to a building, spread over its floors."""
    if n_phones < 1 or per_building < 1:
        raise ValueError(f"--phones ({n_phones}) and --phones-per-building must be >= 1")
    out = []
    for i in range(n_phones):
        b, k = divmod(i, per_building)
        out.append(Phone(f"bi{b:04d}-p{k:03d}", f"bi{b:04d}", k % FLOORS))
    return out


def chunks_of(phone_index: int, device_id: str, seconds: int, t0_ns: int):
    """One phone's ``seconds`` chunks of 1 s at 200 Hz (noise of 0.02 m/s^2 around gravity)."""
    from pipeline.units import STANDARD_GRAVITY_M_S2
    from protocol.wire import Frame, FrameKind

    rng = np.random.default_rng(phone_index)
    acc = rng.normal(0.0, 0.02, size=(seconds * SAMPLES_PER_CHUNK, 3))
    acc[:, 2] += STANDARD_GRAVITY_M_S2
    stamps = t0_ns + STEP_NS * np.arange(seconds * SAMPLES_PER_CHUNK, dtype=np.int64)
    return [
        Frame(
            FrameKind.CHUNK,
            device_id,
            s,
            stamps[s * SAMPLES_PER_CHUNK : (s + 1) * SAMPLES_PER_CHUNK],
            acc[s * SAMPLES_PER_CHUNK : (s + 1) * SAMPLES_PER_CHUNK],
        )
        for s in range(seconds)
    ]


def building_doc(building_id: str) -> dict:
    return {
        "building_id": building_id,
        "name": f"ingest bench {building_id}",
        "story_heights_m": [3.5] * FLOORS,
        "structure_type": "steel-moment-frame",
        "location": {"lat": 34.05, "lon": -118.25},
    }


def device_doc(phone: Phone) -> dict:
    return {
        "device_id": phone.device_id,
        "building_id": phone.building_id,
        "floor": phone.floor,
        "model": "galaxy-s7",
        "nominal_rate_hz": FS_HZ,
        "surface": "shell",
    }


# ----------------------------------------------------------------------------- processes


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cpu_s(pid: int) -> float:
    """CPU seconds (user + system) a process has used, all its threads, also those that ended
    (``/proc/<pid>/stat`` fields 14 and 15)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def cpu_of(pids: Sequence[int]) -> float:
    """:func:`cpu_s` summed over processes (the serve, or the api and its worker)."""
    return sum(cpu_s(pid) for pid in pids)


def wait_idle(pids: Sequence[int]) -> float:
    """Poll the CPU time of ``pids`` (the serve, or the api and its worker) until together
    they stay below :data:`IDLE_CPU_SHARE` of a core for :data:`IDLE_WINDOW_S` (or
    :data:`STALL_S` passed); the time their work ended.

    After the last commit the workers may still be running the stored chunks through the
    detectors (the serve's queue holds :data:`service.workers.manager.QUEUE_SIZE`
    messages; a ``quaketag worker`` reads them from the store every ``worker_poll_s``):
    going idle is when they have caught up.
    """
    start = time.time()
    samples = [(start, cpu_of(pids))]
    while True:
        time.sleep(POLL_S * 5)
        now, cpu = time.time(), cpu_of(pids)
        samples.append((now, cpu))
        window = [(t, c) for t, c in samples if t >= now - IDLE_WINDOW_S]
        t0, c0 = window[0]
        if now - t0 >= IDLE_WINDOW_S * 0.9 and (cpu - c0) < IDLE_CPU_SHARE * (now - t0):
            return t0
        if now - start > STALL_S:
            return now


def rss_kib(pid: int) -> dict[str, int]:
    """``VmRSS`` and ``VmHWM`` (peak) of a process, KiB (``/proc/<pid>/status``)."""
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0])
    return out


@contextmanager
def serve(
    database_url: str | None, data_dir: Path, env: dict[str, str], command: str = "serve"
) -> Iterator[dict]:
    """A running ``quaketag serve`` (or ``api``, or ``api+worker``: the scale-out topology,
    ``quaketag api`` and one ``quaketag worker`` on the same database): yields ``{pid,
    pids, api, zenoh, command, log}``, ``pid`` the process that ingests, ``pids`` all."""
    port, zport = free_port(), free_port()
    with_worker = command == "api+worker"
    cmd = [
        PYTHON,
        "-m",
        "cli",
        "api" if with_worker else command,
        "--port",
        str(port),
        "--zenoh-listen",
        f"tcp/127.0.0.1:{zport}",
        "--data-dir",
        str(data_dir),
    ]
    if database_url:
        cmd += ["--database-url", database_url]
    log_path = data_dir / "serve.log"
    procs = [_started(cmd, env, log_path, "REST on")]
    try:
        commands = [cmd]
        if with_worker:  # after the api: it migrates the database on start
            url = database_url or f"sqlite:///{data_dir}/quaketag.db"
            worker = [PYTHON, "-m", "cli", "worker", "--database-url", url]
            procs.append(_started(worker, env, data_dir / "worker.log", "polling the store"))
            commands.append(worker)
        yield {
            "pid": procs[0].pid,
            "pids": [p.pid for p in procs],
            "api": f"http://127.0.0.1:{port}",
            "zenoh": f"tcp/127.0.0.1:{zport}",
            "command": " & ".join(shlex.join(["python", *c[1:]]) for c in commands),
            "log": log_path,
        }
    finally:
        for proc in reversed(procs):
            proc.terminate()
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _started(cmd: list[str], env: dict[str, str], log_path: Path, ready: str) -> subprocess.Popen:
    """``cmd`` started with its output in ``log_path``, once the log shows ``ready``."""
    with open(log_path, "w") as log:
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + STARTUP_S
    while ready not in log_path.read_text():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            proc.wait()
            raise RuntimeError(f"{shlex.join(cmd[2:4])} did not start:\n{log_path.read_text()}")
        time.sleep(0.1)
    return proc


RAW_ZENOH = r"""
import sys, threading, time, zenoh
from protocol.zenoh_sender import zenoh_config
from protocol.keys import CHUNK_SUBSCRIPTION
endpoint, expected, timeout_s = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
session = zenoh.open(zenoh_config(listen=[endpoint], connect=[]))
state = {"n": 0, "t_last": 0.0}
done = threading.Event()
def on_sample(sample):
    sample.payload.to_bytes()
    state["n"] += 1
    state["t_last"] = time.time()
    if state["n"] >= expected:
        done.set()
sub = session.declare_subscriber(CHUNK_SUBSCRIPTION, on_sample)
print("ready", flush=True)
done.wait(timeout_s)
print(f"done {state['n']} {state['t_last']!r}", flush=True)
session.close()
"""

RAW_HTTP = r"""
import sys, uvicorn
from fastapi import FastAPI, Request
app = FastAPI()
@app.post("/v1/ingest/chunks")
async def chunks(request: Request) -> dict:
    await request.body()
    return {}
@app.get("/healthz")
def healthz() -> dict:
    return {"status": "ok"}
uvicorn.run(app, host="127.0.0.1", port=int(sys.argv[1]), log_level="warning", access_log=False)
"""


# ----------------------------------------------------------------------------- sending


@dataclass
class SendResult:
    t_start: float
    t_sent: float
    t_end: float = 0.0
    rss_steps: list[dict] = field(default_factory=list)


def register(api: str, admin_key: str, phones: Sequence[Phone], threads: int = 4) -> dict:
    """Buildings and devices through the admin REST API; ``{device_id: token}``."""
    import httpx

    headers = {"X-Admin-Key": admin_key}
    with httpx.Client(base_url=api, timeout=60.0) as client:
        for building_id in sorted({p.building_id for p in phones}):
            r = client.post("/v1/buildings", json=building_doc(building_id), headers=headers)
            if r.status_code not in (200, 201):
                raise RuntimeError(f"POST /v1/buildings {building_id}: {r.status_code} {r.text}")
    tokens: dict[str, str] = {}

    def work(part: Sequence[Phone]) -> None:
        with httpx.Client(base_url=api, timeout=60.0) as client:
            for phone in part:
                r = client.post("/v1/devices", json=device_doc(phone), headers=headers)
                if r.status_code != 201:
                    raise RuntimeError(f"POST /v1/devices {phone.device_id}: {r.text}")
                tokens[phone.device_id] = r.json()["token"]

    run_parallel(work, [phones[i::threads] for i in range(threads)])
    return tokens


def run_parallel(work, parts: Sequence) -> None:
    """``work(part)`` for every part in its own thread; the first error is raised."""
    errors: list[BaseException] = []

    def guarded(part) -> None:
        try:
            work(part)
        except BaseException as exc:  # reported in the calling thread
            errors.append(exc)

    threads = [threading.Thread(target=guarded, args=(p,)) for p in parts if len(p)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]


def groups_of(devices: Sequence, size: int) -> list[Sequence]:
    return [devices[i : i + size] for i in range(0, len(devices), size)]


def send_zenoh(sender, devices, frames: dict, group: int, pid: int | None) -> SendResult:
    """Every chunk through one ``ZenohSender``, group by group, second by second.

    The caller closes the sender only once everything is stored: closing a zenoh session
    drops what its transmission queue still holds (a put with ``BLOCK`` returns once
    queued, not once delivered).
    """
    seconds = len(next(iter(frames.values())))
    result = SendResult(time.time(), 0.0)
    sent = 0
    for part in groups_of(devices, group):
        for s in range(seconds):
            for device in part:
                sender.send_chunks(device, [frames[device.device_id][s]])
        sent += len(part)
        if pid is not None:
            result.rss_steps.append({"phones_sent": sent, **rss_kib(pid)})
    result.t_sent = time.time()
    return result


def send_http(api: str, devices, frames: dict, group: int, clients: int, pid: int | None):
    """Each phone's chunks in one request (``HttpSender``), ``clients`` senders in parallel.

    The answer of each request comes after commit, so the last answer is the last commit.
    Returns the result and the set of stored ``(device_id, seq)`` the answers reported.
    """
    from protocol.http_sender import HttpSender

    acknowledged: set[tuple[str, int]] = set()
    lock = threading.Lock()

    def work(part) -> None:
        sender = HttpSender(api, batch=100)
        try:
            for device in part:
                chunks = frames[device.device_id]
                sender.send_chunks(device, chunks)
                missing = sender.confirm(device, {f.seq for f in chunks})
                with lock:
                    acknowledged.update(
                        (device.device_id, f.seq) for f in chunks if f.seq not in missing
                    )
        finally:
            sender.close()

    result = SendResult(time.time(), 0.0)
    sent = 0
    for part in groups_of(devices, group):
        run_parallel(work, [part[i::clients] for i in range(clients)])
        sent += len(part)
        if pid is not None:
            result.rss_steps.append({"phones_sent": sent, **rss_kib(pid)})
    result.t_sent = result.t_end = time.time()
    return result, acknowledged


# ----------------------------------------------------------------------------- the store


def stored_keys(engine) -> set[tuple[str, int]]:
    from sqlalchemy import select

    from service.store.models import Chunk

    with engine.connect() as conn:
        return {(d, int(s)) for d, s in conn.execute(select(Chunk.device_id, Chunk.seq))}


def wait_committed(engine, expected: int) -> float:
    """Poll the chunk count until ``expected`` (or a stall); the time the final count was seen."""
    from sqlalchemy import func, select

    from service.store.models import Chunk

    last_n, last_change = -1, time.time()
    with engine.connect() as conn:
        while True:
            n = conn.execute(select(func.count()).select_from(Chunk)).scalar_one()
            conn.rollback()  # a fresh snapshot for the next poll
            now = time.time()
            if n != last_n:
                last_n, last_change = n, now
            if n >= expected or now - last_change > STALL_S:
                return last_change
            time.sleep(POLL_S)


@contextmanager
def postgres_schema(url: str) -> Iterator[str]:
    """A fresh schema on the PostgreSQL ``url``; yields the URL that selects it; dropped after."""
    from sqlalchemy import create_engine, text

    schema = f"bench_ingest_{os.getpid()}_{secrets.token_hex(3)}"
    admin = create_engine(url)
    with admin.begin() as conn:
        conn.execute(text(f'CREATE SCHEMA "{schema}"'))
    sep = "&" if "?" in url else "?"
    try:
        yield f"{url}{sep}options=-csearch_path%3D{schema}"
    finally:
        with admin.begin() as conn:
            conn.execute(text(f'DROP SCHEMA "{schema}" CASCADE'))
        admin.dispose()


# ----------------------------------------------------------------------------- baselines


def raw_zenoh(devices, frames: dict, group: int) -> float:
    """Chunks/s of a bare zenoh subscriber that only counts (same sender, keys and payloads)."""
    from protocol.zenoh_sender import ZenohSender

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    expected = sum(len(v) for v in frames.values())
    proc = subprocess.Popen(
        [PYTHON, "-c", RAW_ZENOH, endpoint, str(expected), "120"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        if proc.stdout.readline().strip() != "ready":
            raise RuntimeError("the bare zenoh subscriber did not start")
        sender = ZenohSender([endpoint])
        try:
            result = send_zenoh(sender, devices, frames, group, None)
            _, n, t_last = proc.stdout.readline().split()
        finally:
            sender.close()
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return int(n) / (float(t_last) - result.t_start)


def raw_http(devices, frames: dict, group: int, clients: int) -> float:
    """Chunks/s of a FastAPI endpoint on uvicorn that reads the body and answers ``{}``."""
    import httpx

    port = free_port()
    proc = subprocess.Popen([PYTHON, "-c", RAW_HTTP, str(port)], cwd=REPO)
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/healthz").status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("the bare FastAPI endpoint did not start")
            time.sleep(0.1)
        result, _ = send_http(f"http://127.0.0.1:{port}", devices, frames, group, clients, None)
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    return sum(len(v) for v in frames.values()) / (result.t_end - result.t_start)


# ----------------------------------------------------------------------------- one run


def run(args: argparse.Namespace) -> dict:
    from protocol.senders import DeviceRef
    from protocol.zenoh_sender import ZenohSender
    from service.store.db import make_engine

    mach = describe_machine()  # the load average before this run adds its own
    phones = phones_of(args.phones, args.phones_per_building)
    admin_key = secrets.token_urlsafe(16)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("QUAKETAG_", "ZENOH_"))}
    env |= {"QUAKETAG_ADMIN_KEY": admin_key, **RATE_LIMITS_OFF}
    t0_ns = time.time_ns() - (args.seconds + 5) * 1_000_000_000
    t_build = time.perf_counter()
    frames = {
        p.device_id: chunks_of(i, p.device_id, args.seconds, t0_ns) for i, p in enumerate(phones)
    }
    build_s = time.perf_counter() - t_build
    sent = args.phones * args.seconds
    with tempfile.TemporaryDirectory(prefix="bench-ingest-") as tmp, store_url(args, tmp) as url:
        with serve(url, Path(tmp), env, args.serve) as svc:
            t_reg = time.perf_counter()
            tokens = register(svc["api"], admin_key, phones)
            register_s = time.perf_counter() - t_reg
            devices = [
                DeviceRef(p.device_id, p.building_id, p.floor, tokens[p.device_id]) for p in phones
            ]
            rss_before = rss_kib(svc["pid"])
            cpu_before, own_before = cpu_of(svc["pids"]), cpu_s(os.getpid())
            each_before = [cpu_s(pid) for pid in svc["pids"]]
            print(
                f"serve pid {svc['pid']}: {len(devices)} devices registered in {register_s:.1f} s; "
                f"sending {sent} chunks over {args.transport}",
                flush=True,
            )
            engine = make_engine(url)
            try:
                if args.transport == "zenoh":
                    sender = ZenohSender([svc["zenoh"]])
                    try:
                        result = send_zenoh(sender, devices, frames, args.rss_group, svc["pid"])
                        result.t_end = wait_committed(engine, sent)
                    finally:
                        sender.close()
                    acknowledged = None
                else:
                    result, acknowledged = send_http(
                        svc["api"], devices, frames, args.rss_group, args.http_clients, svc["pid"]
                    )
                cpu_committed, own_committed = cpu_of(svc["pids"]), cpu_s(os.getpid())
                t_idle = wait_idle(svc["pids"])
                cpu_idle = cpu_of(svc["pids"])
                each_cpu = [cpu_s(pid) - c for pid, c in zip(svc["pids"], each_before, strict=True)]
                rss_after = rss_kib(svc["pid"])
                keys = stored_keys(engine)
            finally:
                engine.dispose()
            serve_log = "".join(
                log.read_text()
                for log in (svc["log"], svc["log"].with_name("worker.log"))
                if log.exists()
            )
            command = svc["command"]
    expected = {(d, s) for d in frames for s in range(args.seconds)}
    stored = len(keys & expected)
    if acknowledged is not None and not acknowledged <= keys:
        raise RuntimeError(f"{len(acknowledged - keys)} acknowledged chunk(s) are not stored")
    elapsed = result.t_end - result.t_start
    rate = stored / elapsed
    print(f"service: {stored}/{sent} stored in {elapsed:.2f} s = {rate:.0f} chunks/s", flush=True)
    # the end-to-end rate: first send until the serve went idle (its workers caught up)
    idle_s = max(t_idle, result.t_end) - result.t_start
    serve_cpu = cpu_idle - cpu_before
    print(
        f"serve idle {idle_s - elapsed:.2f} s after the last commit: {stored / idle_s:.0f} "
        f"chunks/s end to end; serve CPU {serve_cpu:.2f} s = "
        f"{1e6 * serve_cpu / max(stored, 1):.0f} us per chunk",
        flush=True,
    )
    if args.transport == "zenoh":
        raw = raw_zenoh(devices, frames, args.rss_group)
    else:
        raw = raw_http(devices, frames, args.rss_group, args.http_clients)
    print(f"baseline: {raw:.0f} chunks/s", flush=True)
    steps = [{"phones_sent": 0, **rss_before}, *result.rss_steps]
    per_1000 = (
        (steps[-1]["VmRSS"] - steps[0]["VmRSS"]) / 1024 / (args.phones / 1000)
        if args.phones
        else 0.0
    )
    return {
        "label": label(args),
        "transport": args.transport,
        "serve": args.serve,
        "database": "postgresql" if args.database_url else "sqlite",
        "phones": args.phones,
        "seconds": args.seconds,
        "phones_per_building": args.phones_per_building,
        "http_clients": args.http_clients if args.transport == "http" else None,
        "sent": sent,
        "stored": stored,
        "lost": sent - stored,
        "elapsed_s": round(elapsed, 3),
        "send_s": round(result.t_sent - result.t_start, 3),
        "chunks_per_s": round(rate, 1),
        "idle_after_commit_s": round(idle_s - elapsed, 3),
        "end_to_end_chunks_per_s": round(stored / idle_s, 1),
        "serve_cpu_s_to_commit": round(cpu_committed - cpu_before, 2),
        "serve_cpu_s_to_idle": round(serve_cpu, 2),
        "serve_cpu_us_per_chunk": round(1e6 * serve_cpu / max(stored, 1), 1),
        "serve_cpu_s_by_process": [round(c, 2) for c in each_cpu],
        "bench_cpu_s_to_commit": round(own_committed - own_before, 2),
        "raw_chunks_per_s": round(raw, 1),
        "ratio": round(rate / raw, 3) if raw else 0.0,
        "register_s": round(register_s, 2),
        "build_frames_s": round(build_s, 2),
        "rss_kib_steps": steps,
        "rss_kib_end": rss_after,
        "rss_mib_per_1000_phones": round(per_1000, 1),
        "serve_warnings": [ln for ln in serve_log.splitlines() if " WARNING " in ln][:10],
        "serve_command": command,
        "serve_env": " ".join(f"{k}={v}" for k, v in RATE_LIMITS_OFF.items())
        + " (rate limits off), QUAKETAG_ADMIN_KEY=<random>",
        "bench_command": shlex.join(["python", "-m", "bench.ingest", *sys.argv[1:]]),
        "machine": mach,
        "last_line": last_line(args.transport, args.phones, sent, stored, rate, raw),
    }


@contextmanager
def store_url(args: argparse.Namespace, tmp: str) -> Iterator[str]:
    if not args.database_url:
        yield f"sqlite:///{tmp}/quaketag.db"
    elif args.database_url.startswith("postgresql"):
        with postgres_schema(args.database_url) as url:
            yield url
    else:
        yield args.database_url


def label(args: argparse.Namespace) -> str:
    db = "postgresql" if args.database_url else "sqlite"
    tail = "" if args.serve == "serve" else f"-{args.serve}"
    return f"{args.transport}-{db}-{args.phones}x{args.seconds}{tail}"


def describe_machine() -> dict:
    """:func:`bench.assess.machine` plus the versions of the ingest stack."""
    out = machine()
    for pkg in ("eclipse-zenoh", "fastapi", "uvicorn", "sqlalchemy", "httpx", "psycopg"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:  # an optional package (psycopg) is reported as missing
            out[pkg] = "not installed"
    return out


def machine_text(m: dict) -> str:
    """A :func:`describe_machine` record as the ingest benches' reports print it."""
    return (
        f"{m['nproc']} CPUs ({m['cpu']}), Python {m['python']}, zenoh {m['eclipse-zenoh']}, "
        f"FastAPI {m['fastapi']}, uvicorn {m['uvicorn']}, SQLAlchemy {m['sqlalchemy']}, "
        f"psycopg {m.get('psycopg', 'not recorded')}; 1-min load average {m['loadavg_1min']} "
        "at the start"
    )


# ----------------------------------------------------------------------------- report


def spread_text(run: dict) -> str:
    """`` (0.12-0.18 over 5 runs)`` for a run saved as the median of several, else nothing."""
    repeats = run.get("repeats", [])
    if len(repeats) < 2:
        return ""
    ratios = [r["ratio"] for r in repeats]
    return f" ({min(ratios):.2f}-{max(ratios):.2f} over {len(ratios)} runs)"


def _measured(run: dict, key: str) -> str:
    """A run's figure rounded for the table, or a dash for a run saved before it was measured."""
    value = run.get(key)
    return "-" if value is None else f"{value:.0f}"


def markdown(runs: dict[str, dict]) -> str:
    lines = [
        "# Ingest throughput: phones' 1-s chunks into `quaketag serve`",
        "",
        "Command: `.venv/bin/python -m bench.ingest --phones N --seconds T --transport "
        "zenoh|http [--database-url URL]` (module docstring of `bench/ingest.py`). Each "
        "phone sends T chunks of 200 samples (1 s at 200 Hz); every `(device_id, seq)` is "
        "counted in the store afterwards. *chunks/s* = stored / (first send -> last commit); "
        "*raw* = the same sender and payloads into a bare zenoh subscriber (zenoh) or a "
        "do-nothing FastAPI endpoint on uvicorn (http), in the same run. The serve runs with "
        "`QUAKETAG_INGEST_RATE_CHUNKS_PER_S=0` and `QUAKETAG_ENROLL_RATE_PER_MIN=0` (the "
        "per-device ingest and the registration rate limits off). RSS is the "
        "serve process's VmRSS after registration and when the last phone has sent; "
        "the per-1,000-phones figure is that growth over N/1000 (each phone has T s "
        "buffered by the workers; VmRSS also holds what the allocator keeps).",
        "",
        "*End to end* = stored / (first send -> the serve idle again): after the last "
        "commit the workers may still be running queued chunks through the detectors (their "
        "queue holds 10,000 messages, one per device and zenoh batch, so a run of 10,000 "
        "chunks can be committed before the workers are done with it); the serve counts as "
        "idle once it uses under 10 % of a core over 0.5 s. *Serve CPU* = the serve "
        "process's user + system CPU seconds from the first send to idle, per stored chunk "
        "(all threads: ingest, store, workers; for `-api+worker`, the scale-out topology of "
        "`quaketag api` and one `quaketag worker` polling the store, both processes). A "
        "dash: the run predates the measure.",
        "",
        "| run | phones x s | sent | stored | lost | chunks/s | raw chunks/s | ratio | "
        "issue target | end to end chunks/s | serve CPU us/chunk | "
        "RSS MiB start -> end (peak) | RSS MiB / 1000 phones |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key in sorted(runs):
        r = runs[key]
        start = r["rss_kib_steps"][0]["VmRSS"] / 1024
        end = r["rss_kib_end"]["VmRSS"] / 1024
        peak = r["rss_kib_end"]["VmHWM"] / 1024
        lines.append(
            f"| {key} | {r['phones']} x {r['seconds']} | "
            f"{r['sent']} | {r['stored']} | {r['lost']} | **{r['chunks_per_s']:.0f}** | "
            f"{r['raw_chunks_per_s']:.0f} | {r['ratio']:.2f}{spread_text(r)} | {verdict(r)} | "
            f"{_measured(r, 'end_to_end_chunks_per_s')} | "
            f"{_measured(r, 'serve_cpu_us_per_chunk')} | "
            f"{start:.0f} -> {end:.0f} ({peak:.0f}) | {r['rss_mib_per_1000_phones']:.1f} |"
        )
    pairs = [(key, key[: -len("-api")]) for key in sorted(runs) if key.endswith("-api")]
    pairs = [(api, full) for api, full in pairs if full in runs]
    if pairs:
        lines += [
            "",
            "The same load on `quaketag api` (ingest and store only, no workers) shows what the "
            "per-building workers (detection on every stored chunk, in the same process and "
            "GIL) cost:",
            "",
        ]
        for api, full in pairs:
            # end to end where both runs measured it: stored/s alone hides the workers' lag
            key = (
                "end_to_end_chunks_per_s"
                if "end_to_end_chunks_per_s" in runs[api]
                and "end_to_end_chunks_per_s" in runs[full]
                else "chunks_per_s"
            )
            a, f = runs[api][key], runs[full][key]
            what = "end to end" if key != "chunks_per_s" else "stored"
            lines.append(
                f"- {full}: {f:.0f} chunks/s {what} with the workers, {a:.0f} without "
                f"(serve / api = {f / a:.2f})"
            )
    lines += [
        "",
        "Where the time goes (cProfile and per-thread CPU time of `Ingestor.check_many` / "
        "`store_checked` and the workers' bursts in the serve under this bench, and the "
        "serve/api pairs above): per chunk, the frame decode and checks and the SHA-256 (the "
        "zenoh checking thread), the multi-row INSERTs (one binary COPY on PostgreSQL) and "
        "the commit's fsync (the committing thread, one commit per zenoh batch of up to 4,096 "
        "chunks while the next batch is checked; one per HTTP request), then the workers in "
        "the same process: every 0.25 s tick their thread takes what was queued, reads the "
        "noise windows of devices new to "
        "it in one query, and runs all the chunks through the devices' STA/LTA detectors "
        "together (a device's chunks as one piece, all devices in one vectorised call, "
        "`pipeline.trigger.process_many`). In the scale-out topology "
        "(`-api+worker`) the worker instead reads the stored chunks back every poll (a "
        "query for the keys received in the last 10 s, then the new ones' payloads in one "
        "driver query, `service.store.chunks.chunk_frames`) and decodes them again, "
        "which the one-process serve hands over in memory. `python -m bench.ingest_stages` "
        "measures the zenoh stages alone, in one quiet process (`ingest_stages.md`).",
        "",
        "Why the ratio stays near 0.15 (2026-12-15, zenoh 1000 x 60 on `quaketag api`): the "
        "machine, not the GIL, is the limit. `vmstat 1` while sending: 88-92 % of both cores "
        "busy (62 % user, 26 % system); `py-spy --gil`: the GIL held in about 40 % of the "
        "samples; the checking thread waited for samples a third of the time and the "
        "committing thread for batches a fifth. `perf record -a -g` over 2.5 s: of all CPU, "
        "the kernel on behalf of the Python processes 30 % (zeroing fresh pages 11 %, most "
        "of it in the sender; copying SQLite's writes into the page cache 9 %: the WAL and "
        "its checkpoint write each chunk twice, about 195 MB/s for 74 MB/s of chunks), "
        "libpython 19 %, libc 7 %, zenoh's threads 8 %, SQLite 4 %, SHA-256 2 %. The sender "
        "needs about 21 us of CPU a chunk against the serve (`bench_cpu_s_to_commit`) and "
        "8-14 alone (two runs of the bare baseline), which is what that baseline measures: "
        "at the issue's ratio (30,000/s against 120,000) the serve would have about 45 us "
        "of the two cores a chunk, kernel included, and it "
        "uses 57 (`api`) to 79 (`serve`). Tried and left out, no difference within the "
        "runs' spread: zenoh's shared-memory transport off (on by default for messages over "
        "3 kB between peers of one host; 4 alternating pairs of runs) and a collector "
        "threshold of 20,000 (3 pairs).",
        "",
        "RSS of the serve process (VmRSS MiB) as phone groups finish sending:",
        "",
    ]
    for key in sorted(runs):
        steps = ", ".join(
            f"{s['phones_sent']}: {s['VmRSS'] / 1024:.0f}" for s in runs[key]["rss_kib_steps"]
        )
        lines.append(f"- {key}: {steps}")
    lines += ["", "Machines and commands, per run:", ""]
    for key in sorted(runs):
        lines.append(
            f"- {key}: `{runs[key]['bench_command']}`; {machine_text(runs[key]['machine'])}"
        )
    lines.append("")
    return "\n".join(lines)


TARGETS = {"zenoh": (10_000.0, 0.25), "http": (5_000.0, None)}
"""Issue 7's targets on the 2-core machine: (chunks/s stored, ratio to raw), with lost=0."""


def verdict(run_doc: dict) -> str:
    """``met`` or ``missed`` and what the issue asks of this transport (no run of a
    ``--repeat`` may have lost a chunk)."""
    rate, ratio = TARGETS[run_doc["transport"]]
    lost = max([run_doc["lost"], *(r["lost"] for r in run_doc.get("repeats", []))])
    ok = lost == 0 and run_doc["chunks_per_s"] >= rate
    ok = ok and (ratio is None or run_doc["ratio"] >= ratio)
    want = f">= {rate:,.0f}/s" + ("" if ratio is None else f", ratio >= {ratio}") + ", lost 0"
    return f"{'met' if ok else 'missed'} ({want})"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--phones", type=int, required=True)
    ap.add_argument("--seconds", type=int, required=True, help="chunks per phone (1 s each)")
    ap.add_argument("--transport", choices=("zenoh", "http"), required=True)
    ap.add_argument("--database-url", help="SQLAlchemy URL (default: SQLite in a temp folder)")
    ap.add_argument("--phones-per-building", type=int, default=50)
    ap.add_argument("--rss-group", type=int, default=1000, help="phones per RSS reading")
    ap.add_argument("--http-clients", type=int, default=4, help="parallel HTTP senders")
    ap.add_argument(
        "--serve",
        choices=("serve", "api", "api+worker"),
        default="serve",
        help="serve: workers included (default); api: ingest and store only, no workers; "
        "api+worker: the scale-out topology, quaketag api and one quaketag worker process",
    )
    ap.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="runs in a row (each with its own serve, store and baseline); the run of the "
        "median ratio is saved and printed, with every run's rates beside it",
    )
    ap.add_argument("--out-dir", type=Path, default=RESULTS_DIR)
    ap.add_argument("--no-save", action="store_true", help="print only; write no results")
    args = ap.parse_args(argv)
    if args.seconds < 1 or args.seconds > 100:
        ap.error(f"--seconds must be 1..100 (one HTTP request per phone), got {args.seconds}")
    if args.phones < 1 or args.rss_group < 1 or args.http_clients < 1 or args.repeat < 1:
        ap.error("--phones, --rss-group, --http-clients and --repeat must be >= 1")
    return args


def median_run(docs: Sequence[dict]) -> dict:
    """The run of the median ratio (the lower middle of an even count), with
    ``repeats``: every run's chunks/s, raw chunks/s, ratio and loss, in the order run.

    This machine's rates move by a third from one run to the next (the sender and the
    serve share 2 cores with whatever else runs, the disk flushes when it will): one run
    is a sample, the middle of a few is the figure to quote."""
    ordered = sorted(docs, key=lambda d: d["ratio"])
    chosen = dict(ordered[(len(ordered) - 1) // 2])
    chosen["repeats"] = [
        {k: d[k] for k in ("chunks_per_s", "raw_chunks_per_s", "ratio", "lost")} for d in docs
    ]
    return chosen


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    docs = []
    for i in range(args.repeat):
        docs.append(run(args))
        if args.repeat > 1:
            print(f"run {i + 1}/{args.repeat}: {docs[-1]['last_line']}", flush=True)
    doc = median_run(docs)
    if not args.no_save:
        save_run(args.out_dir, "ingest", doc, markdown)
    print(json.dumps({k: doc[k] for k in ("rss_kib_steps", "rss_kib_end")}))
    print(f"serve RSS growth: {doc['rss_mib_per_1000_phones']:.1f} MiB per 1000 phones")
    print(doc["last_line"])


if __name__ == "__main__":
    main()
