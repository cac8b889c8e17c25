"""Liveness and readiness (CONTRACT §5): ``/healthz`` and ``/readyz``.

``/readyz`` also reports the store's storage alarm (:class:`~service.store.db.StorageAlarm`,
RELIABILITY_TESTS C5). A full disk fails every write but no read, so the
answer stays 200 (the dashboard and the tags keep being served, and a load
balancer keeps sending the retries that clear the alarm once space is freed)
with ``status`` ``degraded`` and ``storage`` ``full``; ingest meanwhile
answers 503.
"""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Request
from pydantic import Field
from sqlalchemy.exc import SQLAlchemyError

from service import migrations
from service.api.deps import SessionDep
from service.api.schemas import Health, IsoTime
from service.errors import ServiceUnavailable
from service.store.db import ping, storage_alarm

router = APIRouter(tags=["health"])


class Readiness(Health):
    """``/readyz``: :class:`Health` and the state of the database's storage."""

    storage: Literal["ok", "full"] = Field(
        "ok", description="`full` while writes fail for lack of space (ingest answers 503)"
    )
    storage_full_since: IsoTime | None = Field(
        None, description="the first write that failed for lack of space, ISO-8601 UTC"
    )
    failed_writes: int = Field(0, description="writes failed for lack of space since then")
    storage_detail: str | None = Field(None, description="the database's error message")


@router.get("/healthz", response_model=Health, summary="Liveness: the process answers")
def healthz() -> Health:
    return Health(status="ok")


@router.get(
    "/readyz",
    response_model=Readiness,
    summary="Readiness: the database answers and its schema is at the migrations' head",
    description="`status` is `degraded`, `storage` `full`, while writes fail for lack of space.",
    responses={503: {"description": "database unreachable or not migrated"}},
)
def readyz(request: Request, session: SessionDep) -> Readiness:
    head = request.app.state.schema_head
    try:
        ping(session)
        revision = migrations.current_revision(session.connection())
    except SQLAlchemyError as exc:
        raise ServiceUnavailable(
            f"database unreachable ({type(exc).__name__})", code="database_unreachable"
        ) from None
    if revision != head:
        raise ServiceUnavailable(
            f"database schema is at revision {revision!r}, the service needs {head!r}; "
            "run the migrations (quaketag serve does on start)",
            code="schema_not_migrated",
        )
    storage = storage_alarm(request.app.state.engine).state
    return Readiness(
        status="degraded" if storage.full else "ready",
        database=session.get_bind().dialect.name,
        revision=revision,
        storage="full" if storage.full else "ok",
        storage_full_since=storage.full_since,
        failed_writes=storage.failed_writes,
        storage_detail=storage.detail,
    )
