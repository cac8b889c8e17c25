"""Alembic: upgrade head on a fresh database builds exactly the models' schema; readiness."""

from __future__ import annotations

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import inspect

from service import migrations
from service.api.app import create_app
from service.settings import Settings
from service.store.db import make_engine
from service.store.models import Base
from tests.service.helpers import TestClient

TABLES = {"buildings", "devices", "noise_profiles", "chunks", "events", "assessments"}


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_upgrade_head_on_a_fresh_database(backend, fresh_database_url):
    url = fresh_database_url(backend)
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            assert migrations.current_revision(conn) is None
            assert not TABLES & set(inspect(conn).get_table_names())
        migrations.upgrade(url)
        with engine.connect() as conn:
            assert migrations.current_revision(conn) == migrations.head_revision()
            assert TABLES <= set(inspect(conn).get_table_names())
            # the models and the migrations describe the same schema
            context = MigrationContext.configure(conn, opts={"compare_type": True})
            assert compare_metadata(context, Base.metadata) == []
            if backend == "sqlite":
                assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
                assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
                assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 2  # FULL
        migrations.downgrade(engine, "base")
        with engine.connect() as conn:
            assert not TABLES & set(inspect(conn).get_table_names())
    finally:
        engine.dispose()


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_readyz_needs_a_migrated_database(backend, fresh_database_url, tmp_path):
    url = fresh_database_url(backend)
    settings = Settings(data_dir=tmp_path, database_url=url, admin_key="k")
    with TestClient(create_app(settings)) as client:
        assert client.get("/healthz").status_code == 200
        r = client.get("/readyz")
        assert r.status_code == 503
        assert r.json()["code"] == "schema_not_migrated"
        migrations.upgrade(url)
        r = client.get("/readyz")
        assert r.status_code == 200
        assert r.json()["revision"] == migrations.head_revision()


def test_readyz_when_the_database_is_unreachable(tmp_path):
    url = "postgresql+psycopg://nobody@127.0.0.1:1/none?connect_timeout=1"
    with TestClient(create_app(Settings(data_dir=tmp_path, database_url=url))) as client:
        r = client.get("/readyz")
        assert r.status_code == 503
        assert r.json()["code"] == "database_unreachable"
        assert client.get("/healthz").status_code == 200
