"""The dashboard: static files (no build step) served by the API at ``/``.

``index.html`` comes at ``/``, its script and style under ``/dashboard/``; the
page polls the REST API of CONTRACT §5 from the same origin. Mounting the
static folder under ``/dashboard`` rather than ``/`` keeps unknown API paths
answering JSON 404s.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

STATIC_DIR = Path(__file__).resolve().parent / "static"

router = APIRouter(include_in_schema=False)


@router.get("/")
def index() -> FileResponse:
    return FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-cache"})


def install(app: FastAPI) -> None:
    """Serve the dashboard on ``app``: ``/`` and ``/dashboard/<file>``."""
    app.include_router(router)
    app.mount("/dashboard", StaticFiles(directory=STATIC_DIR), name="dashboard")
