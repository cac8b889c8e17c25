"""Devices: ``placed_at``, when a phone was registered where it now is (its probation's start).

A phone on probation cannot change a tag (:mod:`pipeline.probation`). The probation starts
when the phone is registered, and again when it is registered anew on another building or
floor: a phone's record elsewhere says nothing about what it measures here. Rows of
earlier schemas take their ``created_at``.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-15

"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

UTC_TIME = sa.DateTime(timezone=True)


def upgrade() -> None:
    with op.batch_alter_table("devices") as batch:
        batch.add_column(sa.Column("placed_at", UTC_TIME, nullable=True))
    op.execute("UPDATE devices SET placed_at = created_at")
    with op.batch_alter_table("devices") as batch:
        batch.alter_column("placed_at", existing_type=UTC_TIME, nullable=False)


def downgrade() -> None:
    with op.batch_alter_table("devices") as batch:
        batch.drop_column("placed_at")
