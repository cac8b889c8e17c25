"""Alembic environment of the quaketag store (configured in code, no alembic.ini).

:func:`service.migrations.alembic_config` builds the config. A caller that
already holds a connection passes it as ``config.attributes["connection"]``
(the tests do, to migrate inside a PostgreSQL schema); otherwise the URL
option ``sqlalchemy.url`` is used. SQLite gets batch mode, so later
migrations can alter columns (SQLite has no ALTER COLUMN).
"""

from __future__ import annotations

from alembic import context

from service.store.db import make_engine
from service.store.models import Base

config = context.config
target_metadata = Base.metadata


def _configure(connection) -> None:
    context.configure(
        connection=connection,
        target_metadata=target_metadata,
        render_as_batch=connection.dialect.name == "sqlite",
        compare_type=True,
    )
    with context.begin_transaction():
        context.run_migrations()


def run_offline() -> None:
    context.configure(
        url=config.get_main_option("sqlalchemy.url"),
        target_metadata=target_metadata,
        literal_binds=True,
        dialect_opts={"paramstyle": "named"},
    )
    with context.begin_transaction():
        context.run_migrations()


def run_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _configure(connection)
        return
    engine = make_engine(config.get_main_option("sqlalchemy.url"))
    try:
        with engine.connect() as conn:
            _configure(conn)
            conn.commit()
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_offline()
else:
    run_online()
