"""Liveness and readiness (CONTRACT §5): ``/healthz`` and ``/readyz``."""

from __future__ import annotations

from fastapi import APIRouter, Request
from sqlalchemy.exc import SQLAlchemyError

from service import migrations
from service.api.deps import SessionDep
from service.api.schemas import Health
from service.errors import ServiceUnavailable
from service.store import repository

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="Liveness: the process answers")
def healthz() -> Health:
    return Health(status="ok")


@router.get(
    "/readyz",
    response_model=Health,
    summary="Readiness: the database answers and its schema is at the migrations' head",
    responses={503: {"description": "database unreachable or not migrated"}},
)
def readyz(request: Request, session: SessionDep) -> Health:
    head = request.app.state.schema_head
    try:
        repository.ping(session)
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
    return Health(status="ready", database=session.get_bind().dialect.name, revision=revision)
