"""Typed FastAPI dependencies: settings, database sessions, the clock, and the two kinds of auth.

- Admin requests (registration) carry ``X-Admin-Key``; it is compared in
  constant time with the configured key (``hmac.compare_digest``).
- Ingest requests carry ``Authorization: Bearer <token>``, the token the
  device got at registration; the store keeps only its SHA-256, so a token
  is looked up by hash. No or an unknown token is 401; a token of another
  device than the data's is 403 (checked in the ingest routes).

Tests override :func:`get_settings`, :func:`get_session` or :func:`get_now_ns`
through ``app.dependency_overrides``.
"""

from __future__ import annotations

import hmac
import time
from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session

from service.errors import Unauthorized
from service.settings import Settings
from service.store.devices import device_for_token
from service.store.models import Device
from service.transport.checks import known_device

admin_key_header = APIKeyHeader(
    name="X-Admin-Key",
    auto_error=False,
    scheme_name="AdminKey",
    description="the service's admin key (QUAKETAG_ADMIN_KEY); needed to register",
)
device_bearer = HTTPBearer(
    auto_error=False,
    scheme_name="DeviceToken",
    description="the token POST /v1/devices returned for this device",
)


def get_settings(request: Request) -> Settings:
    """The app's settings (``create_app(settings)``)."""
    return request.app.state.settings


def get_session(request: Request) -> Iterator[Session]:
    """One database session per request, closed afterwards."""
    session = request.app.state.sessions()
    try:
        yield session
    finally:
        session.close()


def get_now_ns() -> int:
    """The server's clock, UNIX epoch ns (for the timestamp skew check)."""
    return time.time_ns()


async def get_body(request: Request) -> bytes:
    """The raw request body (already capped by the body-size middleware)."""
    return await request.body()


SettingsDep = Annotated[Settings, Depends(get_settings)]
SessionDep = Annotated[Session, Depends(get_session)]
NowNsDep = Annotated[int, Depends(get_now_ns)]
BodyDep = Annotated[bytes, Depends(get_body)]


def require_admin(
    settings: SettingsDep, key: Annotated[str | None, Depends(admin_key_header)]
) -> None:
    """401 unless ``X-Admin-Key`` equals the configured admin key."""
    expected = settings.admin_key_value
    if expected is None:
        raise Unauthorized(
            "no admin key is configured on this service (set QUAKETAG_ADMIN_KEY)",
            scheme="X-Admin-Key",
            code="admin_key_unset",
        )
    if key is None:
        raise Unauthorized("the X-Admin-Key header is missing", scheme="X-Admin-Key")
    if not hmac.compare_digest(key.encode("utf-8"), expected.encode("utf-8")):
        raise Unauthorized("the X-Admin-Key is wrong", scheme="X-Admin-Key")


def current_device(
    session: SessionDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(device_bearer)],
) -> Device:
    """The device whose bearer token the request carries; 401 when none or unknown."""
    if credentials is None or credentials.scheme.lower() != "bearer":
        raise Unauthorized("an 'Authorization: Bearer <device token>' header is required")
    return known_device(device_for_token(session, credentials.credentials))


AdminDep = Depends(require_admin)
DeviceDep = Annotated[Device, Depends(current_device)]
