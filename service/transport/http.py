"""The HTTP sender: ``POST /v1/ingest/noise`` and ``/v1/ingest/chunks`` with binary frames.

The server side of HTTP is the REST API itself (:mod:`service.api.routes.ingest`).
Every request is answered after commit, so the answer is the acknowledgement:
a chunk the service listed as ``accepted`` or ``duplicate`` is stored. A 4xx
answer raises :class:`DeliveryError` with the service's ``detail``; a 503 or a
connection error is retried a few times (the request is idempotent), and a 429 (the
device's ingest rate) after the ``Retry-After`` it names.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import httpx

from service import wire
from service.transport.base import DeliveryError, DeviceRef
from service.wire import Frame

RETRIES = 3
"""Attempts per request on 503 or a connection error (idempotent by ``(device_id, seq)``)."""

RATE_LIMIT_RETRIES = 10
"""Attempts per request answered 429, each after its ``Retry-After`` (at most 30 s)."""


def _retry_after_s(response: httpx.Response) -> float:
    try:
        return max(0.0, float(response.headers.get("Retry-After", "1")))
    except ValueError:  # an HTTP date: wait a second and ask again
        return 1.0


class HttpSender:
    """Client side over the REST ingest routes; ``batch`` chunks per request at most."""

    def __init__(self, api: str, *, batch: int = 50, timeout_s: float = 30.0) -> None:
        self.client = httpx.Client(base_url=api.rstrip("/"), timeout=timeout_s)
        self.batch = batch
        self._stored: dict[str, set[int]] = {}

    def _post(self, path: str, device: DeviceRef, body: bytes) -> dict:
        headers = {"Authorization": f"Bearer {device.token}", "Content-Type": wire.MEDIA_TYPE}
        attempt = limited = 0
        while True:
            try:
                response = self.client.post(path, content=body, headers=headers)
            except httpx.TransportError as exc:
                attempt += 1
                if attempt == RETRIES:
                    raise DeliveryError(f"POST {path} for {device.device_id}: {exc}") from exc
                time.sleep(0.5 * attempt)
                continue
            if response.status_code == 429 and limited < RATE_LIMIT_RETRIES - 1:
                limited += 1
                time.sleep(min(30.0, _retry_after_s(response)))
                continue
            if response.status_code == 503 and attempt < RETRIES - 1:
                attempt += 1
                time.sleep(0.5 * attempt)
                continue
            break
        if response.status_code >= 400:
            try:
                doc = response.json()
                detail = f"{doc.get('code', '?')}: {doc.get('detail')}"
            except ValueError:
                detail = response.text[:300]
            raise DeliveryError(
                f"POST {path} for {device.device_id}: HTTP {response.status_code} ({detail})"
            )
        return response.json()

    def send_noise(self, device: DeviceRef, frame: Frame) -> None:
        self._post("/v1/ingest/noise", device, wire.encode_frame(frame))

    def send_chunks(self, device: DeviceRef, frames: Sequence[Frame]) -> None:
        stored = self._stored.setdefault(device.device_id, set())
        for i in range(0, len(frames), self.batch):
            part = frames[i : i + self.batch]
            answer = self._post("/v1/ingest/chunks", device, wire.encode_frames(part))
            if answer.get("rejected"):
                raise DeliveryError(
                    f"{device.device_id}: chunks stored earlier with another payload ("
                    + "; ".join(r["reason"] for r in answer["rejected"][:3])
                    + "); a folder replayed twice into one database differs by its time "
                    "shift: use a fresh database"
                )
            stored.update(answer.get("accepted", []))
            stored.update(answer.get("duplicate", []))

    def confirm(self, device: DeviceRef, seqs: set[int], *, timeout_s: float = 0.0) -> set[int]:
        return set(seqs) - self._stored.get(device.device_id, set())

    def refusals(self, device: DeviceRef) -> list[dict]:
        return []

    def close(self) -> None:
        self.client.close()
