"""``/v1/devices``: phone registration (admin). The answer carries the device's ingest token.

Registration (here and ``POST /v1/buildings``) is throttled (RELIABILITY_TESTS E4,
:class:`service.ratelimit.EnrollmentThrottle`): every attempt spends one from its client
IP's bucket before the admin key is checked (so key guessing is throttled too), and an
authenticated one also from its admin credential's bucket. Over either: 429 with
``Retry-After``, nothing registered.
"""

from __future__ import annotations

import hashlib
from typing import Annotated

from fastapi import APIRouter, Depends, Path, Request, Response

from pipeline.contract import ID_PATTERN
from service.api.deps import AdminDep, SessionDep, SettingsDep, admin_key_header, require_admin
from service.api.schemas import DeviceIn, DeviceOut, DeviceRegistered
from service.errors import EnrollmentThrottled, NotFound
from service.ratelimit import EnrollmentThrottle, RateLimiter
from service.store import devices
from service.store.transactions import unit_of_work

router = APIRouter(prefix="/v1/devices", tags=["devices"])


def _spend(throttle: EnrollmentThrottle, kind: str, key: str, who: str) -> None:
    wait_s = throttle.take(kind, key)
    if wait_s is not None:
        retry = RateLimiter.retry_after_header(wait_s)
        raise EnrollmentThrottled(
            f"registrations from {who} are over the limit of {throttle.rate_per_min:g} per "
            f"minute (burst {throttle.burst:g}); retry in {retry} s",
            retry_after_s=retry,
        )


def require_enrollment(
    request: Request,
    settings: SettingsDep,
    key: Annotated[str | None, Depends(admin_key_header)],
) -> None:
    """Throttle by client IP, check the admin key (401), then throttle by credential."""
    # made by create_app from the settings, like the ingest limiter (tests swap in a fake clock)
    throttle: EnrollmentThrottle = request.app.state.enrollment_throttle
    ip = request.client.host if request.client is not None else "unknown"
    _spend(throttle, "ip", ip, f"client IP {ip}")
    require_admin(settings, key)
    # the credential's bucket is keyed by a digest: the key itself never reaches the logs
    digest = hashlib.sha256(key.encode("utf-8")).hexdigest()[:12]
    _spend(throttle, "admin", f"sha256:{digest}", "this admin credential")


EnrollmentDep = Depends(require_enrollment)
THROTTLED = {
    "description": "registrations from this client IP or admin credential are over their "
    "rate (QUAKETAG_ENROLL_RATE_PER_MIN, QUAKETAG_ENROLL_BURST); see Retry-After",
    "headers": {"Retry-After": {"description": "seconds to wait", "schema": {"type": "string"}}},
}


@router.post(
    "",
    dependencies=[EnrollmentDep],
    response_model=DeviceRegistered,
    status_code=201,
    summary="Register a phone (CONTRACT §1 metadata); returns its ingest token",
    description="The building must be registered and `floor` be one of its floors 0..N. "
    "Registering an existing `device_id` again updates its metadata and rotates its "
    "token (200): the old token stops working. The token is shown only in this answer.",
    responses={
        200: {"model": DeviceRegistered, "description": "existing device, token rotated"},
        401: {"description": "X-Admin-Key missing or wrong"},
        404: {"description": "the building is not registered"},
        422: {"description": "invalid metadata, or floor outside the building"},
        429: THROTTLED,
    },
)
def register_device(body: DeviceIn, response: Response, session: SessionDep) -> DeviceRegistered:
    with unit_of_work(session):
        device, token, created = devices.register_device(
            session, body.model_dump(exclude_none=True)
        )
    response.status_code = 201 if created else 200
    return DeviceRegistered(
        device_id=device.device_id,
        building_id=device.building_id,
        floor=device.floor,
        token=token,
        rotated=not created,
    )


@router.get(
    "/{device_id}",
    dependencies=[AdminDep],
    response_model=DeviceOut,
    summary="A registered phone (never its token)",
    responses={404: {"description": "no such device"}},
)
def get_device(
    device_id: Annotated[str, Path(pattern=ID_PATTERN.pattern)], session: SessionDep
) -> DeviceOut:
    device = devices.get_device(session, device_id)
    if device is None:
        raise NotFound(f"device {device_id!r} is not registered", code="unknown_device")
    return DeviceOut(
        device_id=device.device_id,
        building_id=device.building_id,
        floor=device.floor,
        metadata=device.doc,
        created_at=device.created_at,
        token_issued_at=device.token_issued_at,
    )
