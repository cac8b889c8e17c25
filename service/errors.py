"""The service's exceptions and, in one place, their mapping to HTTP responses.

Every error the service raises on purpose is a :class:`~protocol.errors.ServiceError`;
its class fixes the HTTP status and a default machine-readable ``code``. The base
class and the refusals of bad data a phone can meet (``BadRequest``,
``InvalidInput``, ``WireError``, ``WireFormatError``) are the protocol's
(:mod:`protocol.errors`); the others are here. The responses are always JSON
``{"detail": ..., "code": ...}`` (CONTRACT §5: ``detail`` with a 4xx status for
the caller's fault, never a 500 for bad input). :func:`install_exception_handlers`
maps these, FastAPI's request validation errors, pydantic validation errors
raised in handlers, database outages (503) and bugs (500, logged) to such
responses; the same classes serve the zenoh transport, which logs and counts
them instead.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

from protocol.errors import ServiceError, validation_details

if TYPE_CHECKING:
    from fastapi import FastAPI

log = logging.getLogger(__name__)


class Unauthorized(ServiceError):
    """401: no credentials, or credentials nobody issued."""

    status_code = 401
    code = "unauthorized"

    def __init__(self, detail: str, *, scheme: str = "Bearer", code: str | None = None) -> None:
        super().__init__(detail, code=code, headers={"WWW-Authenticate": scheme})


class Forbidden(ServiceError):
    """403: valid credentials that do not cover this resource (another device's data)."""

    status_code = 403
    code = "forbidden"


class NotFound(ServiceError):
    """404: the resource does not exist."""

    status_code = 404
    code = "not_found"


class Conflict(ServiceError):
    """409: the request contradicts what is stored (a different doc for an existing id)."""

    status_code = 409
    code = "conflict"


class TooManyRequests(ServiceError):
    """429: the device's token is over its ingest rate; ``Retry-After`` says when to retry."""

    status_code = 429
    code = "rate_limited"

    def __init__(self, detail: str, *, retry_after_s: str) -> None:
        super().__init__(detail, headers={"Retry-After": retry_after_s})


class EnrollmentThrottled(TooManyRequests):
    """429: registrations from this admin credential or client IP are over their rate (E4)."""

    code = "enrollment_throttled"


class PayloadTooLarge(ServiceError):
    """413: the request body is over ``max_request_bytes``."""

    status_code = 413
    code = "body_too_large"


class UnsupportedMediaType(ServiceError):
    """415: a Content-Type the endpoint does not read."""

    status_code = 415
    code = "unsupported_media_type"


class ServiceUnavailable(ServiceError):
    """503: the database (or another dependency) is down; retry later."""

    status_code = 503
    code = "unavailable"


def install_exception_handlers(app: FastAPI) -> None:
    """Map every error to a JSON response with ``detail`` (the one place that does)."""
    import pydantic
    from fastapi.exceptions import RequestValidationError
    from fastapi.responses import JSONResponse
    from sqlalchemy.exc import OperationalError
    from starlette.exceptions import HTTPException as StarletteHTTPException

    from service.store.db import is_storage_full

    async def service_error(_request, exc: ServiceError) -> JSONResponse:
        if exc.status_code >= 500:
            log.warning("%s: %s", type(exc).__name__, exc.detail)
        return JSONResponse(exc.body(), status_code=exc.status_code, headers=exc.headers)

    async def request_validation(_request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse(
            {"detail": validation_details(list(exc.errors())), "code": "invalid_input"},
            status_code=422,
        )

    async def pydantic_validation(_request, exc: pydantic.ValidationError) -> JSONResponse:
        return JSONResponse(
            {"detail": validation_details(exc.errors()), "code": "invalid_input"},
            status_code=422,
        )

    async def http_exception(_request, exc: StarletteHTTPException) -> JSONResponse:
        return JSONResponse(
            {"detail": exc.detail, "code": f"http_{exc.status_code}"},
            status_code=exc.status_code,
            headers=getattr(exc, "headers", None),
        )

    async def database_down(_request, exc: OperationalError) -> JSONResponse:
        if is_storage_full(exc.orig):
            # the store's alarm logs the episode once (service.store.db.StorageAlarm)
            log.debug("database storage full: %s", exc.orig)
            reason = "the database's storage is full; nothing was stored: retry later"
        else:
            log.warning("database error: %s", exc)
            reason = "the database is unavailable; retry later"
        body = ServiceUnavailable(reason).body()
        return JSONResponse(body, status_code=503, headers={"Retry-After": "5"})

    async def unexpected(_request, exc: Exception) -> JSONResponse:
        # a bug, not the caller's fault: logged with its traceback, answered in JSON
        log.error("unhandled %s", type(exc).__name__, exc_info=exc)
        return JSONResponse(
            {"detail": "internal server error", "code": "internal_error"}, status_code=500
        )

    app.add_exception_handler(ServiceError, service_error)
    app.add_exception_handler(RequestValidationError, request_validation)
    app.add_exception_handler(pydantic.ValidationError, pydantic_validation)
    app.add_exception_handler(StarletteHTTPException, http_exception)
    app.add_exception_handler(OperationalError, database_down)
    app.add_exception_handler(Exception, unexpected)
