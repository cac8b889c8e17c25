"""The zenoh transport: phones publish frames, ``quaketag serve`` subscribes and answers status.

Configuration follows zenoh-python's examples: a :class:`zenoh.Config` from
a JSON5 file (``QUAKETAG_ZENOH_CONFIG_FILE``, else the ``ZENOH_CONFIG``
environment variable, else the defaults), then ``insert_json5`` overrides for
the mode, the listen and connect endpoints and multicast scouting (off
unless asked for, so tests and demos stay on loopback).

Server (:class:`ZenohTransport`): a peer that listens on the settings'
endpoints and declares

- two subscribers, ``quaketag/v1/*/*/*/chunk`` and ``.../noise``, each with a
  bounded FIFO channel (:data:`CHANNEL_CAPACITY` samples) and two threads, the
  :meth:`Ingestor.handle_many` of a batch cut in two: the first takes every
  sample waiting in the channel at once and checks them
  (:meth:`Ingestor.check_many`), the second commits their chunks in one
  transaction and then tells the listeners (:meth:`Ingestor.store_checked`;
  one fsync for up to :data:`CHANNEL_CAPACITY` chunks, so the store keeps up
  with many phones). The first checks the next batch while the second waits
  for the database (at most :data:`CHECKED_AHEAD` batch ahead, batches
  committed in the order received); a chunk is acknowledged through ``status``
  only after its commit. A full channel blocks zenoh's receive path, so a
  publisher using ``CongestionControl.BLOCK`` slows down instead of losing
  data: back-pressure from the database to the phone;
- a queryable ``quaketag/v1/*/*/*/status``: the query's attachment is the
  device token; the reply is the JSON of :meth:`Ingestor.status`, or a
  reply error with ``{"code", "detail"}`` for a bad key or token.

Refused messages (bad token, key not the token's device, bad frame, stamps
out of range) are logged, counted and stored nowhere.

Client (:class:`ZenohSender`): a peer that connects to the service, one
publisher per key with ``CongestionControl.BLOCK`` and
``Reliability.RELIABLE``, and confirmation by polling ``status``.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import zenoh

from service import wire
from service.errors import ServiceError
from service.transport.base import (
    CHUNK,
    CHUNK_SUBSCRIPTION,
    NOISE,
    NOISE_SUBSCRIPTION,
    STATUS,
    STATUS_QUERYABLE,
    CheckedBatch,
    DeliveryError,
    DeviceRef,
    Ingestor,
    device_key,
    expand_ranges,
)
from service.wire import Frame

log = logging.getLogger(__name__)

CHANNEL_CAPACITY = 4096
"""Samples a subscriber's FIFO channel holds before zenoh's receive path blocks; also the
most messages one transaction stores. A batch's fixed costs (the token and stored-seq
queries, the commit's fsync) spread over up to 4,096 chunks (16 MiB of 1-s chunks at
200 Hz): ``bench.ingest`` zenoh 1000 x 10 stored 14-16k chunks/s with it, 11-13k with
1,024, on the 2-core machine at a 1-min load average of 1.2-1.9."""

CHECKED_AHEAD = 1
"""Batches checked and waiting while the one before is committed (then the checking thread,
and behind it the channel and the publishers, wait)."""

MATCH_TIMEOUT_S = 10.0
"""How long a sender waits for the service's subscriber before its first put."""

QUERY_TIMEOUT_S = 5.0
"""Timeout of one ``status`` query."""


def zenoh_config(
    *,
    config_file: str | Path | None = None,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    multicast_scouting: bool = False,
    mode: str = "peer",
) -> zenoh.Config:
    """A zenoh config: file (or ``ZENOH_CONFIG``) first, then these overrides.

    ``listen``/``connect`` of ``None`` keep the file's endpoints; a list
    (also empty) replaces them.
    """
    if config_file is not None:
        config = zenoh.Config.from_file(str(config_file))
    elif os.environ.get("ZENOH_CONFIG"):
        config = zenoh.Config.from_env()
    else:
        config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    if listen is not None:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect is not None:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    config.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    return config


def _text(zbytes) -> str | None:
    return None if zbytes is None else zbytes.to_bytes().decode("utf-8", "replace")


class ZenohTransport:
    """Server side: subscribers and the status queryable on one zenoh session."""

    def __init__(
        self, ingestor: Ingestor, config: zenoh.Config, *, capacity: int = CHANNEL_CAPACITY
    ) -> None:
        self.ingestor = ingestor
        self.config = config
        self.capacity = capacity
        self.session: zenoh.Session | None = None
        self._subscribers: list = []
        self._threads: list[threading.Thread] = []
        self._queryable = None

    def start(self) -> None:
        """Open the session (listening) and declare the subscribers and the queryable."""
        self.session = zenoh.open(self.config)
        for key in (CHUNK_SUBSCRIPTION, NOISE_SUBSCRIPTION):
            sub = self.session.declare_subscriber(key, zenoh.handlers.FifoChannel(self.capacity))
            checked: queue.Queue[CheckedBatch | None] = queue.Queue(maxsize=CHECKED_AHEAD)
            what = key.rsplit("/", 1)[1]
            self._subscribers.append(sub)
            self._threads += [
                threading.Thread(
                    target=self._drain, args=(sub, checked), name=f"zenoh-{what}", daemon=True
                ),
                threading.Thread(
                    target=self._commit, args=(checked,), name=f"zenoh-{what}-store", daemon=True
                ),
            ]
        for thread in self._threads:
            thread.start()
        self._queryable = self.session.declare_queryable(STATUS_QUERYABLE, self._on_query)
        log.info(
            "zenoh: listening, subscribed to %s and %s", CHUNK_SUBSCRIPTION, NOISE_SUBSCRIPTION
        )

    def _drain(self, subscriber, checked: queue.Queue) -> None:
        """Take what the channel holds as one batch, check it, hand it to :meth:`_commit`."""
        try:
            # iteration ends when the subscriber is undeclared or the session closes
            for sample in subscriber:
                messages = self._take_waiting(subscriber, sample)
                # a sample's payload is a zero-copy slice of the buffer (up to 64 KiB) zenoh
                # read it into, which lives as long as the sample (service.serve.MallocTrim):
                # copied out, no sample is kept, also not while the loop waits for the next
                del sample
                try:
                    # blocks while the batch before is still being committed: back-pressure
                    checked.put(self.ingestor.check_many(messages))
                except Exception:  # a bug must not stop the subscriber
                    log.exception(
                        "zenoh: checking %d message(s) (%s, ...) failed",
                        len(messages),
                        messages[0][0],
                    )
        finally:
            checked.put(None)  # the committing thread ends after what is queued

    def _take_waiting(self, subscriber, first) -> list[tuple[str, bytes, str | None]]:
        """``(key, payload, token)`` of ``first`` and of every sample already waiting in the
        channel (up to the capacity: one transaction), payloads copied out of the samples."""
        samples = [first]
        while len(samples) < self.capacity:
            try:
                more = subscriber.try_recv()
            except Exception:  # undeclared meanwhile: store what is in hand
                more = None
            if more is None:
                break
            samples.append(more)
        return [(str(s.key_expr), s.payload.to_bytes(), _text(s.attachment)) for s in samples]

    def _commit(self, checked: queue.Queue) -> None:
        """Commit the checked batches in order (:meth:`Ingestor.store_checked`) until the end."""
        while (batch := checked.get()) is not None:
            try:
                self.ingestor.store_checked(batch)
            except Exception:  # a bug must not stop the subscriber
                log.exception(
                    "zenoh: storing %d message(s) (%s, ...) failed",
                    len(batch.outcomes),
                    batch.outcomes[0].key,
                )

    def _on_query(self, query) -> None:
        key = str(query.key_expr)
        try:
            status = self.ingestor.status(key, _text(query.attachment))
        except ServiceError as exc:
            query.reply_err(json.dumps({"code": exc.code, "detail": str(exc.detail)}))
            return
        except Exception:
            log.exception("zenoh: status query %s failed", key)
            query.reply_err(json.dumps({"code": "internal_error", "detail": "status failed"}))
            return
        query.reply(key, json.dumps(status))

    def close(self) -> None:
        """Undeclare everything, let the drain threads finish, close the session."""
        for sub in self._subscribers:
            try:
                sub.undeclare()
            except Exception:  # already closed
                pass
        for thread in self._threads:
            thread.join(timeout=10.0)
            if thread.is_alive():
                log.warning("zenoh: %s did not finish within 10 s", thread.name)
        if self._queryable is not None:
            try:
                self._queryable.undeclare()
            except Exception:
                pass
        if self.session is not None:
            self.session.close()
        self._subscribers, self._threads, self._queryable, self.session = [], [], None, None


class ZenohSender:
    """Client side: publishes frames (BLOCK, RELIABLE) and confirms through ``status``."""

    def __init__(self, connect: Sequence[str], *, config_file: str | Path | None = None) -> None:
        self.connect = list(connect)
        # a replaying client only connects: it listens nowhere
        self.session = zenoh.open(zenoh_config(config_file=config_file, listen=[], connect=connect))
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._refusals: dict[str, list[dict]] = {}

    def _publisher(self, key: str) -> zenoh.Publisher:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self.session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            deadline = time.monotonic() + MATCH_TIMEOUT_S
            while not pub.matching_status.matching:
                if time.monotonic() > deadline:
                    pub.undeclare()
                    raise DeliveryError(
                        f"no quaketag service subscribes to {key} after {MATCH_TIMEOUT_S:.0f} s "
                        f"(is `quaketag serve` running and listening on {self.connect}?)"
                    )
                time.sleep(0.01)
            self._publishers[key] = pub
        return pub

    def _put(self, device: DeviceRef, what: str, frame: Frame) -> None:
        key = device_key(device.building_id, device.floor, device.device_id, what)
        self._publisher(key).put(wire.encode_frame(frame), attachment=device.token.encode())

    def send_noise(self, device: DeviceRef, frame: Frame) -> None:
        self._put(device, NOISE, frame)

    def send_chunks(self, device: DeviceRef, frames: Sequence[Frame]) -> None:
        for frame in frames:
            self._put(device, CHUNK, frame)

    def status(self, device: DeviceRef) -> dict:
        """One ``status`` query; :class:`DeliveryError` for a refusal or no answer."""
        key = device_key(device.building_id, device.floor, device.device_id, STATUS)
        replies = self.session.get(key, attachment=device.token.encode(), timeout=QUERY_TIMEOUT_S)
        for reply in replies:
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
            try:
                err = json.loads(reply.err.payload.to_bytes())
            except ValueError:
                err = {"code": "?", "detail": _text(reply.err.payload)}
            raise DeliveryError(f"{key}: status refused ({err['code']}): {err['detail']}")
        raise DeliveryError(f"{key}: no status answer within {QUERY_TIMEOUT_S:.0f} s")

    def confirm(self, device: DeviceRef, seqs: set[int], *, timeout_s: float = 30.0) -> set[int]:
        """Poll ``status`` until every seq is stored, or nothing new arrived for ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        stored_before = -1
        missing = set(seqs)
        while True:
            status = self.status(device)
            self._refusals[device.device_id] = status.get("rejected", [])
            conflicts = sorted(
                {r["seq"] for r in self._refusals[device.device_id] if r.get("code") == "conflict"}
                & set(seqs)
            )
            if conflicts:
                raise DeliveryError(
                    f"{device.device_id}: {len(conflicts)} chunk(s) (seq {conflicts[0]}, ...) are "
                    "stored with another payload; a folder replayed twice into one database "
                    "differs by its time shift: use a fresh database"
                )
            missing = set(seqs) - expand_ranges(status["stored_seqs"])
            if not missing:
                return missing
            if status["n_stored"] > stored_before:  # progress: the service is still storing
                stored_before = status["n_stored"]
                deadline = time.monotonic() + timeout_s
            elif time.monotonic() > deadline:
                return missing
            time.sleep(0.05)

    def refusals(self, device: DeviceRef) -> list[dict]:
        """The device's latest refusals the service reported in ``status``."""
        return self._refusals.get(device.device_id, [])

    def close(self) -> None:
        for pub in self._publishers.values():
            try:
                pub.undeclare()
            except Exception:
                pass
        self._publishers.clear()
        self.session.close()
