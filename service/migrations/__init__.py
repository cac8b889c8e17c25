"""Alembic migrations of the store, configured in code (no ``alembic.ini`` to ship).

``quaketag serve`` calls :func:`upgrade` on start; the revisions live in
``versions/`` (a package, so a wheel carries them). Developers run Alembic
through ``python -m service.migrations`` (``upgrade``, ``downgrade``,
``current``, ``revision -m MSG [--autogenerate]``), with the database of
``QUAKETAG_DATABASE_URL`` or ``--database-url``.
"""

from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Connection, Engine

SCRIPT_LOCATION = Path(__file__).resolve().parent


def alembic_config(
    database_url: str | None = None, *, connection: Connection | None = None
) -> Config:
    """An Alembic ``Config`` for this package: by URL, or on an open connection."""
    config = Config()
    config.set_main_option("script_location", str(SCRIPT_LOCATION))
    if database_url is not None:
        # ConfigParser interpolation: a literal % in a password must be doubled
        config.set_main_option("sqlalchemy.url", database_url.replace("%", "%%"))
    if connection is not None:
        config.attributes["connection"] = connection
    return config


def upgrade(target: str | Engine, revision: str = "head") -> None:
    """Migrate the database (a URL or an engine) up to ``revision``."""
    if isinstance(target, Engine):
        with target.connect() as conn:
            command.upgrade(alembic_config(connection=conn), revision)
            conn.commit()
    else:
        command.upgrade(alembic_config(target), revision)


def downgrade(target: str | Engine, revision: str) -> None:
    """Migrate the database (a URL or an engine) down to ``revision`` (``base``: empty)."""
    if isinstance(target, Engine):
        with target.connect() as conn:
            command.downgrade(alembic_config(connection=conn), revision)
            conn.commit()
    else:
        command.downgrade(alembic_config(target), revision)


def head_revision() -> str:
    """The newest revision in ``versions/``."""
    head = ScriptDirectory.from_config(alembic_config()).get_current_head()
    if head is None:
        raise RuntimeError(f"no migrations found in {SCRIPT_LOCATION / 'versions'}")
    return head


def current_revision(connection: Connection) -> str | None:
    """The revision the database is at (``None``: never migrated)."""
    return MigrationContext.configure(connection).get_current_revision()
