"""Alembic: upgrade head on a fresh database builds exactly the models' schema; readiness."""

from __future__ import annotations

from datetime import UTC, datetime

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import bindparam, inspect, text
from sqlalchemy.orm import Session

from service import migrations
from service.api.app import create_app
from service.settings import Settings
from service.store.db import make_engine
from service.store.models import Base, Device, UTCDateTime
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


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_0003_gives_existing_phones_their_registration_as_placed_at(backend, fresh_database_url):
    """Phones registered before revision 0003 start their probation at their registration."""
    url = fresh_database_url(backend)
    migrations.upgrade(url, "0002")
    engine = make_engine(url)
    try:
        with engine.begin() as conn:
            conn.execute(
                text(
                    "INSERT INTO buildings (building_id, n_stories, structure_type, doc, "
                    "created_at) VALUES ('b1', 2, 'steel-moment-frame', '{}', :t)"
                ).bindparams(bindparam("t", type_=UTCDateTime())),
                {"t": datetime(2026, 1, 1, tzinfo=UTC)},
            )
            conn.execute(
                text(
                    "INSERT INTO devices (device_id, building_id, floor, model, "
                    "nominal_rate_hz, doc, token_hash, created_at, token_issued_at) "
                    "VALUES ('p1', 'b1', 1, 'm', 200.0, '{}', :h, :t, :t)"
                ).bindparams(bindparam("t", type_=UTCDateTime())),
                {"h": "0" * 64, "t": datetime(2026, 3, 4, 5, 6, 7, tzinfo=UTC)},
            )
        migrations.upgrade(url)
        with Session(engine) as session:
            device = session.get(Device, "p1")
            assert (
                device.placed_at == device.created_at == datetime(2026, 3, 4, 5, 6, 7, tzinfo=UTC)
            )
        migrations.downgrade(engine, "0002")
        with engine.connect() as conn:
            assert "placed_at" not in {c["name"] for c in inspect(conn).get_columns("devices")}
            assert conn.execute(text("SELECT count(*) FROM devices")).scalar() == 1
    finally:
        engine.dispose()
