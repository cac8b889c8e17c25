"""Initial store: buildings, devices, noise profiles, chunks, events, assessments.

Revision ID: 0001
Revises:
Create Date: 2026-12-14

"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision: str = "0001"
down_revision: str | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# Frozen copies of the model's types: a migration never imports the models.
JSON_DOC = sa.JSON().with_variant(postgresql.JSONB(), "postgresql")
UTC_TIME = sa.DateTime(timezone=True)
TAGS = ("green", "yellow", "red", "unknown")
EVENT_STATUSES = ("open", "closed", "assessed", "failed")


def _in(column: str, values: Sequence[str]) -> str:
    return f"{column} IN (" + ", ".join(f"'{v}'" for v in values) + ")"


def upgrade() -> None:
    op.create_table(
        "buildings",
        sa.Column("building_id", sa.String(64), nullable=False),
        sa.Column("name", sa.String(200), nullable=True),
        sa.Column("structure_type", sa.String(64), nullable=False),
        sa.Column("n_stories", sa.Integer(), nullable=False),
        sa.Column("doc", JSON_DOC, nullable=False),
        sa.Column("created_at", UTC_TIME, nullable=False),
        sa.PrimaryKeyConstraint("building_id", name=op.f("pk_buildings")),
    )
    op.create_table(
        "devices",
        sa.Column("device_id", sa.String(64), nullable=False),
        sa.Column("building_id", sa.String(64), nullable=False),
        sa.Column("floor", sa.Integer(), nullable=False),
        sa.Column("model", sa.String(200), nullable=False),
        sa.Column("nominal_rate_hz", sa.Float(), nullable=False),
        sa.Column("doc", JSON_DOC, nullable=False),
        sa.Column("token_hash", sa.String(64), nullable=False),
        sa.Column("created_at", UTC_TIME, nullable=False),
        sa.Column("token_issued_at", UTC_TIME, nullable=False),
        sa.CheckConstraint("floor >= 0", name=op.f("ck_devices_floor_non_negative")),
        sa.ForeignKeyConstraint(
            ["building_id"],
            ["buildings.building_id"],
            name=op.f("fk_devices_building_id_buildings"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("device_id", name=op.f("pk_devices")),
        sa.UniqueConstraint("token_hash", name=op.f("uq_devices_token_hash")),
    )
    op.create_index(op.f("ix_devices_building_id"), "devices", ["building_id"])
    op.create_table(
        "noise_profiles",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("device_id", sa.String(64), nullable=False),
        sa.Column("received_at", UTC_TIME, nullable=False),
        sa.Column("t_first_ns", sa.BigInteger(), nullable=False),
        sa.Column("t_last_ns", sa.BigInteger(), nullable=False),
        sa.Column("n_samples", sa.Integer(), nullable=False),
        sa.Column("fs_hz", sa.Float(), nullable=False),
        sa.Column("mean_x_m_s2", sa.Float(), nullable=False),
        sa.Column("mean_y_m_s2", sa.Float(), nullable=False),
        sa.Column("mean_z_m_s2", sa.Float(), nullable=False),
        sa.Column("std_x_m_s2", sa.Float(), nullable=False),
        sa.Column("std_y_m_s2", sa.Float(), nullable=False),
        sa.Column("std_z_m_s2", sa.Float(), nullable=False),
        sa.Column("payload", sa.LargeBinary(), nullable=False),
        sa.ForeignKeyConstraint(
            ["device_id"],
            ["devices.device_id"],
            name=op.f("fk_noise_profiles_device_id_devices"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_noise_profiles")),
    )
    op.create_index(
        "ix_noise_profiles_device_received", "noise_profiles", ["device_id", "received_at"]
    )
    op.create_table(
        "chunks",
        sa.Column("device_id", sa.String(64), nullable=False),
        sa.Column("seq", sa.BigInteger(), autoincrement=False, nullable=False),
        sa.Column("t_first_ns", sa.BigInteger(), nullable=False),
        sa.Column("t_last_ns", sa.BigInteger(), nullable=False),
        sa.Column("n_samples", sa.Integer(), nullable=False),
        sa.Column("payload_sha256", sa.String(64), nullable=False),
        sa.Column("payload", sa.LargeBinary(), nullable=False),
        sa.Column("received_at", UTC_TIME, nullable=False),
        sa.ForeignKeyConstraint(
            ["device_id"],
            ["devices.device_id"],
            name=op.f("fk_chunks_device_id_devices"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("device_id", "seq", name=op.f("pk_chunks")),
    )
    op.create_index("ix_chunks_device_t_first", "chunks", ["device_id", "t_first_ns"])
    op.create_index("ix_chunks_received_at", "chunks", ["received_at"])
    op.create_table(
        "events",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("building_id", sa.String(64), nullable=False),
        sa.Column("start_time", UTC_TIME, nullable=False),
        sa.Column("end_time", UTC_TIME, nullable=True),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("detected_at", UTC_TIME, nullable=False),
        sa.Column("updated_at", UTC_TIME, nullable=False),
        sa.CheckConstraint(_in("status", EVENT_STATUSES), name=op.f("ck_events_status")),
        sa.ForeignKeyConstraint(
            ["building_id"],
            ["buildings.building_id"],
            name=op.f("fk_events_building_id_buildings"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_events")),
    )
    op.create_index("ix_events_building_start", "events", ["building_id", "start_time"])
    op.create_index("ix_events_start_time", "events", ["start_time"])
    op.create_table(
        "assessments",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("building_id", sa.String(64), nullable=False),
        sa.Column("event_id", sa.Integer(), nullable=False),
        sa.Column("created_at", UTC_TIME, nullable=False),
        sa.Column("tag", sa.String(8), nullable=False),
        sa.Column("max_peak_idr", sa.Float(), nullable=True),
        sa.Column("result", JSON_DOC, nullable=False),
        sa.Column("provenance", JSON_DOC, nullable=False),
        sa.CheckConstraint(_in("tag", TAGS), name=op.f("ck_assessments_tag")),
        sa.ForeignKeyConstraint(
            ["building_id"],
            ["buildings.building_id"],
            name=op.f("fk_assessments_building_id_buildings"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["event_id"],
            ["events.id"],
            name=op.f("fk_assessments_event_id_events"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_assessments")),
    )
    op.create_index(op.f("ix_assessments_event_id"), "assessments", ["event_id"])
    op.create_index("ix_assessments_building_created", "assessments", ["building_id", "created_at"])


def downgrade() -> None:
    op.drop_table("assessments")
    op.drop_table("events")
    op.drop_table("chunks")
    op.drop_table("noise_profiles")
    op.drop_table("devices")
    op.drop_table("buildings")
