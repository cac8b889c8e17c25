"""The server side of a message transport: the one ingest path and the small interface.

:class:`Ingestor` is the one ingest path of a message transport (zenoh, memory):
the checks of :mod:`service.transport.checks` on messages keyed as
:mod:`protocol.keys` says, then :func:`service.store.transactions.commit_chunks` /
``store_noise`` and the app's ingest listeners, i.e. the same store calls and
the same listener list as ``POST /v1/ingest/*``, so durability (committed
before the listeners hear of it) and idempotency by ``(device_id, seq)`` are
the HTTP path's. It also answers a device's ``status`` query.

A transport's server side is a :class:`Source` (``start``/``close``) that hands
each message to an :class:`Ingestor`; the client side is :mod:`protocol.senders`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter, OrderedDict, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from protocol import wire
from protocol.errors import BadRequest, ServiceError, WireError
from protocol.keys import CHUNK, NOISE, DataKey, parse_key, seq_ranges
from protocol.wire import Frame, FrameKind
from service.errors import ServiceUnavailable
from service.ratelimit import RateLimiter
from service.settings import Settings
from service.store.chunks import stored_seqs
from service.store.db import is_storage_full, session_scope
from service.store.devices import TokenDevice, device_for_token, devices_for_tokens
from service.store.models import Device
from service.store.noise import latest_noise_profile, store_noise
from service.store.transactions import commit_chunks, unit_of_work
from service.transport.checks import (
    MESSAGE_WORDING,
    authorise,
    check_frames,
    check_rate,
    check_size,
)

log = logging.getLogger(__name__)

REJECTIONS_KEPT = 32
"""Refusals remembered per device (in memory) for the ``status`` answer."""

REJECTIONS_DEVICES = 10_000
"""Devices whose refusals are remembered (keys name any device id: the oldest are forgotten)."""

DEVICES_KEPT = 100_000
"""Devices the ingestor keeps between batches (checked against the store every batch)."""

REFUSAL_LOG_INTERVAL_S = 10.0
"""At most one log line per refusal code in this interval; the rest are counted."""

KINDS = {CHUNK: FrameKind.CHUNK, NOISE: FrameKind.NOISE}


@dataclass(frozen=True)
class DeviceInfo:
    """What the workers need of a device, copied out of the ORM row (safe across threads)."""

    device_id: str
    building_id: str
    floor: int
    nominal_rate_hz: float

    @classmethod
    def of(cls, device: Device) -> DeviceInfo:
        return cls(device.device_id, device.building_id, device.floor, device.nominal_rate_hz)


IngestNotify = Callable[[Device, Sequence[Frame]], None]
"""The app's ``notify_ingest``: called after commit with newly stored frames."""


@dataclass
class IngestOutcome:
    """What happened to one message: stored, a resend, or refused (``error``)."""

    key: str
    kind: str
    device_id: str | None = None
    seq: int | None = None
    accepted: list[int] = field(default_factory=list)
    duplicate: list[int] = field(default_factory=list)
    conflicting: list[int] = field(default_factory=list)
    error: ServiceError | None = None

    @property
    def ok(self) -> bool:
        return self.error is None and not self.conflicting


@dataclass
class CheckedBatch:
    """Messages after :meth:`Ingestor.check_many`, waiting for :meth:`Ingestor.store_checked`."""

    outcomes: list[IngestOutcome]
    """One per message, in order; those refused already carry their ``error``."""
    chunks: list[tuple[IngestOutcome, TokenDevice, Frame]] = field(default_factory=list)
    noise: list[tuple[IngestOutcome, TokenDevice, Frame]] = field(default_factory=list)
    settled: set[int] = field(default_factory=set)
    """Ids of the outcomes of committed noise windows (which list no seq)."""


class Ingestor:
    """Checks, stores and announces messages of a message transport (module docstring).

    ``notify`` is the app's ``notify_ingest`` (the HTTP routes' listener
    list); ``now_ns`` the server clock for the future-skew check. Thread-safe:
    every call opens its own session.
    """

    def __init__(
        self,
        sessions: sessionmaker[Session],
        settings: Settings,
        notify: IngestNotify | None = None,
        *,
        now_ns: Callable[[], int] = time.time_ns,
        limiter: RateLimiter | None = None,
    ) -> None:
        self.sessions = sessions
        self.settings = settings
        self.notify = notify
        self.now_ns = now_ns
        self.limiter = limiter
        """Per-device-token chunk rate (the app's, so HTTP and zenoh share one bucket per
        token); a chunk over it is refused ``rate_limited`` before it is decoded."""
        self._lock = threading.Lock()
        self._rejections: OrderedDict[str, deque[dict[str, Any]]] = OrderedDict()
        self._logged: dict[str, float] = {}
        self._suppressed: Counter[str] = Counter()
        self._devices: dict[str, TokenDevice] = {}
        """Devices by token hash, reused while the store agrees (``devices_for_tokens``)."""
        self._keys: dict[str, DataKey] = {}
        """Parsed keys that passed :func:`parse_key` (a phone publishes on the same few)."""
        self.counts: Counter[str] = Counter()
        """Messages by outcome: ``stored``, ``duplicate``, ``conflict`` or the refusal's code."""

    # ----------------------------------------------------------------- ingest

    def handle(self, key: str, payload: bytes, token: str | None) -> IngestOutcome:
        """Ingest one message; never raises for bad input (the outcome says what went wrong)."""
        return self.handle_many([(key, payload, token)])[0]

    def handle_many(self, messages: Sequence[tuple[str, bytes, str | None]]) -> list[IngestOutcome]:
        """Ingest ``(key, payload, token)`` messages received together; an outcome for each.

        Each message is checked and gets the outcome :meth:`handle` would give it
        alone, but the tokens are looked up in one query and the chunks of all
        messages are committed in one transaction
        (:func:`~service.store.transactions.commit_chunks`): one commit
        (one fsync) per batch instead of per chunk. Counts, refusal memory and
        the listeners hear of a chunk only after that commit.

        The database down (SQLAlchemy's ``OperationalError``): every message not
        refused or stored by then is refused with
        :class:`~service.errors.ServiceUnavailable` (code ``unavailable``: send it
        again later, as the HTTP routes' 503 says), not logged as an ingest bug;
        what was committed before stays stored and is announced.

        It is :meth:`check_many` then :meth:`store_checked`, which a transport may run
        in two threads: one checks a batch while the other commits the one before.
        """
        return self.store_checked(self.check_many(messages))

    def check_many(self, messages: Sequence[tuple[str, bytes, str | None]]) -> CheckedBatch:
        """:meth:`handle_many`'s first half: every check of every message, nothing stored.

        A refused message's outcome is final (counted, remembered, logged); the others
        wait in the batch for :meth:`store_checked`. Each message gets the checks, in the
        order, and the outcome it would get alone: size, key, token and rate per message
        (:meth:`_admit`), then the frames of all that passed decoded together
        (:func:`protocol.wire.decode_many`; ``python -m bench.ingest_stages`` measures what
        that saves), then kind, device and stamps
        (:meth:`_check_frame`, against the server's clock as read once per batch);
        refusals are recorded in the order received. The chunks' payload hashes are
        computed here, so that the thread that commits has less to do.
        """
        batch = CheckedBatch([IngestOutcome(key=str(key), kind="?") for key, _, _ in messages])
        for kept in (self._devices, self._keys):
            if len(kept) > DEVICES_KEPT:  # bounded: start afresh
                kept.clear()
        try:
            with session_scope(self.sessions) as session:
                devices = devices_for_tokens(
                    session, {t for _, _, t in messages if t}, self._devices
                )
        except OperationalError as exc:
            self._unavailable(batch, exc)
            return batch
        refused: dict[int, ServiceError] = {}
        admitted: dict[FrameKind, list[tuple[int, TokenDevice, bytes]]] = {
            FrameKind.CHUNK: [],
            FrameKind.NOISE: [],
        }
        for i, (outcome, (key, payload, token)) in enumerate(
            zip(batch.outcomes, messages, strict=True)
        ):
            try:
                device, kind = self._admit(outcome, str(key), payload, token, devices)
            except (ServiceError, ValueError) as exc:
                refused[i] = _refusal(exc)
                continue
            admitted[kind].append((i, device, payload))
        limits = {
            FrameKind.CHUNK: self.settings.max_samples_per_chunk,
            FrameKind.NOISE: self.settings.max_noise_samples,
        }
        now_ns = self.now_ns()
        for kind, group in admitted.items():
            decoded = wire.decode_many([p for _, _, p in group], max_samples=limits[kind])
            for (i, device, _), frame in zip(group, decoded, strict=True):
                outcome = batch.outcomes[i]
                try:
                    if isinstance(frame, WireError):
                        raise frame
                    self._check_frame(outcome, kind, device, frame, now_ns)
                except (ServiceError, ValueError) as exc:
                    refused[i] = _refusal(exc)
                    continue
                if kind is FrameKind.CHUNK:
                    frame.payload_sha256()
                    batch.chunks.append((outcome, device, frame))
                else:
                    batch.noise.append((outcome, device, frame))
        for i in sorted(refused):  # in the order received, as one message at a time would
            self._fail(batch.outcomes[i], refused[i])
        return batch

    def store_checked(self, batch: CheckedBatch) -> list[IngestOutcome]:
        """:meth:`handle_many`'s second half: commit what :meth:`check_many` let through
        (each noise window, then all chunks in one transaction), then tell the listeners;
        the outcome of every message of the batch."""
        fresh: dict[str, tuple[Device, list[Frame]]] = {}
        try:
            with session_scope(self.sessions) as session:
                for outcome, device, frame in batch.noise:
                    try:
                        with unit_of_work(session):
                            store_noise(session, device.device_id, frame)
                    except (ServiceError, ValueError) as exc:
                        self._fail(outcome, _refusal(exc))
                        continue
                    batch.settled.add(id(outcome))
                    fresh.setdefault(device.device_id, (device.device, []))[1].append(frame)
                    self._count("stored")
                if batch.chunks:
                    self._store(session, batch.chunks, fresh)
        except OperationalError as exc:
            self._unavailable(batch, exc)
        if self.notify is not None:
            for device, frames in fresh.values():
                self.notify(device, frames)
        return batch.outcomes

    def _unavailable(self, batch: CheckedBatch, exc: OperationalError) -> None:
        """The database is down: refuse every message of ``batch`` not refused or stored yet."""
        down = ServiceUnavailable(
            f"the database is unavailable ({_reason(exc)}); the message was not stored: "
            "send it again later"
        )
        for outcome in batch.outcomes:
            settled = outcome.accepted or outcome.duplicate or outcome.conflicting
            if outcome.error is None and not settled and id(outcome) not in batch.settled:
                self._fail(outcome, down)

    def _admit(
        self,
        outcome: IngestOutcome,
        key: str,
        payload: bytes,
        token: str | None,
        devices: dict[str, TokenDevice],
    ) -> tuple[TokenDevice, FrameKind]:
        """The checks of one message before its frame is decoded, in order: size, key,
        token, rate (:mod:`service.transport.checks`); the token's device and the kind of
        frame the key takes."""
        check_size(len(payload), self.settings.max_request_bytes)
        where = self._keys.get(key)
        if where is None:
            where = self._keys[key] = parse_key(key)
        outcome.kind = where.what
        outcome.device_id = where.device_id
        if where.what not in KINDS:
            raise BadRequest(f"key {key!r}: data goes to .../chunk or .../noise", code="bad_key")
        kind = KINDS[where.what]
        device = authorise(where, token, devices.get(token) if token else None)
        if kind is FrameKind.CHUNK and self.limiter is not None:
            check_rate(self.limiter, device, 1, MESSAGE_WORDING)
        return device, kind

    def _check_frame(
        self,
        outcome: IngestOutcome,
        kind: FrameKind,
        device: TokenDevice,
        frame: Frame,
        now_ns: int,
    ) -> None:
        """The checks of a decoded frame (:func:`~service.transport.checks.check_frames`:
        kind, device, stamps against the server's clock ``now_ns``)."""
        outcome.seq = frame.seq if frame.kind is FrameKind.CHUNK else None
        check_frames([frame], kind, device.device_id, self.settings, now_ns, MESSAGE_WORDING)

    def _store(
        self,
        session: Session,
        chunks: list[tuple[IngestOutcome, TokenDevice, Frame]],
        fresh: dict[str, tuple[Device, list[Frame]]],
    ) -> None:
        """Commit the checked chunks of a batch together and fill in their outcomes."""
        by_device: dict[str, list[Frame]] = {}
        for _, device, frame in chunks:
            by_device.setdefault(device.device_id, []).append(frame)
        try:
            reports = commit_chunks(session, by_device)
        except ServiceError as exc:  # stored concurrently past the retries: nothing committed
            for outcome, _, _ in chunks:
                self._fail(outcome, exc)
            return
        # a report lists its frames' outcomes in the order they were given
        outcomes = {device_id: iter(report.outcomes) for device_id, report in reports.items()}
        counted: Counter[str] = Counter()
        for outcome, device, frame in chunks:
            what = next(outcomes[device.device_id])
            if what == "accepted":
                outcome.accepted = [frame.seq]
                fresh.setdefault(device.device_id, (device.device, []))[1].append(frame)
                counted["stored"] += 1
            elif what == "duplicate":
                outcome.duplicate = [frame.seq]
                counted["duplicate"] += 1
            else:
                outcome.conflicting = [frame.seq]
                counted["conflict"] += 1
                reason = f"seq {frame.seq} is stored with a different payload (kept)"
                self._remember(device.device_id, outcome.kind, "conflict", reason, frame.seq)
        with self._lock:
            self.counts.update(counted)

    def _count(self, what: str) -> None:
        with self._lock:
            self.counts[what] += 1

    def _fail(self, outcome: IngestOutcome, exc: ServiceError) -> None:
        outcome.error = exc
        self._refused(outcome, exc)

    def _refused(self, outcome: IngestOutcome, exc: ServiceError) -> None:
        now = time.monotonic()
        with self._lock:
            self.counts[exc.code] += 1
            # a flood of bad messages must not flood the log: one line per code per interval
            last = self._logged.get(exc.code, -math.inf)
            quiet = now - last < REFUSAL_LOG_INTERVAL_S
            if not quiet:
                self._logged[exc.code] = now
                suppressed, self._suppressed[exc.code] = self._suppressed[exc.code], 0
            else:
                self._suppressed[exc.code] += 1
        if not quiet:
            more = f" (+{suppressed} more like it)" if suppressed else ""
            log.warning("refused %s: %s (%s)%s", outcome.key, exc.detail, exc.code, more)
        if outcome.device_id is not None:
            self._remember(outcome.device_id, outcome.kind, exc.code, str(exc.detail), outcome.seq)

    def _remember(
        self, device_id: str, kind: str, code: str, detail: str, seq: int | None = None
    ) -> None:
        entry = {"kind": kind, "code": code, "detail": detail[:500], "seq": seq}
        with self._lock:
            kept = self._rejections.pop(device_id, None) or deque(maxlen=REJECTIONS_KEPT)
            kept.append(entry)
            self._rejections[device_id] = kept  # most recent last
            while len(self._rejections) > REJECTIONS_DEVICES:
                self._rejections.popitem(last=False)

    # ----------------------------------------------------------------- status

    def status(self, key: str, token: str | None) -> dict[str, Any]:
        """The ``status`` answer of a device; raises :class:`ServiceError` for a bad token/key,
        :class:`~service.errors.ServiceUnavailable` while the database is down."""
        where = parse_key(key)
        try:
            with session_scope(self.sessions) as session:
                device = authorise(
                    where, token, device_for_token(session, token) if token else None
                )
                seqs = stored_seqs(session, device.device_id)
                noise = latest_noise_profile(session, device.device_id) is not None
        except OperationalError as exc:
            raise ServiceUnavailable(
                f"the database is unavailable ({_reason(exc)}); ask again later"
            ) from None
        with self._lock:
            rejected = list(self._rejections.get(device.device_id, ()))
        return {
            "device_id": device.device_id,
            "n_stored": len(seqs),
            "stored_seqs": seq_ranges(seqs),
            "noise_stored": noise,
            "rejected": rejected,
        }


def _refusal(exc: ServiceError | ValueError) -> ServiceError:
    """What refuses a message: the check's error (a bug-free path raises ServiceErrors;
    any other ValueError is taken as a broken frame, to be safe)."""
    return exc if isinstance(exc, ServiceError) else WireError(str(exc))


def _reason(exc: OperationalError) -> str:
    """What failed without the connection details: storage full, or the driver's exception."""
    if is_storage_full(exc.orig):
        return "its storage is full"
    return type(exc.orig).__name__ if exc.orig is not None else "OperationalError"


class Source(Protocol):
    """Server side of a message transport: delivers messages to an :class:`Ingestor`."""

    def start(self) -> None: ...

    def close(self) -> None: ...
