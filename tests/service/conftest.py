"""Fixtures of the service tests: a migrated database on SQLite AND on PostgreSQL, an app, a client.

Every database test runs twice, once per backend (``db_backend`` is
parametrized). PostgreSQL is the real server on 127.0.0.1:5432, database
``test`` (``QUAKETAG_TEST_POSTGRES_URL`` overrides); each test session works
in a schema of its own, dropped at the end, so parallel sessions do not
meet. An unreachable server FAILS the tests: CI starts it, and a skipped
backend would hide a broken one.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator

import pytest
from sqlalchemy import Engine, create_engine, text
from sqlalchemy.exc import OperationalError

from service import migrations
from service.api.app import create_app
from service.settings import Settings
from service.store.db import make_engine, make_sessionmaker
from service.store.models import Base
from tests.service.helpers import ADMIN_KEY, TestClient

POSTGRES_URL = os.environ.get(
    "QUAKETAG_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)


def postgres_schema_url(schema: str) -> str:
    """The test server's URL with ``search_path`` set to ``schema``."""
    return f"{POSTGRES_URL}?options=-csearch_path%3D{schema}"


class PostgresSchemas:
    """Creates throw-away schemas on the test server; drops them all at the end."""

    def __init__(self) -> None:
        self.admin = create_engine(POSTGRES_URL, isolation_level="AUTOCOMMIT")
        try:
            with self.admin.connect() as conn:
                conn.execute(text("SELECT 1"))
        except OperationalError as exc:
            self.admin.dispose()
            pytest.fail(
                f"PostgreSQL is not reachable at {POSTGRES_URL} ({exc.orig}); the service "
                "tests need it (set QUAKETAG_TEST_POSTGRES_URL for another server)"
            )
        self.created: list[str] = []

    def new(self) -> str:
        schema = f"qt_test_{uuid.uuid4().hex[:12]}"
        with self.admin.connect() as conn:
            conn.execute(text(f'CREATE SCHEMA "{schema}"'))
        self.created.append(schema)
        return postgres_schema_url(schema)

    def close(self) -> None:
        with self.admin.connect() as conn:
            for schema in self.created:
                conn.execute(text(f'DROP SCHEMA IF EXISTS "{schema}" CASCADE'))
        self.admin.dispose()


@pytest.fixture(scope="session")
def postgres_schemas() -> Iterator[PostgresSchemas]:
    schemas = PostgresSchemas()
    yield schemas
    schemas.close()


@pytest.fixture(scope="session")
def fresh_database_url(tmp_path_factory, postgres_schemas):
    """A factory of empty, never-migrated databases: ``fresh_database_url(backend)``."""

    def make(backend: str) -> str:
        if backend == "sqlite":
            return f"sqlite:///{tmp_path_factory.mktemp('fresh') / 'quaketag.db'}"
        return postgres_schemas.new()

    return make


@pytest.fixture(scope="session", params=["sqlite", "postgresql"])
def db_backend(request) -> str:
    return request.param


@pytest.fixture(scope="session")
def _migrated_engines(fresh_database_url) -> Iterator[dict[str, Engine]]:
    engines: dict[str, Engine] = {}
    yield engines
    for engine in engines.values():
        engine.dispose()


@pytest.fixture
def db(db_backend, fresh_database_url, _migrated_engines) -> Engine:
    """A migrated database of the backend, emptied before the test (migrated once per session)."""
    engine = _migrated_engines.get(db_backend)
    if engine is None:
        engine = make_engine(fresh_database_url(db_backend))
        migrations.upgrade(engine)
        _migrated_engines[db_backend] = engine
    with engine.begin() as conn:
        for table in reversed(Base.metadata.sorted_tables):
            conn.execute(table.delete())
    return engine


@pytest.fixture
def sessions(db):
    return make_sessionmaker(db)


@pytest.fixture
def settings(db, tmp_path) -> Settings:
    return Settings(
        data_dir=tmp_path,
        database_url=db.url.render_as_string(hide_password=False),
        admin_key=ADMIN_KEY,
    )


@pytest.fixture
def app(settings, db):
    return create_app(settings, engine=db)


@pytest.fixture
def client(app) -> Iterator[TestClient]:
    with TestClient(app) as test_client:
        yield test_client
