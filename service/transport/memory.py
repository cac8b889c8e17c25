"""The in-memory transport: zenoh's keys and payloads, no broker (tests, bytewax-style).

:class:`MemoryTransport` is the server side: :meth:`MemoryTransport.publish`
hands one message to the :class:`~service.transport.base.Ingestor` at once, in
the caller's thread, exactly as the zenoh subscriber does with a sample, and
returns the outcome. It is the :class:`protocol.senders.Loopback` that
:class:`protocol.senders.MemorySender`, the client side the replay uses with
``--transport memory``, publishes into.
"""

from __future__ import annotations

from protocol.keys import attachment_token
from service.transport.base import Ingestor, IngestOutcome


class MemoryTransport:
    """Server side: messages go straight to the ingestor (no thread, no queue)."""

    def __init__(self, ingestor: Ingestor) -> None:
        self.ingestor = ingestor
        self.open = False

    def start(self) -> None:
        self.open = True

    def close(self) -> None:
        self.open = False

    def publish(self, key: str, payload: bytes, attachment: bytes | None = None) -> IngestOutcome:
        """Deliver one message (``attachment``: the token, UTF-8 bytes)."""
        if not self.open:
            raise RuntimeError("the memory transport is not started (or closed)")
        return self.ingestor.handle(key, payload, attachment_token(attachment))

    def query_status(self, key: str, attachment: bytes | None) -> dict:
        """The ``status`` answer (raises the ingestor's :class:`~protocol.errors.ServiceError`)."""
        return self.ingestor.status(key, attachment_token(attachment))
