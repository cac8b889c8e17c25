"""Property-based requests over the whole OpenAPI schema (schemathesis), bounded in size.

Every operation of ``/openapi.json`` gets generated requests, authorised as the admin and
as a registered device (so the generator reaches past the auth checks into the bodies):
none may answer 5xx, every 4xx carries a JSON ``detail``, and an ingest request answered
with a 4xx stores nothing.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from sqlalchemy import func, select

from service import migrations
from service.api.app import create_app
from service.settings import Settings
from service.store.db import make_engine, make_sessionmaker
from service.store.models import Chunk, NoiseProfile
from tests.service.helpers import ADMIN_KEY, TestClient, register

MAX_EXAMPLES = 15
"""Generated requests per operation: enough to reach every schema branch once or twice, and
to keep the run near half a minute."""


def _app():
    """A migrated SQLite app in a temporary folder (built at import: schemathesis reads the
    schema when the module is collected)."""
    folder = Path(tempfile.mkdtemp(prefix="quaketag-schemathesis-"))
    url = f"sqlite:///{folder / 'quaketag.db'}"
    engine = make_engine(url)
    migrations.upgrade(engine)
    settings_ = Settings(data_dir=folder, database_url=url, admin_key=ADMIN_KEY)
    return create_app(settings_, engine=engine), engine, folder


APP, ENGINE, FOLDER = _app()
schema = schemathesis.openapi.from_asgi("/openapi.json", APP)


@pytest.fixture(scope="module")
def live():
    """The example building and one registered device; the folder goes at the end."""
    with TestClient(APP) as client:
        token = register(client, "b17-f1-p01")["b17-f1-p01"]
    yield make_sessionmaker(ENGINE), token
    ENGINE.dispose()
    shutil.rmtree(FOLDER, ignore_errors=True)


def _stored(sessions) -> int:
    with sessions() as session:
        chunks = session.scalar(select(func.count()).select_from(Chunk))
        noise = session.scalar(select(func.count()).select_from(NoiseProfile))
    return int(chunks) + int(noise)


@schema.parametrize()
@settings(
    max_examples=MAX_EXAMPLES,
    deadline=None,
    suppress_health_check=list(HealthCheck),
)
def test_generated_requests_never_crash_the_api(case, live):
    sessions, token = live
    before = _stored(sessions)
    headers = {"X-Admin-Key": ADMIN_KEY, "Authorization": f"Bearer {token}"}
    response = case.call(headers=headers)
    assert response.status_code < 500, (case.method, case.path, response.text[:300])
    if 400 <= response.status_code < 500:
        assert "detail" in response.json(), response.text[:300]
        if case.path.startswith("/v1/ingest"):
            assert _stored(sessions) == before
