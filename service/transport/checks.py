"""The ingest checks, one copy for every path: HTTP routes, zenoh and the memory transport.

Each path runs them in its own order, which the tests pin:

- HTTP (``service.api.routes.ingest``): body size (the app's ``BodySizeLimit``
  middleware), bearer token (``current_device``, :func:`known_device`), media
  type, decoding (:mod:`protocol.wire`), :func:`check_frames` (kind and device
  of every frame, then the stamps), then :func:`check_rate` for the request's
  chunks (a noise window counts one). A request is refused whole.
- A message transport (:class:`~service.transport.base.Ingestor`): :func:`check_size`,
  the key (:func:`protocol.keys.parse_key`), :func:`authorise` (token, and the
  key is the token's device), :func:`check_rate` for a chunk before it is
  decoded (a flood costs no decoding), decoding, then :func:`check_frames` of
  the one frame.

The refusals are the same classes and codes on both paths; their sentences
differ only where they name where the data arrived (an endpoint, a key):
:class:`Wording`.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol, TypeVar

from pipeline.contract import EARLIEST_EPOCH_S
from pipeline.units import NS_PER_S
from protocol.errors import WireError
from protocol.keys import DataKey
from protocol.wire import Frame, FrameKind
from service.errors import Forbidden, PayloadTooLarge, TooManyRequests, Unauthorized
from service.ratelimit import RateLimiter
from service.settings import Settings


@dataclass(frozen=True)
class Wording:
    """How a path's refusals name where data arrived (``str.format`` templates)."""

    wrong_kind: str
    """A frame of another kind: ``seq``, ``got`` and ``want`` (kind names)."""
    wrong_device: str
    """A frame of another device: ``got`` (the frame's id) and ``want`` (the token's)."""
    over_rate: str
    """What an over-rate refusal turns away: ``n`` chunks."""


HTTP_WORDING = Wording(
    wrong_kind="frame seq {seq} is a {got}; this endpoint takes {want} frames",
    wrong_device="data names device {got!r}; the token is for {want!r}",
    over_rate="{n} chunk(s) refused",
)
MESSAGE_WORDING = Wording(
    wrong_kind="a {got} frame was published on a {want} key",
    wrong_device="frame names device {got!r}; the key and token are for {want!r}",
    over_rate="chunk refused, send it again later",
)


class Registered(Protocol):
    """A device as the checks read it (the ORM row or the store's token lookup)."""

    device_id: str
    building_id: str
    floor: int
    token_hash: str


DeviceT = TypeVar("DeviceT", bound=Registered)


def check_size(n_bytes: int, limit: int) -> None:
    """A message over ``max_request_bytes`` is refused before anything else is read."""
    if n_bytes > limit:
        raise PayloadTooLarge(f"payload of {n_bytes} bytes exceeds {limit} bytes")


def known_device(device: DeviceT | None) -> DeviceT:
    """The device a token was looked up to; 401 ``invalid_token`` when there is none."""
    if device is None:
        raise Unauthorized("the device token is unknown or was rotated", code="invalid_token")
    return device


def authorise(where: DataKey, token: str | None, device: DeviceT | None) -> DeviceT:
    """The token's device (``device``, looked up by the caller), which must be the key's."""
    if not token:
        raise Unauthorized("the attachment must carry the device token", code="missing_token")
    device = known_device(device)
    registered = (device.building_id, device.floor, device.device_id)
    if registered != (where.building_id, where.floor, where.device_id):
        raise Forbidden(
            f"key {where} does not match the token's device "
            f"({device.building_id}/{device.floor}/{device.device_id})",
            code="key_mismatch",
        )
    return device


def check_rate(limiter: RateLimiter, device: Registered, n_chunks: int, wording: Wording) -> None:
    """429 with ``Retry-After`` when the device's token is over its rate (nothing is stored)."""
    wait_s = limiter.take(device.token_hash, n_chunks)
    if wait_s is not None:
        raise TooManyRequests(
            f"device {device.device_id!r} is over its ingest rate of "
            f"{limiter.rate:g} chunks/s (burst {limiter.burst:g}); "
            + wording.over_rate.format(n=n_chunks),
            retry_after_s=limiter.retry_after_header(wait_s),
        )


def check_frames(
    frames: Sequence[Frame],
    kind: FrameKind,
    device_id: str,
    settings: Settings,
    now_ns: int,
    wording: Wording,
) -> None:
    """Decoded frames, in order: each of ``kind`` and of the token's device, then every
    stamp in range of the server's clock ``now_ns`` (:func:`check_stamp_range`)."""
    for frame in frames:
        if frame.kind is not kind:
            raise WireError(
                wording.wrong_kind.format(
                    seq=frame.seq, got=frame.kind.name.lower(), want=kind.name.lower()
                ),
                code="bad_kind",
            )
        if frame.device_id != device_id:
            raise Forbidden(
                wording.wrong_device.format(got=frame.device_id, want=device_id),
                code="device_mismatch",
            )
    check_stamp_range(
        frames,
        now_ns=now_ns,
        max_future_skew_s=settings.max_future_skew_s,
        max_past_age_s=settings.max_past_age_s,
    )


def check_stamp_range(
    frames: Iterable[Frame],
    *,
    now_ns: int,
    max_future_skew_s: float | None,
    max_past_age_s: float | None = None,
) -> None:
    """Stamps must be UNIX epoch times after 2000-01-01 and not too far from the server's clock.

    ``max_future_skew_s`` (s): a stamp later than ``now_ns`` plus this is
    refused (a phone clock can be off by about a second, CONTRACT §1; much
    more is a broken clock or a forged message). ``max_past_age_s`` (s),
    when given, refuses stamps older than ``now_ns`` minus it. ``None``
    disables either check.
    """
    earliest_ns = int(EARLIEST_EPOCH_S * NS_PER_S)
    latest_ns = None if max_future_skew_s is None else now_ns + int(max_future_skew_s * NS_PER_S)
    oldest_ns = None if max_past_age_s is None else now_ns - int(max_past_age_s * NS_PER_S)
    for frame in frames:
        first, last = frame.t_first_ns, frame.t_last_ns
        if first < earliest_ns:
            raise WireError(
                f"{_what(frame)}: stamp {first} ns is before 2000-01-01; stamps are UNIX epoch ns",
                code="timestamp_out_of_range",
            )
        if oldest_ns is not None and first < oldest_ns:
            raise WireError(
                f"{_what(frame)}: stamp {first} ns is more than {max_past_age_s} s in the past",
                code="timestamp_out_of_range",
            )
        if latest_ns is not None and last > latest_ns:
            ahead_s = (last - now_ns) / NS_PER_S
            raise WireError(
                f"{_what(frame)}: stamp {last} ns is {ahead_s:.1f} s ahead of the server's "
                f"clock (tolerance {max_future_skew_s} s)",
                code="timestamp_out_of_range",
            )


def _what(frame: Frame) -> str:
    """How a refusal names a frame: ``chunk b17-f2-p03/7``."""
    return f"{frame.kind.name.lower()} {frame.device_id}/{frame.seq}"
