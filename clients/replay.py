"""``quaketag replay``: play a folder of recordings into a running service, as its phones would.

For a CONTRACT §1-2 folder (``quaketag simulate`` writes them):

1. **register** the building (``POST /v1/buildings``, admin key) and every
   phone (``POST /v1/devices``), which returns each phone's token;
2. **shift** the stamps to the present by a whole number of seconds ``S``
   (the recordings may be from the past or, simulated, from the future, and
   the service refuses stamps more than ``max_future_skew_s`` ahead of its
   clock). ``--speed max``: the folder's latest stamp maps to now,
   ``S = floor(now - t_last)``, so every stamp is in the past; ``--speed 1``:
   its earliest stamp maps to now, ``S = floor(now - t_first)``, and each
   message goes out when the wall clock reaches its last (shifted) stamp, as a
   live phone would send it. A whole-second shift keeps every stamp's
   fraction, so the chain sees the same sample grid as ``quaketag assess`` on
   the folder;
3. **noise**: each phone's first ``noise_s`` (10 s) as one noise message
   (rows whose stamp does not increase are left out: the window is only
   statistics), sent before its chunks at ``--speed max`` and when its window
   is complete at ``--speed 1``;
4. **chunks** of about ``chunk_s`` (1 s) in the file's row order, a new chunk
   also at every repeated or backwards stamp (the wire wants stamps that
   increase inside a chunk), numbered from seq 0 per phone. All phones'
   chunks go out interleaved in stamp order, like a fleet of phones; over
   HTTP at ``--speed max`` a phone's chunks of each ``batch_s`` (5 s) slice
   go in one request;
   With ``--upload triggered`` a phone sends, as a phone that cannot stream all day
   would (CONTRACT §7), its noise window and then only the chunks around its own
   trigger (:func:`upload_window`): from ``pre_trigger_s`` (its ring buffer,
   default 2 s) before its first trigger to ``POST_SHAKING_S`` after its last
   trigger ends; a phone that never triggers sends its noise window only;
5. **confirm**: over HTTP every answer lists the stored seqs (the answer
   comes after commit); over zenoh (fire and forget) the replay polls each
   device's ``status`` key (:mod:`protocol.keys`) until every seq is
   stored, resends what is missing once, and fails if anything is still
   missing, with the refusals the service reported. Noise windows are
   confirmed too (``noise_stored``), at ``--speed max`` before any chunk
   goes out: the service stores noise and chunks on separate threads, and a
   triggered phone's detector must be armed by its noise, not by its shaking.

:func:`replay` returns a :class:`ReplayReport` and raises
:class:`ReplayError` (with a sentence saying what failed) otherwise.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

from pipeline import contract, io
from pipeline.trigger import StaLta
from pipeline.units import NS_PER_S
from protocol.senders import DeliveryError, DeviceRef, Loopback, Sender, open_sender
from protocol.wire import Frame, FrameKind

SPEEDS = ("1", "max")
UPLOADS = ("stream", "triggered")

PHONE_TRIGGER = {"sta_s": 1.0, "lta_s": 10.0, "trigger_ratio": 4.0, "detrigger_ratio": 1.5}
"""The phone's own STA/LTA (:class:`pipeline.trigger.StaLta`), the service's defaults."""

POST_SHAKING_S = 10.0
"""A triggered phone uploads until this long after its last trigger ends (CONTRACT §7)."""

MAX_PRE_TRIGGER_S = 10.0
"""The longest ring buffer CONTRACT §7 allows before a phone's trigger."""
CONFIRM_TIMEOUT_S = 30.0
"""Over zenoh: how long to wait for the stored-seq count to grow before giving up."""


class ReplayError(RuntimeError):
    """The replay could not get every chunk accepted (or could not start)."""


@dataclass
class Phone:
    """One phone of the folder, ready to send."""

    device: DeviceRef
    noise: Frame | None
    chunks: list[Frame]


@dataclass
class ReplayReport:
    building_id: str
    devices: int
    chunks: int
    samples: int
    shift_s: int
    elapsed_s: float
    skipped: list[str] = field(default_factory=list)

    def line(self) -> str:
        return (
            f"replayed {self.building_id}: {self.devices} phones, {self.chunks} chunks "
            f"({self.samples} samples) accepted in {self.elapsed_s:.1f} s; stamps shifted by "
            f"{self.shift_s:+d} s"
        )


# ---------------------------------------------------------------------------- folder


@dataclass
class _Recording:
    stem: str
    doc: dict
    recording: io.PhoneRecording


def read_recordings(folder: Path) -> tuple[dict, list[_Recording], list[str]]:
    """The building document, the readable recordings (by stem) and what was skipped."""
    if not folder.is_dir():
        raise ReplayError(f"{folder} is not a folder")
    building_path = folder / contract.BUILDING_FILE
    try:
        building_doc = json.loads(building_path.read_text(encoding="utf-8"))
        building = io.Building.from_dict(building_doc)
    except (OSError, ValueError) as exc:
        raise ReplayError(f"{building_path}: {exc}") from exc
    out, skipped = [], []
    for csv in sorted(folder.glob("*.csv")):
        meta = csv.with_suffix(".json")
        if not meta.is_file():
            skipped.append(f"{csv.name}: no {meta.name} beside it")
            continue
        try:
            recording = io.read_recording(csv, meta, building=building)
            doc = json.loads(meta.read_text(encoding="utf-8"))
            sidecar = folder / f"{csv.stem}{contract.CALIBRATION_SUFFIX}"
            if sidecar.is_file():  # registered with the device; the data goes as recorded
                doc["calibration"] = json.loads(sidecar.read_text(encoding="utf-8"))
        except ValueError as exc:
            skipped.append(f"{csv.name}: {exc}")
            continue
        out.append(_Recording(csv.stem, doc, recording))
    if not out:
        raise ReplayError(f"{folder}: no readable recording")
    return building_doc, out, skipped


def to_ns(time_s: np.ndarray, shift_s: int) -> np.ndarray:
    """Epoch seconds to int64 ns, shifted by a whole number of seconds."""
    return np.round(np.asarray(time_s, dtype=np.float64) * NS_PER_S).astype(np.int64) + (
        int(shift_s) * NS_PER_S
    )


def noise_frame(device_id: str, time_ns: np.ndarray, acc: np.ndarray, noise_s: float) -> Frame:
    """The first ``noise_s`` of a recording and the row just past it (so the window spans at
    least ``noise_s``, CONTRACT §1, unless a gap follows), rows with a non-increasing stamp
    left out."""
    end_ns = time_ns[0] + int(noise_s * NS_PER_S)
    inside = np.flatnonzero(time_ns < end_ns)
    after = inside[-1] + 1
    if after < time_ns.size and time_ns[after] <= end_ns + NS_PER_S:
        inside = np.append(inside, after)
    keep = [int(inside[0])]
    for i in inside[1:]:
        if time_ns[i] > time_ns[keep[-1]]:
            keep.append(int(i))
    return Frame(FrameKind.NOISE, device_id, 0, time_ns[keep], acc[keep])


def upload_window(
    time_ns: np.ndarray,
    acc: np.ndarray,
    fs_hz: float,
    noise: Frame | None,
    pre_trigger_s: float,
) -> tuple[int, int] | None:
    """``[first, last]`` stamps (ns) a phone uploading around its own trigger sends; None
    when it never triggers.

    The phone runs :data:`PHONE_TRIGGER` over its record, armed by its noise window when it
    has one; it keeps ``pre_trigger_s`` of ring buffer before its first trigger and stops
    :data:`POST_SHAKING_S` after its last trigger ends (a trigger still on at the end of the
    record ends there).
    """
    trigger = StaLta(fs_hz=fs_hz, **PHONE_TRIGGER)
    if noise is not None:
        trigger.set_noise(np.mean(noise.acc_m_s2, axis=0), np.std(noise.acc_m_s2, axis=0))
    order = np.flatnonzero(np.diff(time_ns, prepend=time_ns[0] - 1) > 0)  # increasing stamps
    fired = trigger.process(time_ns[order], np.asarray(acc, dtype=float)[order])
    if not fired:
        return None
    last_off = max(t.end_ns(int(time_ns[order[-1]])) for t in fired)
    start = fired[0].on_ns - round(pre_trigger_s * NS_PER_S)
    return start, last_off + round(POST_SHAKING_S * NS_PER_S)


def chunk_frames(
    device_id: str, time_ns: np.ndarray, acc: np.ndarray, chunk_s: float, max_samples: int
) -> list[Frame]:
    """Chunks of about ``chunk_s`` in row order; a new one at every non-increasing stamp."""
    span_ns = int(chunk_s * NS_PER_S)
    frames: list[Frame] = []
    start = 0
    n = time_ns.size
    for i in range(1, n + 1):
        if i < n:
            steps_back = time_ns[i] <= time_ns[i - 1]
            full = time_ns[i] - time_ns[start] >= span_ns or i - start >= max_samples
            if not (steps_back or full):
                continue
        frames.append(
            Frame(FrameKind.CHUNK, device_id, len(frames), time_ns[start:i], acc[start:i])
        )
        start = i
    return frames


# ---------------------------------------------------------------------------- REST


def register(
    api: str, admin_key: str, building_doc: dict, docs: list[dict], *, timeout_s: float = 30.0
) -> dict[str, str]:
    """Register the building and the phones; their tokens by device id."""
    headers = {"X-Admin-Key": admin_key}
    tokens: dict[str, str] = {}
    try:
        with httpx.Client(base_url=api.rstrip("/"), timeout=timeout_s) as client:
            r = client.post("/v1/buildings", json=building_doc, headers=headers)
            _check(r, f"registering building {building_doc.get('building_id')!r}")
            for doc in docs:
                r = client.post("/v1/devices", json=doc, headers=headers)
                _check(r, f"registering device {doc.get('device_id')!r}")
                tokens[doc["device_id"]] = r.json()["token"]
    except httpx.TransportError as exc:
        raise ReplayError(f"cannot reach the service at {api}: {exc}") from exc
    return tokens


def _check(response: httpx.Response, what: str) -> None:
    if response.status_code < 400:
        return
    try:
        detail = response.json().get("detail")
    except ValueError:
        detail = response.text[:300]
    hint = " (wrong --admin-key?)" if response.status_code == 401 else ""
    raise ReplayError(f"{what}: HTTP {response.status_code}: {detail}{hint}")


# ---------------------------------------------------------------------------- replay


def phones_for(
    recordings,
    tokens: dict[str, str],
    shift_s: int,
    noise_s: float,
    chunk_s: float,
    max_samples: int,
    *,
    upload: str = "stream",
    pre_trigger_s: float = 2.0,
    log=print,
) -> list[Phone]:
    """Every recording as a registered phone's frames: its noise window (None when its first
    ``noise_s`` hold under 2 samples) and its chunks, stamps moved by ``shift_s`` seconds;
    with ``upload`` "triggered", only the chunks of its :func:`upload_window`."""
    phones = []
    for r in recordings:
        meta = r.recording.metadata
        time_ns = to_ns(r.recording.time_s, shift_s)
        acc = np.asarray(r.recording.acc_m_s2)
        device = DeviceRef(meta.device_id, meta.building_id, meta.floor, tokens[meta.device_id])
        noise = noise_frame(meta.device_id, time_ns, acc, noise_s)
        if noise.n < 2:
            log(f"{meta.device_id}: fewer than 2 samples in its first {noise_s} s; no noise sent")
            noise = None
        if upload == "triggered":
            window = upload_window(time_ns, acc, meta.nominal_rate_hz, noise, pre_trigger_s)
            if window is None:
                log(f"{meta.device_id}: never triggered; its noise window only")
                phones.append(Phone(device, noise, []))
                continue
            rows = (time_ns >= window[0]) & (time_ns <= window[1])
            time_ns, acc = time_ns[rows], acc[rows]
        chunks = chunk_frames(meta.device_id, time_ns, acc, chunk_s, max_samples)
        phones.append(Phone(device, noise, chunks))
    return phones


def replay(
    folder: str | Path,
    *,
    transport: str,
    api: str,
    admin_key: str,
    zenoh_connect: str = "tcp/127.0.0.1:7447",
    speed: str = "max",
    chunk_s: float = 1.0,
    noise_s: float = 10.0,
    batch_s: float = 5.0,
    max_samples: int = 10_000,
    upload: str = "stream",
    pre_trigger_s: float = 2.0,
    memory: Loopback | None = None,
    clock: Callable[[], float] = time.time,
    sleep: Callable[[float], None] = time.sleep,
    log: Callable[[str], None] = lambda _line: None,
) -> ReplayReport:
    """Replay ``folder`` into the service at ``api`` (module docstring)."""
    if speed not in SPEEDS:
        raise ReplayError(f"--speed must be one of {SPEEDS}, got {speed!r}")
    if chunk_s <= 0 or noise_s <= 0 or batch_s <= 0:
        raise ReplayError("chunk_s, noise_s and batch_s must be positive")
    if upload not in UPLOADS:
        raise ReplayError(f"--upload must be one of {UPLOADS}, got {upload!r}")
    if not 0 <= pre_trigger_s <= MAX_PRE_TRIGGER_S:
        raise ReplayError(
            f"--pre-trigger-s must be within 0-{MAX_PRE_TRIGGER_S:g} s (CONTRACT §7), "
            f"got {pre_trigger_s}"
        )
    started = time.monotonic()
    building_doc, recordings, skipped = read_recordings(Path(folder))
    for line in skipped:
        log(f"skipped {line}")
    docs = [{k: v for k, v in r.doc.items() if k != "start_epoch_s"} for r in recordings]
    tokens = register(api, admin_key, building_doc, docs)

    t_first = min(float(r.recording.time_s.min()) for r in recordings)
    t_last = max(float(r.recording.time_s.max()) for r in recordings)
    now = clock()
    shift_s = math.floor(now - (t_last if speed == "max" else t_first))

    phones = phones_for(
        recordings,
        tokens,
        shift_s,
        noise_s,
        chunk_s,
        max_samples,
        upload=upload,
        pre_trigger_s=pre_trigger_s,
        log=log,
    )

    try:
        sender = open_sender(transport, api=api, zenoh_connect=[zenoh_connect], memory=memory)
    except (ValueError, RuntimeError) as exc:
        raise ReplayError(str(exc)) from exc
    try:
        _send_all(sender, phones, transport, speed, batch_s, clock, sleep)
        confirm_all(sender, phones, transport)
    except DeliveryError as exc:
        raise ReplayError(str(exc)) from exc
    finally:
        sender.close()
    return ReplayReport(
        building_id=building_doc["building_id"],
        devices=len(phones),
        chunks=sum(len(p.chunks) for p in phones),
        samples=sum(f.n for p in phones for f in p.chunks),
        shift_s=shift_s,
        elapsed_s=time.monotonic() - started,
        skipped=skipped,
    )


def _schedule(phones: list[Phone], transport: str, speed: str, batch_s: float):
    """``(due_ns, phone, kind, frames)`` in send order: noise first (max), then by stamp."""
    items = []
    for p in phones:
        if p.noise is not None:
            due = 0 if speed == "max" else p.noise.t_last_ns
            items.append((due, 0, p, FrameKind.NOISE, [p.noise]))
    if transport == "http" and speed == "max":
        slice_ns = int(batch_s * NS_PER_S)
        for p in phones:
            groups: dict[int, list[Frame]] = {}
            for f in p.chunks:
                groups.setdefault(f.t_first_ns // slice_ns, []).append(f)
            for key, frames in groups.items():
                items.append((key * slice_ns, 1, p, FrameKind.CHUNK, frames))
    else:
        for p in phones:
            for f in p.chunks:
                items.append((f.t_last_ns, 1, p, FrameKind.CHUNK, [f]))
    if speed == "max":  # noise before any chunk
        items.sort(key=lambda it: (it[1], it[0], it[2].device.device_id))
    else:
        items.sort(key=lambda it: (it[0], it[1], it[2].device.device_id))
    return items


def _send_all(sender: Sender, phones, transport, speed, batch_s, clock, sleep) -> None:
    """Every frame in :func:`_schedule`'s order; the noise windows confirmed stored before
    the first chunk at ``--speed max`` (as a phone's noise goes out long before its event),
    after the last frame at ``--speed 1``."""
    noise_confirmed = False
    for due_ns, _, phone, kind, frames in _schedule(phones, transport, speed, batch_s):
        if speed == "max" and kind is FrameKind.CHUNK and not noise_confirmed:
            confirm_noise_all(sender, phones, transport)
            noise_confirmed = True
        if speed == "1":
            wait_s = due_ns / NS_PER_S - clock()
            if wait_s > 0:
                sleep(wait_s)
        if kind is FrameKind.NOISE:
            sender.send_noise(phone.device, frames[0])
        else:
            sender.send_chunks(phone.device, frames)
    if not noise_confirmed:
        confirm_noise_all(sender, phones, transport)


def confirm_noise_all(sender: Sender, phones: list[Phone], transport: str) -> None:
    """Every phone that sent a noise window has one stored; :class:`ReplayError` naming
    those that do not, with the refusals the service reported.

    A phone uploading around its trigger depends on it: without it the service arms that
    phone's detector, and the chain measures its stillness, on the start of its shaking.
    """
    problems = []
    for p in phones:
        if p.noise is None or sender.confirm_noise(p.device, timeout_s=CONFIRM_TIMEOUT_S):
            continue
        refusals = [r for r in sender.refusals(p.device) if r.get("kind") == "noise"]
        why = "; ".join(f"{r['code']}: {r['detail']}" for r in refusals[-3:])
        problems.append(
            f"{p.device.device_id}: its noise window was not stored"
            + (f"; the service said: {why}" if why else "")
        )
    if problems:
        raise ReplayError(f"over {transport}: " + " | ".join(problems))


def confirm_all(sender: Sender, phones: list[Phone], transport: str) -> None:
    problems = []
    for p in phones:
        seqs = {f.seq for f in p.chunks}
        missing = sender.confirm(p.device, seqs, timeout_s=CONFIRM_TIMEOUT_S)
        if missing:  # resend once: ingest is idempotent by (device_id, seq)
            sender.send_chunks(p.device, [f for f in p.chunks if f.seq in missing])
            missing = sender.confirm(p.device, seqs, timeout_s=CONFIRM_TIMEOUT_S)
        if missing:
            refusals = sender.refusals(p.device)
            why = "; ".join(f"{r['code']}: {r['detail']}" for r in refusals[-3:])
            problems.append(
                f"{p.device.device_id}: {len(missing)} of {len(seqs)} chunks not stored "
                f"(first missing seq {min(missing)})"
                + (f"; the service said: {why}" if why else "")
            )
    if problems:
        raise ReplayError(f"over {transport}: " + " | ".join(problems))
