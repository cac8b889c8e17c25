"""The client side of a transport: a :class:`Sender` delivers a registered device's frames.

Picked by name with :func:`open_sender`: ``http`` (:mod:`protocol.http_sender`,
``POST`` to the REST ingest routes; each answer comes after commit), ``zenoh``
(:mod:`protocol.zenoh_sender`, fire and forget, confirmed through ``status``)
or ``memory`` (:class:`MemorySender`, into an in-process :class:`Loopback` such
as :class:`service.transport.MemoryTransport`: tests, no broker). httpx and
zenoh are imported only when their sender is opened.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

from protocol import wire
from protocol.errors import ServiceError
from protocol.keys import CHUNK, NOISE, STATUS, device_key, expand_ranges, token_attachment
from protocol.wire import Frame

SENDERS = ("zenoh", "http", "memory")


@dataclass(frozen=True)
class DeviceRef:
    """A registered device as a sender knows it: where it is and its token."""

    device_id: str
    building_id: str
    floor: int
    token: str


class DeliveryError(RuntimeError):
    """A sender could not get data accepted; the message says what and why."""


class Sender(Protocol):
    """Client side of a transport: what the replay needs."""

    def send_noise(self, device: DeviceRef, frame: Frame) -> None: ...

    def send_chunks(self, device: DeviceRef, frames: Sequence[Frame]) -> None: ...

    def confirm(self, device: DeviceRef, seqs: set[int], *, timeout_s: float) -> set[int]:
        """The seqs of ``seqs`` not (yet) stored after waiting up to ``timeout_s``."""
        ...

    def confirm_noise(self, device: DeviceRef, *, timeout_s: float) -> bool:
        """Whether a noise window of the device is stored, after waiting up to ``timeout_s``."""
        ...

    def refusals(self, device: DeviceRef) -> list[dict]:
        """The device's latest refusals the service reported (``{kind, code, detail}``)."""
        ...

    def close(self) -> None: ...


class Published(Protocol):
    """What a :class:`Loopback` says of one message: refused (``error``) or a conflict."""

    error: ServiceError | None
    conflicting: list[int]


class Loopback(Protocol):
    """An in-process service end (zenoh's keys and payloads, no broker) a
    :class:`MemorySender` publishes into; it raises :class:`ServiceError` for a refused
    ``status`` query."""

    def publish(self, key: str, payload: bytes, attachment: bytes | None = None) -> Published: ...

    def query_status(self, key: str, attachment: bytes | None) -> dict: ...


class MemorySender:
    """Client side over a :class:`Loopback`; refusals raise :class:`DeliveryError`.

    Confirms through the same ``status`` answer as the zenoh sender."""

    def __init__(self, transport: Loopback) -> None:
        self.transport = transport
        self._refusals: list[dict] = []

    def _publish(self, device: DeviceRef, what: str, frame: Frame) -> None:
        key = device_key(device.building_id, device.floor, device.device_id, what)
        outcome = self.transport.publish(
            key, wire.encode_frame(frame), token_attachment(device.token)
        )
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
        return set(seqs) - expand_ranges(self._status(device)["stored_seqs"])

    def confirm_noise(self, device: DeviceRef, *, timeout_s: float = 0.0) -> bool:
        return bool(self._status(device)["noise_stored"])

    def _status(self, device: DeviceRef) -> dict:
        """The device's status from the service's queryable; its refusals kept."""
        key = device_key(device.building_id, device.floor, device.device_id, STATUS)
        try:
            status = self.transport.query_status(key, token_attachment(device.token))
        except ServiceError as exc:
            raise DeliveryError(f"{key}: status refused ({exc.code}): {exc.detail}") from exc
        self._refusals = status.get("rejected", [])
        return status

    def refusals(self, device: DeviceRef) -> list[dict]:
        return list(self._refusals)

    def close(self) -> None:
        pass


def open_sender(
    name: str,
    *,
    api: str | None = None,
    zenoh_connect: Sequence[str] = (),
    memory: Loopback | None = None,
) -> Sender:
    """The client side of transport ``name``: ``zenoh`` (connects to ``zenoh_connect``),
    ``http`` (posts to ``api``) or ``memory`` (publishes into ``memory``)."""
    if name == "zenoh":
        from protocol.zenoh_sender import ZenohSender

        if not zenoh_connect:
            raise ValueError("the zenoh transport needs an endpoint to connect to")
        return ZenohSender(zenoh_connect)
    if name == "http":
        from protocol.http_sender import HttpSender

        if not api:
            raise ValueError("the http transport needs the service's URL (--api)")
        return HttpSender(api)
    if name == "memory":
        if memory is None:
            raise ValueError("the memory transport needs the in-process MemoryTransport")
        return MemorySender(memory)
    raise ValueError(f"transport {name!r} is not one of {SENDERS}")
