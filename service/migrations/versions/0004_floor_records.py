"""Floor records: the chain's fused floor records of an assessment, compressed, one row each.

Exports (miniSEED, StationXML) and ``/assessment/floors`` read them; the worker writes them
in the transaction that writes the assessment (:mod:`service.store.records` holds the
format). Assessments written before this revision have none: those routes answer 404
``no_floor_records`` for them.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-24

"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "floor_records",
        sa.Column("assessment_id", sa.Integer(), nullable=False),
        sa.Column("encoding", sa.String(32), nullable=False),
        sa.Column("payload", sa.LargeBinary(), nullable=False),
        sa.ForeignKeyConstraint(
            ["assessment_id"],
            ["assessments.id"],
            name=op.f("fk_floor_records_assessment_id_assessments"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("assessment_id", name=op.f("pk_floor_records")),
    )


def downgrade() -> None:
    op.drop_table("floor_records")
