"""The zenoh transport's server: ``quaketag serve`` subscribes to phones' frames, answers status.

The keys are those of :mod:`protocol.keys`; the peer's configuration is
:func:`protocol.zenoh_sender.zenoh_config` (file, environment, overrides).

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

The client is :class:`protocol.zenoh_sender.ZenohSender`.
"""

from __future__ import annotations

import json
import logging
import queue
import threading

import zenoh

from protocol.errors import ServiceError
from protocol.keys import CHUNK_SUBSCRIPTION, NOISE_SUBSCRIPTION, STATUS_QUERYABLE, attachment_token
from service.transport.base import CheckedBatch, Ingestor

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


def _token(zbytes) -> str | None:
    """The device token of a sample's or query's attachment (:mod:`protocol.keys`)."""
    return attachment_token(None if zbytes is None else zbytes.to_bytes())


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
        return [(str(s.key_expr), s.payload.to_bytes(), _token(s.attachment)) for s in samples]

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
            status = self.ingestor.status(key, _token(query.attachment))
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
