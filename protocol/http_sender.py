"""The HTTP sender: ``POST /v1/ingest/noise`` and ``/v1/ingest/chunks`` with binary frames.

The server side of HTTP is the service's REST API (``service.api.routes.ingest``).
Every request is answered after commit, so the answer is the acknowledgement:
a chunk the service listed as ``accepted`` or ``duplicate`` is stored. A 4xx
answer raises :class:`DeliveryError` with the service's ``detail``; a 429 (the
device's ingest rate) is sent again after the ``Retry-After`` it names.

A 503 (the database is down, CONTRACT §5) or a connection error (the service
restarting) is sent again, the request being idempotent by ``(device_id, seq)``,
after a bounded exponential backoff: wait ``i`` (from 0) is
``min(BACKOFF_MAX_S, max(BACKOFF_FIRST_S * 2**i, Retry-After))``, the server's
``Retry-After`` (seconds) a lower bound, as RFC 9110 §10.2.3 asks of a client,
and the doubling keeping a thousand phones from hammering a recovering service
(the AWS Architecture Blog's "Exponential Backoff and Jitter", 2015, without the
jitter: the phones' own clocks and sends are spread already). The waits of one
request end ``retry_budget_s`` after its first attempt (60 s by default, which
covers a database restart, reliability test C3): a resend that would start past
that raises :class:`DeliveryError` with the last answer (or connection error). ``sleep`` and
``clock`` are injectable so tests run the policy without waiting.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import httpx

from protocol import wire
from protocol.keys import HTTP_CHUNKS_PATH, HTTP_NOISE_PATH, bearer_header
from protocol.senders import DeliveryError, DeviceRef
from protocol.wire import Frame

RETRY_BUDGET_S = 60.0
"""Default of ``HttpSender(retry_budget_s=)``: seconds from a request's first attempt within
which it is sent again on 503 or no connection."""

BACKOFF_FIRST_S = 0.5
"""The first wait after a 503 or a connection error; each further wait doubles it."""

BACKOFF_MAX_S = 15.0
"""The longest single wait after a 503 or a connection error (``Retry-After`` included)."""

RATE_LIMIT_RETRIES = 10
"""Attempts per request answered 429, each after its ``Retry-After`` (at most 30 s)."""


def _retry_after_s(response: httpx.Response, default_s: float = 1.0) -> float:
    """The answer's ``Retry-After`` in seconds; ``default_s`` if absent, or an HTTP date."""
    try:
        return max(0.0, float(response.headers.get("Retry-After", default_s)))
    except ValueError:  # an HTTP date: wait the default and ask again
        return default_s


def backoff_s(attempt: int, retry_after_s: float = 0.0) -> float:
    """The wait before resend ``attempt`` (0 first) after a 503 or no connection (module doc)."""
    doubled = BACKOFF_FIRST_S * 2.0 ** min(attempt, 32)  # 2**32 x 0.5 s: past any cap
    return min(BACKOFF_MAX_S, max(doubled, retry_after_s))


class HttpSender:
    """Client side over the REST ingest routes; ``batch`` chunks per request at most."""

    def __init__(
        self,
        api: str,
        *,
        batch: int = 50,
        timeout_s: float = 30.0,
        retry_budget_s: float = RETRY_BUDGET_S,
        sleep: Callable[[float], None] = time.sleep,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not retry_budget_s >= 0:
            raise ValueError(f"retry_budget_s must be >= 0 seconds, got {retry_budget_s}")
        self.client = httpx.Client(base_url=api.rstrip("/"), timeout=timeout_s)
        self.batch = batch
        self.retry_budget_s = float(retry_budget_s)
        self.sleep = sleep
        self.clock = clock
        self._stored: dict[str, set[int]] = {}
        self._noise: set[str] = set()  # devices whose noise window the service stored

    def _post(self, path: str, device: DeviceRef, body: bytes) -> dict:
        headers = {**bearer_header(device.token), "Content-Type": wire.MEDIA_TYPE}
        attempt = limited = 0
        deadline = self.clock() + self.retry_budget_s
        while True:
            try:
                response = self.client.post(path, content=body, headers=headers)
            except httpx.TransportError as exc:
                wait_s = backoff_s(attempt)
                if self.clock() + wait_s > deadline:
                    raise DeliveryError(
                        f"POST {path} for {device.device_id}: {exc} ({attempt + 1} attempt(s) "
                        f"within the {self.retry_budget_s:g} s retry budget)"
                    ) from exc
                self.sleep(wait_s)
                attempt += 1
                continue
            if response.status_code == 429 and limited < RATE_LIMIT_RETRIES - 1:
                limited += 1
                self.sleep(min(30.0, _retry_after_s(response)))
                continue
            if response.status_code == 503:
                wait_s = backoff_s(attempt, _retry_after_s(response, 0.0))
                if self.clock() + wait_s <= deadline:
                    self.sleep(wait_s)
                    attempt += 1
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
        self._post(HTTP_NOISE_PATH, device, wire.encode_frame(frame))
        self._noise.add(device.device_id)

    def send_chunks(self, device: DeviceRef, frames: Sequence[Frame]) -> None:
        stored = self._stored.setdefault(device.device_id, set())
        for i in range(0, len(frames), self.batch):
            part = frames[i : i + self.batch]
            answer = self._post(HTTP_CHUNKS_PATH, device, wire.encode_frames(part))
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

    def confirm_noise(self, device: DeviceRef, *, timeout_s: float = 0.0) -> bool:
        """The noise POST's answer came after commit (a refusal raised)."""
        return device.device_id in self._noise

    def refusals(self, device: DeviceRef) -> list[dict]:
        return []

    def close(self) -> None:
        self.client.close()
