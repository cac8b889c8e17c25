"""Transports behind one small interface, picked by name: ``memory``, ``zenoh``, ``http``.

See :mod:`service.transport.base` for the keys, the shared ingest path and the
interfaces; :func:`open_sender` is how a client (the replay) picks one.
"""

from __future__ import annotations

from collections.abc import Sequence

from service.transport.base import (
    CHUNK_SUBSCRIPTION,
    NOISE_SUBSCRIPTION,
    STATUS_QUERYABLE,
    DeliveryError,
    DeviceInfo,
    DeviceRef,
    Ingestor,
    IngestOutcome,
    Sender,
    Source,
    device_key,
    parse_key,
)
from service.transport.memory import MemorySender, MemoryTransport

__all__ = [
    "CHUNK_SUBSCRIPTION",
    "NOISE_SUBSCRIPTION",
    "SENDERS",
    "STATUS_QUERYABLE",
    "DeliveryError",
    "DeviceInfo",
    "DeviceRef",
    "IngestOutcome",
    "Ingestor",
    "MemorySender",
    "MemoryTransport",
    "Sender",
    "Source",
    "device_key",
    "open_sender",
    "parse_key",
]

SENDERS = ("zenoh", "http", "memory")


def open_sender(
    name: str,
    *,
    api: str | None = None,
    zenoh_connect: Sequence[str] = (),
    memory: MemoryTransport | None = None,
) -> Sender:
    """The client side of transport ``name``: ``zenoh`` (connects to ``zenoh_connect``),
    ``http`` (posts to ``api``) or ``memory`` (publishes into ``memory``)."""
    if name == "zenoh":
        from service.transport.zenoh_transport import ZenohSender

        if not zenoh_connect:
            raise ValueError("the zenoh transport needs an endpoint to connect to")
        return ZenohSender(zenoh_connect)
    if name == "http":
        from service.transport.http import HttpSender

        if not api:
            raise ValueError("the http transport needs the service's URL (--api)")
        return HttpSender(api)
    if name == "memory":
        if memory is None:
            raise ValueError("the memory transport needs the in-process MemoryTransport")
        return MemorySender(memory)
    raise ValueError(f"transport {name!r} is not one of {SENDERS}")
