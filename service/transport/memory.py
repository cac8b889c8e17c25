"""The in-memory transport: zenoh's keys and payloads, no broker (tests, bytewax-style).

:class:`MemoryTransport` is the server side: :meth:`MemoryTransport.publish`
hands one message to the :class:`~service.transport.base.Ingestor` at once, in
the caller's thread, exactly as the zenoh subscriber does with a sample, and
returns the outcome. :class:`MemorySender` is the client side the replay uses
with ``--transport memory``; it confirms through the same ``status`` answer
as the zenoh sender.
"""

from __future__ import annotations

from collections.abc import Sequence

from service import wire
from service.errors import ServiceError
from service.transport.base import (
    CHUNK,
    NOISE,
    STATUS,
    DeliveryError,
    DeviceRef,
    Ingestor,
    IngestOutcome,
    device_key,
    expand_ranges,
)
from service.wire import Frame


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
        token = None if attachment is None else attachment.decode("utf-8", "replace")
        return self.ingestor.handle(key, payload, token)

    def query_status(self, key: str, attachment: bytes | None) -> dict:
        """The ``status`` answer (raises the ingestor's :class:`ServiceError`)."""
        token = None if attachment is None else attachment.decode("utf-8", "replace")
        return self.ingestor.status(key, token)


class MemorySender:
    """Client side over a :class:`MemoryTransport`; refusals raise :class:`DeliveryError`."""

    def __init__(self, transport: MemoryTransport) -> None:
        self.transport = transport
        self._refusals: list[dict] = []

    def _publish(self, device: DeviceRef, what: str, frame: Frame) -> None:
        key = device_key(device.building_id, device.floor, device.device_id, what)
        outcome = self.transport.publish(key, wire.encode_frame(frame), device.token.encode())
        if outcome.error is not None:
            raise DeliveryError(
                f"{key}: refused ({outcome.error.code}): {outcome.error.detail}"
            ) from outcome.error
        if outcome.conflicting:
            raise DeliveryError(f"{key}: seq {outcome.conflicting} stored with another payload")

    def send_noise(self, device: DeviceRef, frame: Frame) -> None:
        self._publish(device, NOISE, frame)

    def send_chunks(self, device: DeviceRef, frames: Sequence[Frame]) -> None:
        for frame in frames:
            self._publish(device, CHUNK, frame)

    def confirm(self, device: DeviceRef, seqs: set[int], *, timeout_s: float = 0.0) -> set[int]:
        key = device_key(device.building_id, device.floor, device.device_id, STATUS)
        try:
            status = self.transport.query_status(key, device.token.encode())
        except ServiceError as exc:
            raise DeliveryError(f"{key}: status refused ({exc.code}): {exc.detail}") from exc
        self._refusals = status.get("rejected", [])
        return set(seqs) - expand_ranges(status["stored_seqs"])

    def refusals(self, device: DeviceRef) -> list[dict]:
        return list(self._refusals)

    def close(self) -> None:
        pass
