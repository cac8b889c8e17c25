"""``/v1/devices``: phone registration (admin). The answer carries the device's ingest token."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Response

from pipeline.contract import ID_PATTERN
from service.api.deps import AdminDep, SessionDep
from service.api.schemas import DeviceIn, DeviceOut, DeviceRegistered
from service.errors import NotFound
from service.store import repository

router = APIRouter(prefix="/v1/devices", tags=["devices"])


@router.post(
    "",
    dependencies=[AdminDep],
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
    },
)
def register_device(body: DeviceIn, response: Response, session: SessionDep) -> DeviceRegistered:
    device, token, created = repository.register_device(session, body.model_dump(exclude_none=True))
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
    device = repository.get_device(session, device_id)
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
