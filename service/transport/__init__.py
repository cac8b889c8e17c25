"""The server side of the message transports (``zenoh``, ``memory``) and the ingest checks.

:class:`~service.transport.base.Ingestor` is their one ingest path,
:mod:`service.transport.checks` the checks it shares with the HTTP routes. The
keys, the wire format and the client side (the senders) are :mod:`protocol`'s.
"""

from __future__ import annotations

from service.transport.base import DeviceInfo, Ingestor, IngestOutcome, Source
from service.transport.memory import MemoryTransport

__all__ = ["DeviceInfo", "IngestOutcome", "Ingestor", "MemoryTransport", "Source"]
