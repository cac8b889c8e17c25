"""The FastAPI application: :func:`create_app` wires settings, store, routers and errors.

The app does not migrate the database: ``quaketag serve`` runs
:func:`service.migrations.upgrade` first, and ``/readyz`` stays 503 until the
schema is at the migrations' head. Ingest listeners (the per-building
workers) receive every newly stored chunk and noise window after its commit.
The chunks of concurrent ingest requests are committed together by the
app's :class:`~service.store.group_commit.GroupCommitter` (``group_commit``),
which the app's shutdown drains.
"""

from __future__ import annotations

import asyncio
import json
import logging
from collections.abc import AsyncIterator, Callable, Sequence
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic.json_schema import models_json_schema
from sqlalchemy import Engine

from protocol.wire import ChunkBatchJSON, Frame, NoiseJSON
from service import dashboard, migrations
from service.api.routes import buildings, devices, events, exports, gaps, health, ingest
from service.errors import PayloadTooLarge, install_exception_handlers
from service.ratelimit import EnrollmentThrottle, RateLimiter
from service.settings import Settings
from service.store.db import make_engine, make_sessionmaker
from service.store.group_commit import GroupCommitter
from service.store.models import Device

log = logging.getLogger(__name__)

IngestListener = Callable[[Device, Sequence[Frame]], None]
"""Called after commit with the device and its newly stored frames (chunks, or one noise).

It runs in the thread that committed (the group committer's for HTTP chunks,
the request's for noise, the transport's over zenoh) and must return quickly
(hand the frames to a queue); an exception is logged and does not change the
answer, since the data is already stored.
"""

API_VERSION = "1"


def create_app(
    settings: Settings | None = None,
    *,
    engine: Engine | None = None,
    listeners: Sequence[IngestListener] = (),
) -> FastAPI:
    """The quaketag REST API on ``settings`` (default: from the environment).

    ``engine`` replaces the one made from ``settings.database_url`` (the
    caller then owns and disposes it).
    """
    settings = settings or Settings()
    own_engine = engine is None
    engine = engine or make_engine(settings.database_url)

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        yield
        # the requests still queued are committed (or refused) before the engine goes
        await asyncio.to_thread(_app.state.group_commit.close)
        if own_engine:
            engine.dispose()

    app = FastAPI(
        title="quaketag",
        version=API_VERSION,
        summary="Post-earthquake building damage tags from phones lying on desks",
        description=(
            "Registration of buildings and phones, ingest of their accelerometer chunks "
            "and pre-event noise, and the assessments of CONTRACT §5. Errors are JSON "
            '`{"detail": ..., "code": ...}`.'
        ),
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.engine = engine
    app.state.sessions = make_sessionmaker(engine)
    app.state.schema_head = migrations.head_revision()
    app.state.listeners = list(listeners)
    app.state.rate_limiter = RateLimiter(
        settings.ingest_rate_chunks_per_s, settings.ingest_burst_chunks
    )
    app.state.enrollment_throttle = EnrollmentThrottle(
        settings.enroll_rate_per_min,
        settings.enroll_burst,
        alert_interval_s=settings.enroll_alert_interval_s,
    )
    app.state.notify_ingest = lambda device, frames: _notify(app, device, frames)
    app.state.group_commit = GroupCommitter(app.state.sessions, app.state.notify_ingest)

    install_exception_handlers(app)
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_request_bytes)
    for module in (health, buildings, devices, gaps, ingest, events, exports):
        app.include_router(module.router)
    dashboard.install(app)
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app


def _notify(app: FastAPI, device: Device, frames: Sequence[Frame]) -> None:
    for listener in app.state.listeners:
        try:
            listener(device, frames)
        except Exception:
            log.exception("ingest listener %r failed on device %s", listener, device.device_id)


def _openapi(app: FastAPI) -> dict:
    """The generated schema plus the wire's JSON bodies, which the ingest routes read by hand."""
    if app.openapi_schema is None:
        schema = get_openapi(
            title=app.title,
            version=app.version,
            summary=app.summary,
            description=app.description,
            routes=app.routes,
        )
        _, defs = models_json_schema(
            [(ChunkBatchJSON, "validation"), (NoiseJSON, "validation")],
            ref_template="#/components/schemas/{model}",
        )
        schema.setdefault("components", {}).setdefault("schemas", {}).update(defs["$defs"])
        app.openapi_schema = schema
    return app.openapi_schema


class BodySizeLimit:
    """ASGI middleware: a request body over ``max_bytes`` gets 413 before the app runs.

    A declared ``Content-Length`` over the limit is refused without reading a
    byte; otherwise the body is read as it streams in (chunked uploads
    included) and refused as soon as the count passes the limit, so memory
    stays bounded by ``max_bytes``. An accepted body is handed on whole.
    """

    def __init__(self, app, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = _content_length(scope)
        if declared is not None and declared > self.max_bytes:
            await self._refuse(send, f"request body of {declared} bytes")
            return
        parts: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                await self._refuse(send, f"request body of more than {self.max_bytes} bytes")
                return
            parts.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(parts)
        delivered = False

        async def replay():
            nonlocal delivered
            if not delivered:
                delivered = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _refuse(self, send, what: str) -> None:
        error = PayloadTooLarge(f"{what} exceeds the limit of {self.max_bytes} bytes")
        payload = json.dumps(error.body()).encode("utf-8")
        await send(
            {
                "type": "http.response.start",
                "status": error.status_code,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(payload)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": payload})


def _content_length(scope) -> int | None:
    for name, value in scope.get("headers", ()):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None
