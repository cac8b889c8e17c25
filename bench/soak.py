"""Soak bench: N phones each send one 1-s chunk per second into ``quaketag serve`` for minutes.

Issue 7 (item 6) asks whether the service holds a steady real-time load: flat latency, flat
memory, nothing lost. For ``--phones N --minutes M [--transport zenoh|http] [--bucket-min B]``:

1. start ``quaketag serve`` and register N devices through the admin API with the helpers
   of :mod:`bench.ingest` (imported, not copied: free ports, SQLite in a temporary folder,
   the per-device ingest and the registration rate limits off through ``QUAKETAG_`` env);
2. pace the phones like real ones: at every whole second ``t0 + k`` each phone sends its
   chunk ``seq = k`` (200 samples, 1 s at 200 Hz, stamps covering the second just ended,
   quiet noise around gravity) with the project's sender
   (:class:`protocol.zenoh_sender.ZenohSender` or
   :class:`protocol.http_sender.HttpSender`), then the bench sleeps until the next
   second. Each chunk's send time is recorded (``time.time()`` just before the send call),
   and so is how late each second's batch started against its schedule (``send_lag``);
3. commit time, measured without changing the service:

   - zenoh (fire and forget): a poller reads ``(device_id, seq)`` of the rows whose
     ``received_at`` (set by the service just before the commit) is not older than the
     oldest chunk still unseen (minus 0.5 s), every ``POLL_S``; the commit time of a chunk is
     the wall time of the first poll that sees it. This is an upper bound, late by at most
     one poll interval plus the query (``POLL_S`` = 0.1 s). The zenoh ``.../status``
     queryable would need one query per phone per poll (1,000 queries per poll), which
     loads the service more than it measures;
   - http: the answer of ``POST /v1/ingest/chunks`` comes after the commit
     (:mod:`service.api`), so the commit time is the time the answer arrived;

   latency = commit time - send time. A chunk not seen within ``SEEN_WINDOW_S`` of its send
   drops out of the poll window; it still counts as stored if the final count finds it
   (``late_unmeasured``);
4. every ``RSS_EVERY_S`` (10 s) the serve process's ``VmRSS`` and its two parts
   ``RssAnon`` (heaps, arenas, anonymous maps: what the process allocated) and ``RssFile``
   (mapped files: the interpreter, the libraries), from ``/proc/<pid>/status`` (the rest
   of ``VmRSS`` is ``RssShmem``, shared memory), and its open file descriptors (entries of
   ``/proc/<pid>/fd``);
5. after the last second, wait until every chunk is seen (or nothing new for ``STALL_S``),
   then count every ``(device_id, seq)`` in the store (:func:`bench.ingest.stored_keys`).

Per bucket of ``--bucket-min`` minutes (by send time): chunks sent, stored, lost, latency
p50/p99/max, RSS (and RssAnon, RssFile) min/max/last, FDs min/max/last. Pass criteria
(:func:`verdicts`):

- latency flat: the last bucket's p99 is within 2x of the first bucket's p99, or within
  +100 ms of it;
- RSS flat: over every sample after the first bucket (warm-up), max <= 1.10 x min;
- zero loss: every chunk sent is in the store at the end.

Reported with the RSS verdict, not judged: the RSS slope, MiB per hour, the least-squares
line through the same samples (RELIABILITY_TESTS A6): a leak shows as a slope that a
short run's 10 % band may still hide.

The last line printed is ``soak transport=<t> phones=<N> minutes=<M> sent=<n> stored=<n>
lost=<n> p99_first_ms=<x> p99_last_ms=<y> rss_mib_min=<a> rss_mib_max=<b>
rss_slope_mib_per_h=<s> verdict=PASS|FAIL``.
Each run is merged into bench/results/soak.json under its label; bench/results/soak.md is
rewritten from it, with the machine (:func:`bench.ingest.describe_machine`, which extends
:func:`bench.assess.machine`) and the exact command.

Run: ``.venv/bin/python -m bench.soak --phones 1000 --minutes 30``.
"""

from __future__ import annotations

import argparse
import math
import os
import secrets
import shlex
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from bench.ingest import (
    FS_HZ,
    RATE_LIMITS_OFF,
    SAMPLES_PER_CHUNK,
    STALL_S,
    STEP_NS,
    describe_machine,
    machine_text,
    phones_of,
    register,
    serve,
    stored_keys,
)
from bench.paths import RESULTS_DIR, save_run

POLL_S = 0.1
"""Interval of the store poll that finds commit times over zenoh, s (the latency resolution)."""
RSS_EVERY_S = 10.0
"""Interval of the serve's memory and FD count samples, s."""
MEMORY_FIELDS = {"VmRSS": "rss_kib", "RssAnon": "anon_kib", "RssFile": "file_kib"}
"""``/proc/<pid>/status`` fields sampled (KiB) and their keys in a sample."""
MEMORY_COLUMNS = (("rss_kib", "rss_mib"), ("anon_kib", "anon_mib"), ("file_kib", "file_mib"))
"""Sample keys (KiB) and the bucket statistics' names (MiB)."""
SEEN_WINDOW_S = 60.0
"""A chunk unseen this long after its send leaves the poll window (still counted at the end)."""
WINDOW_MARGIN_S = 0.5
"""The poll reads rows received this much before the oldest unseen send, s (``received_at``
is set by the service after the send, on the same clock)."""
P99_FACTOR = 2.0
P99_SLACK_MS = 100.0
RSS_TOLERANCE = 0.10
LAST_LINE = (
    "soak transport={transport} phones={phones} minutes={minutes:g} sent={sent} "
    "stored={stored} lost={lost} p99_first_ms={p99_first} p99_last_ms={p99_last} "
    "rss_mib_min={rss_min} rss_mib_max={rss_max} rss_slope_mib_per_h={rss_slope} "
    "verdict={verdict}"
)


# ----------------------------------------------------------------------------- pure parts


def _fmt(x: float | None, digits: int = 1) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}"


def _fmt_signed(x: float | None, digits: int = 1) -> str:
    # + 0.0 turns the -0.0 of a slope a rounding error below zero into +0.0
    return "n/a" if x is None else f"{round(x, digits) + 0.0:+.{digits}f}"


def _min_max_last(bucket: dict, name: str, digits: int = 1, sep: str = " / ") -> str:
    """A bucket's ``<name>_min``, ``_max`` and ``_last`` (n/a where a run has none)."""
    return sep.join(_fmt(bucket.get(f"{name}_{w}"), digits) for w in ("min", "max", "last"))


def bucket_stats(
    send_s: np.ndarray,
    commit_s: np.ndarray,
    stored: np.ndarray,
    t0: float,
    bucket_s: float,
    n_buckets: int,
    samples: list[dict],
    lag_s: np.ndarray | None = None,
) -> list[dict]:
    """Per-bucket statistics of a soak run.

    ``send_s``, ``commit_s`` (NaN: commit not observed) and ``stored`` (bool: in the store at
    the end) are arrays of one shape, one entry per chunk; NaN ``send_s`` marks a chunk never
    sent. A chunk belongs to bucket ``floor((send - t0) / bucket_s)``. ``samples`` are
    ``{"t_s", "rss_kib", "anon_kib", "file_kib", "fds", "load1"}`` readings (the memory in
    KiB), bucketed by ``t_s`` the same way;
    ``lag_s`` is each second's batch start minus its schedule, indexed by second from ``t0``.
    """
    send = np.asarray(send_s, dtype=float).ravel()
    commit = np.asarray(commit_s, dtype=float).ravel()
    kept = np.asarray(stored, dtype=bool).ravel()
    was_sent = ~np.isnan(send)
    index = np.full(send.shape, -1, dtype=np.int64)
    index[was_sent] = np.floor((send[was_sent] - t0) / bucket_s).astype(np.int64)
    index = np.clip(index, -1, n_buckets - 1)  # a batch that ran late into the end: last bucket
    out = []
    for k in range(n_buckets):
        mask = was_sent & (index == k)
        seen = mask & kept & ~np.isnan(commit)
        lat_ms = 1000.0 * (commit[seen] - send[seen])
        n_sent, n_stored = int(mask.sum()), int((mask & kept).sum())
        row = {
            "bucket": k,
            "start_min": round(k * bucket_s / 60.0, 3),
            "sent": n_sent,
            "stored": n_stored,
            "lost": n_sent - n_stored,
            "latency_n": int(seen.sum()),
            "late_unmeasured": n_stored - int(seen.sum()),
            "p50_ms": float(np.percentile(lat_ms, 50)) if lat_ms.size else None,
            "p99_ms": float(np.percentile(lat_ms, 99)) if lat_ms.size else None,
            "max_ms": float(lat_ms.max()) if lat_ms.size else None,
        }
        inside = [s for s in samples if math.floor((s["t_s"] - t0) / bucket_s) == k]
        columns = [(key, name, 1024.0) for key, name in MEMORY_COLUMNS] + [("fds", "fds", 1.0)]
        for key, name, scale in columns:
            values = [s[key] / scale for s in inside]
            row[f"{name}_min"] = min(values) if values else None
            row[f"{name}_max"] = max(values) if values else None
            row[f"{name}_last"] = values[-1] if values else None
        loads = [s["load1"] for s in inside if "load1" in s]
        row["load1_max"] = max(loads) if loads else None
        if lag_s is not None:
            seconds = np.asarray(lag_s, dtype=float)
            part = seconds[int(k * bucket_s) : int((k + 1) * bucket_s)]
            part = part[~np.isnan(part)]
            row["send_lag_max_ms"] = float(1000.0 * part.max()) if part.size else None
        out.append(row)
    return out


def rss_slope_mib_per_h(samples: list[dict], since_s: float) -> float | None:
    """Slope of the least-squares line through the VmRSS samples taken at ``since_s`` or
    later, MiB per hour; None with fewer than two."""
    after = [s for s in samples if s["t_s"] >= since_s]
    if len(after) < 2:
        return None
    t_h = np.array([s["t_s"] for s in after]) / 3600.0
    rss_mib = np.array([s["rss_kib"] for s in after]) / 1024.0
    return float(np.polyfit(t_h - t_h[0], rss_mib, 1)[0])


def verdicts(buckets: list[dict], samples: list[dict], t0: float, bucket_s: float) -> dict:
    """PASS/FAIL of the three criteria (module docstring): ``{name: {"ok", "detail"}}``; the
    RSS entry also carries ``slope_mib_per_h`` (:func:`rss_slope_mib_per_h`, not judged)."""
    first, last = buckets[0]["p99_ms"], buckets[-1]["p99_ms"]
    if first is None or last is None:
        lat = {"ok": False, "detail": "no latency measured in the first or the last bucket"}
    else:
        ok = last <= P99_FACTOR * first or last <= first + P99_SLACK_MS
        lat = {
            "ok": bool(ok),
            "detail": f"p99 first {first:.1f} ms, last {last:.1f} ms (limit: "
            f"<= {P99_FACTOR:g}x = {P99_FACTOR * first:.1f} ms or <= +{P99_SLACK_MS:g} ms = "
            f"{first + P99_SLACK_MS:.1f} ms)",
        }
    after = [s["rss_kib"] / 1024.0 for s in samples if s["t_s"] >= t0 + bucket_s]
    slope = rss_slope_mib_per_h(samples, t0 + bucket_s)
    if not after:
        rss = {"ok": False, "detail": "no RSS sample after the first (warm-up) bucket"}
    else:
        lo, hi = min(after), max(after)
        rss = {
            "ok": bool(hi <= (1.0 + RSS_TOLERANCE) * lo),
            "detail": f"after warm-up {lo:.1f} .. {hi:.1f} MiB over {len(after)} samples "
            f"(+{100.0 * (hi / lo - 1.0):.1f} %, limit +{100 * RSS_TOLERANCE:.0f} %); slope "
            f"{_fmt_signed(slope)} MiB/h (least squares, not judged)",
        }
    rss["slope_mib_per_h"] = slope
    sent = sum(b["sent"] for b in buckets)
    lost = sum(b["lost"] for b in buckets)
    loss = {"ok": lost == 0, "detail": f"{lost} of {sent} chunks not in the store at the end"}
    return {"latency_p99_flat": lat, "rss_flat": rss, "zero_loss": loss}


def last_line(
    transport: str, phones: int, minutes: float, buckets: list[dict], checks: dict
) -> str:
    """The bench's last line (module docstring); ``verdict`` is PASS only if every check is."""
    after = [b for b in buckets[1:] if b["rss_mib_min"] is not None]
    return LAST_LINE.format(
        transport=transport,
        phones=phones,
        minutes=minutes,
        sent=sum(b["sent"] for b in buckets),
        stored=sum(b["stored"] for b in buckets),
        lost=sum(b["lost"] for b in buckets),
        p99_first=_fmt(buckets[0]["p99_ms"]),
        p99_last=_fmt(buckets[-1]["p99_ms"]),
        rss_min=_fmt(min(b["rss_mib_min"] for b in after)) if after else "n/a",
        rss_max=_fmt(max(b["rss_mib_max"] for b in after)) if after else "n/a",
        rss_slope=_fmt_signed(checks["rss_flat"]["slope_mib_per_h"]),
        verdict="PASS" if all(c["ok"] for c in checks.values()) else "FAIL",
    )


# ----------------------------------------------------------------------------- phones


def second_of_frames(device_ids: list[str], seq: int, t_end_ns: int, rng: np.random.Generator):
    """Every phone's chunk ``seq``: 200 samples ending one step before ``t_end_ns``.

    An adapter: :func:`bench.ingest.chunks_of` builds all of one phone's chunks at once (30
    minutes of 1,000 phones would be 8.6 GB); here one second of every phone is built
    just in time, with the same noise (0.02 m/s^2 around gravity) and wire frames.
    """
    from pipeline.units import STANDARD_GRAVITY_M_S2
    from protocol.wire import Frame, FrameKind

    acc = rng.normal(0.0, 0.02, size=(len(device_ids), SAMPLES_PER_CHUNK, 3))
    acc[:, :, 2] += STANDARD_GRAVITY_M_S2
    stamps = t_end_ns - STEP_NS * np.arange(SAMPLES_PER_CHUNK, 0, -1, dtype=np.int64)
    return [Frame(FrameKind.CHUNK, d, seq, stamps, acc[i]) for i, d in enumerate(device_ids)]


def declare_publishers(sender, devices) -> None:
    """Declare every phone's chunk publisher before the clock starts, as a phone does at boot.

    An adapter over ``ZenohSender._publisher`` (private): otherwise the first second would
    also wait for 1,000 publishers to match the service's subscriber.
    """
    from protocol.keys import CHUNK, device_key

    for d in devices:
        sender._publisher(device_key(d.building_id, d.floor, d.device_id, CHUNK))


# ----------------------------------------------------------------------------- probes


def memory_kib(status_text: str) -> dict[str, int]:
    """The :data:`MEMORY_FIELDS` of a ``/proc/<pid>/status`` text, KiB, by sample key."""
    out = {}
    for line in status_text.splitlines():
        field, _, value = line.partition(":")
        if field in MEMORY_FIELDS:
            out[MEMORY_FIELDS[field]] = int(value.split()[0])
    missing = [field for field, key in MEMORY_FIELDS.items() if key not in out]
    if missing:
        raise ValueError(f"/proc/<pid>/status has no {', '.join(missing)} (Linux >= 4.5 has)")
    return out


class Sampler(threading.Thread):
    """The serve's memory (:data:`MEMORY_FIELDS`), its open FDs and the 1-min load average
    every ``RSS_EVERY_S``."""

    def __init__(self, pid: int) -> None:
        super().__init__(daemon=True)
        self.pid, self.samples, self.stop = pid, [], threading.Event()

    def run(self) -> None:
        while True:
            try:
                fds = len(os.listdir(f"/proc/{self.pid}/fd"))
                memory = memory_kib(Path(f"/proc/{self.pid}/status").read_text())
            except OSError:  # the serve exited; the run reports it
                return
            load1 = os.getloadavg()[0]  # the machine is shared: how busy it was
            self.samples.append({"t_s": time.time(), **memory, "fds": fds, "load1": load1})
            if self.stop.wait(RSS_EVERY_S):
                return


class CommitPoller(threading.Thread):
    """First-seen times of stored ``(device_id, seq)`` (module docstring, step 3)."""

    def __init__(self, engine, index: dict[str, int], send_s: np.ndarray, commit_s: np.ndarray):
        super().__init__(daemon=True)
        self.engine, self.index, self.send_s, self.commit_s = engine, index, send_s, commit_s
        self.stop, self.low, self.polls, self.errors = threading.Event(), 0, 0, []

    def since(self, now: float) -> float:
        """The oldest send still unseen minus a margin; sends older than ``SEEN_WINDOW_S`` drop."""
        while self.low < len(self.send_s):
            sent = ~np.isnan(self.send_s[self.low])
            unseen = sent & np.isnan(self.commit_s[self.low])
            if unseen.any():
                oldest = float(np.nanmin(self.send_s[self.low][unseen]))
                if now - oldest <= SEEN_WINDOW_S:
                    return oldest - WINDOW_MARGIN_S
            elif not sent.all():
                break  # every chunk sent so far is seen; this second is not fully sent yet
            self.low += 1
        return now - WINDOW_MARGIN_S

    def run(self) -> None:
        from sqlalchemy import select

        from service.store.models import Chunk

        with self.engine.connect() as conn:
            while not self.stop.is_set():
                since = datetime.fromtimestamp(self.since(time.time()), UTC)
                try:
                    rows = conn.execute(
                        select(Chunk.device_id, Chunk.seq).where(Chunk.received_at >= since)
                    ).all()
                    conn.rollback()  # a fresh snapshot for the next poll
                except Exception as exc:  # a busy store: report, keep polling
                    self.errors.append(repr(exc))
                    conn.rollback()
                    time.sleep(POLL_S)
                    continue
                now = time.time()
                for device_id, seq in rows:
                    i = self.index.get(device_id)
                    if i is not None and seq < len(self.commit_s):
                        if np.isnan(self.commit_s[seq, i]):
                            self.commit_s[seq, i] = now
                self.polls += 1
                time.sleep(POLL_S)

    def all_seen(self, n_seconds: int) -> int:
        sent = ~np.isnan(self.send_s[:n_seconds])
        return int((sent & ~np.isnan(self.commit_s[:n_seconds])).sum())


# ----------------------------------------------------------------------------- one run


def pace(seconds: int, t0: float, send_second, lag_s: np.ndarray, alive) -> None:
    """``send_second(k)`` at ``t0 + k`` for every k; a late batch starts at once (lag kept)."""
    for k in range(seconds):
        wait = t0 + k - time.time()
        if wait > 0:
            time.sleep(wait)
        lag_s[k] = time.time() - (t0 + k)
        send_second(k)
        if k % 10 == 0 and not alive():
            raise RuntimeError(f"quaketag serve exited during second {k}")
        if k % 60 == 0:
            print(f"second {k}/{seconds}: lag {1000 * lag_s[k]:.0f} ms", flush=True)


def run(args: argparse.Namespace) -> dict:
    from protocol.http_sender import HttpSender
    from protocol.senders import DeliveryError, DeviceRef
    from protocol.zenoh_sender import ZenohSender
    from service.store.db import make_engine

    mach = describe_machine()
    seconds = round(args.minutes * 60)
    bucket_s = args.bucket_min * 60.0
    n_buckets = math.ceil(seconds / bucket_s)
    phones = phones_of(args.phones, args.phones_per_building)
    ids = [p.device_id for p in phones]
    index = {d: i for i, d in enumerate(ids)}
    send_s = np.full((seconds, len(phones)), np.nan)
    commit_s = np.full((seconds, len(phones)), np.nan)
    lag_s = np.full(seconds, np.nan)
    errors: list[str] = []
    admin_key = secrets.token_urlsafe(16)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("QUAKETAG_", "ZENOH_"))}
    env |= {"QUAKETAG_ADMIN_KEY": admin_key, **RATE_LIMITS_OFF}
    rng = np.random.default_rng(7)
    with tempfile.TemporaryDirectory(prefix="bench-soak-") as tmp:
        url = f"sqlite:///{tmp}/quaketag.db"
        with serve(url, Path(tmp), env) as svc:
            tokens = register(svc["api"], admin_key, phones)
            devices = [
                DeviceRef(p.device_id, p.building_id, p.floor, tokens[p.device_id]) for p in phones
            ]
            engine = make_engine(url)
            sampler = Sampler(svc["pid"])
            poller = CommitPoller(engine, index, send_s, commit_s)
            pool = local = zsender = None
            senders: list = []
            try:
                if args.transport == "zenoh":
                    zsender = ZenohSender([svc["zenoh"]])
                    declare_publishers(zsender, devices)

                    def send_second(k: int) -> None:
                        frames = second_of_frames(ids, k, time.time_ns(), rng)
                        for i, d in enumerate(devices):
                            send_s[k, i] = time.time()
                            try:
                                zsender.send_chunks(d, [frames[i]])
                            except Exception as exc:  # counted as loss, reported
                                errors.append(f"{d.device_id} seq {k}: {exc!r}")

                    poller.start()
                else:
                    pool = ThreadPoolExecutor(args.http_clients)
                    local = threading.local()

                    def post_part(k: int, part: list[int], frames) -> None:
                        if not hasattr(local, "sender"):
                            local.sender = HttpSender(svc["api"], batch=1)
                            senders.append(local.sender)
                        for i in part:
                            send_s[k, i] = time.time()
                            try:
                                local.sender.send_chunks(devices[i], [frames[i]])
                                commit_s[k, i] = time.time()  # the answer comes after commit
                            except DeliveryError as exc:
                                errors.append(f"{ids[i]} seq {k}: {exc}")

                    def send_second(k: int) -> None:
                        frames = second_of_frames(ids, k, time.time_ns(), rng)
                        n = args.http_clients
                        parts = [list(range(len(ids)))[j::n] for j in range(n)]
                        for f in [pool.submit(post_part, k, p, frames) for p in parts]:
                            f.result()

                print(
                    f"serve pid {svc['pid']}: {len(devices)} devices registered; "
                    f"{args.phones} phones x {seconds} s over {args.transport}",
                    flush=True,
                )
                sampler.start()
                t0 = math.ceil(time.time()) + 1.0
                pace(seconds, t0, send_second, lag_s, lambda: Path(f"/proc/{svc['pid']}").exists())
                t_sent = time.time()
                if args.transport == "zenoh":
                    last_n, last_change = -1, time.time()
                    while time.time() - last_change <= STALL_S:
                        n = poller.all_seen(seconds)
                        if n != last_n:
                            last_n, last_change = n, time.time()
                        if n >= seconds * len(ids) - len(errors):
                            break
                        time.sleep(POLL_S)
                drain_s = time.time() - t_sent
                sampler.stop.set()
                sampler.join()
                poller.stop.set()
                if poller.is_alive():
                    poller.join()
                keys = stored_keys(engine)
            finally:
                if pool is not None:
                    pool.shutdown()
                    for s in senders:
                        s.close()
                if zsender is not None:
                    zsender.close()
                engine.dispose()
            serve_log = svc["log"].read_text()
            command = svc["command"]
    stored = np.zeros(send_s.shape, dtype=bool)
    for device_id, seq in keys:
        if device_id in index and 0 <= seq < seconds:
            stored[seq, index[device_id]] = True
    samples = sampler.samples
    buckets = bucket_stats(send_s, commit_s, stored, t0, bucket_s, n_buckets, samples, lag_s)
    checks = verdicts(buckets, samples, t0, bucket_s)
    return {
        "label": f"{args.transport}-sqlite-{args.phones}x{args.minutes:g}min",
        "transport": args.transport,
        "database": "sqlite",
        "phones": args.phones,
        "minutes": args.minutes,
        "bucket_min": args.bucket_min,
        "fs_hz": FS_HZ,
        "sent": int((~np.isnan(send_s)).sum()),
        "stored": int(stored.sum()),
        "lost": int((~np.isnan(send_s)).sum() - (stored & ~np.isnan(send_s)).sum()),
        "send_errors": len(errors),
        "send_errors_first": errors[:5],
        "drain_s": round(drain_s, 2),
        "commit_time_by": "store poll every 0.1 s (received_at window)"
        if args.transport == "zenoh"
        else "HTTP answer (after commit)",
        "poll_errors": poller.errors[:5],
        "buckets": buckets,
        "rss_samples": [{**s, "t_s": round(s["t_s"] - t0, 1)} for s in samples],
        "checks": checks,
        "serve_warnings": [ln for ln in serve_log.splitlines() if " WARNING " in ln][:10],
        "serve_command": command,
        "serve_env": " ".join(f"{k}={v}" for k, v in RATE_LIMITS_OFF.items())
        + " (rate limits off), QUAKETAG_ADMIN_KEY=<random>",
        "bench_command": shlex.join(["python", "-m", "bench.soak", *sys.argv[1:]]),
        "machine": mach,
        "machine_note": "shared 2-core machine: other helpers' tests and benches ran at the same "
        "time (the 1-min load average at the start, and its maximum per bucket)",
        "last_line": last_line(args.transport, args.phones, args.minutes, buckets, checks),
    }


# ----------------------------------------------------------------------------- report


def markdown(runs: dict[str, dict]) -> str:
    lines = [
        "# Soak: phones sending 1-s chunks in real time into `quaketag serve`",
        "",
        "Command: `.venv/bin/python -m bench.soak --phones N --minutes M [--transport "
        "zenoh|http] [--bucket-min B]` (module docstring of `bench/soak.py`). Each phone sends "
        "one chunk of 200 samples (1 s at 200 Hz) per second, paced on whole seconds, into a "
        "running `quaketag serve` (SQLite, rate limits off). Latency = commit - send: over "
        "zenoh the commit time is the first store poll (every 0.1 s, on `received_at`) that "
        "sees the row, an upper bound late by up to one poll; over http it is the answer's "
        "arrival (the service answers after commit). *lost* = sent - stored, counted per "
        "`(device_id, seq)` in the store at the end. RSS (VmRSS, and its parts RssAnon: "
        "allocated memory, and RssFile: mapped files) and open FDs of the serve "
        "process are sampled every 10 s, with the machine's 1-min load average. *send lag* "
        "= how late a second's batch started against its schedule (the bench's own "
        "pacing). The machine is shared: other sessions' tests and benches ran at the same "
        "time.",
        "",
        "Criteria: p99 flat (last bucket's p99 <= 2x the first's, or <= first + 100 ms); "
        "RSS flat (max <= 1.10 x min over the samples after the first bucket); zero loss. "
        "The RSS slope (least squares over the same samples, MiB/h) is reported, not judged "
        "(runs before it was added have none, nor RssAnon/RssFile).",
    ]
    for key in sorted(runs):
        r = runs[key]
        m = r["machine"]
        lines += [
            "",
            f"## {key}",
            "",
            f"`{r['bench_command']}`: {r['sent']} sent, {r['stored']} stored, {r['lost']} lost, "
            f"{r['send_errors']} send errors; drain after the last second {r['drain_s']} s.",
            "",
            "| bucket (min from) | sent | stored | lost | p50 ms | p99 ms | max ms | "
            "RSS MiB min / max / last | RssAnon MiB min / max / last | "
            "RssFile MiB min / max / last | FDs min / max / last | send lag max ms | "
            "load 1-min max |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for b in r["buckets"]:
            lines.append(
                f"| {b['start_min']:g} | {b['sent']} | {b['stored']} | {b['lost']} | "
                f"{_fmt(b['p50_ms'])} | {_fmt(b['p99_ms'])} | {_fmt(b['max_ms'])} | "
                f"{_min_max_last(b, 'rss_mib')} | {_min_max_last(b, 'anon_mib')} | "
                f"{_min_max_last(b, 'file_mib')} | {_min_max_last(b, 'fds', 0)} | "
                f"{_fmt(b.get('send_lag_max_ms'))} | {_fmt(b.get('load1_max'), 2)} |"
            )
        lines.append("")
        for name, c in r["checks"].items():
            lines.append(f"- {name}: **{'PASS' if c['ok'] else 'FAIL'}** ({c['detail']})")
        lines += [
            "",
            f"Machine: {machine_text(m)}; {r['machine_note']}. Serve: `{r['serve_command']}` "
            f"with {r['serve_env']}.",
            "",
            f"Last line: `{r['last_line']}`",
        ]
    lines.append("")
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--phones", type=int, required=True)
    ap.add_argument("--minutes", type=float, required=True)
    ap.add_argument("--transport", choices=("zenoh", "http"), default="zenoh")
    ap.add_argument("--bucket-min", type=float, default=5.0, help="minutes per report bucket")
    ap.add_argument("--phones-per-building", type=int, default=50)
    ap.add_argument("--http-clients", type=int, default=8, help="parallel HTTP senders")
    ap.add_argument("--out-dir", type=Path, default=RESULTS_DIR)
    ap.add_argument("--no-save", action="store_true", help="print only; write no results")
    args = ap.parse_args(argv)
    if args.phones < 1 or args.http_clients < 1:
        ap.error("--phones and --http-clients must be >= 1")
    if not args.bucket_min > 0 or args.minutes < 2 * args.bucket_min:
        ap.error(
            f"--minutes ({args.minutes:g}) must cover at least two buckets of --bucket-min "
            f"({args.bucket_min:g}): the first is the warm-up the criteria compare against"
        )
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    doc = run(args)
    if not args.no_save:
        save_run(args.out_dir, "soak", doc, markdown)
    for b in doc["buckets"]:
        print(
            f"bucket {b['start_min']:g} min: sent {b['sent']} stored {b['stored']} lost "
            f"{b['lost']} p50 {_fmt(b['p50_ms'])} p99 {_fmt(b['p99_ms'])} max "
            f"{_fmt(b['max_ms'])} ms; RSS MiB {_min_max_last(b, 'rss_mib', sep='/')} (anon "
            f"{_min_max_last(b, 'anon_mib', sep='/')}, file "
            f"{_min_max_last(b, 'file_mib', sep='/')}); FDs "
            f"{_min_max_last(b, 'fds', 0, sep='/')}; send lag max "
            f"{_fmt(b.get('send_lag_max_ms'))} ms; load max {_fmt(b.get('load1_max'), 2)}",
            flush=True,
        )
    for name, c in doc["checks"].items():
        print(f"{'PASS' if c['ok'] else 'FAIL'} {name}: {c['detail']}")
    print(doc["last_line"])


if __name__ == "__main__":
    main()
