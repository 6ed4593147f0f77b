"""Initial store schema: cores, environments with a version counter, head versions.

Revision ID: 0001
Revises:
Create Date: 2026-12-13
"""

from __future__ import annotations

import datetime

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="microseconds")


def upgrade() -> None:
    version_table = op.create_table(
        "schema_version",
        sa.Column("version", sa.Integer, nullable=False, autoincrement=False),
        sa.Column("revision", sa.String(32), nullable=False),
        sa.Column("applied_at", sa.String(32), nullable=False),
        sa.PrimaryKeyConstraint("version", name="pk_schema_version"),
    )
    op.create_table(
        "cores",
        sa.Column("id", sa.String(64), nullable=False),
        sa.Column("architecture", sa.Text, nullable=False),
        sa.Column("blob_sha256", sa.String(64), nullable=False),
        sa.Column("blob_size", sa.BigInteger, nullable=False),
        sa.Column("n_params", sa.BigInteger, nullable=False),
        sa.Column("created_at", sa.String(32), nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_cores"),
    )
    op.create_table(
        "environments",
        sa.Column("name", sa.String(64), nullable=False),
        sa.Column("next_version", sa.Integer, nullable=False, server_default="1"),
        sa.Column("created_at", sa.String(32), nullable=False),
        sa.PrimaryKeyConstraint("name", name="pk_environments"),
    )
    op.create_table(
        "heads",
        sa.Column("env", sa.String(64), nullable=False),
        sa.Column("version", sa.Integer, nullable=False, autoincrement=False),
        sa.Column("core_id", sa.String(64), nullable=False),
        sa.Column("architecture", sa.Text, nullable=False),
        sa.Column("created_at", sa.String(32), nullable=False),
        sa.Column("protocol_name", sa.String(255), nullable=True),
        sa.Column("protocol", sa.Text, nullable=True),
        sa.Column("provenance", sa.Text, nullable=False, server_default="{}"),
        sa.Column("parent_env", sa.String(64), nullable=True),
        sa.Column("parent_version", sa.Integer, nullable=True),
        sa.Column("metrics", sa.Text, nullable=False, server_default="{}"),
        sa.Column("deleted", sa.Boolean, nullable=False, server_default=sa.false()),
        sa.Column("deleted_at", sa.String(32), nullable=True),
        sa.Column("blob_sha256", sa.String(64), nullable=False),
        sa.Column("blob_size", sa.BigInteger, nullable=False),
        sa.Column("n_params", sa.BigInteger, nullable=False),
        sa.PrimaryKeyConstraint("env", "version", name="pk_heads"),
        sa.ForeignKeyConstraint(["env"], ["environments.name"], name="fk_heads_env_environments"),
        sa.ForeignKeyConstraint(["core_id"], ["cores.id"], name="fk_heads_core_id_cores"),
    )
    op.create_index("ix_heads_core_id", "heads", ["core_id"])
    op.bulk_insert(version_table, [{"version": 1, "revision": revision, "applied_at": _now()}])


def downgrade() -> None:
    op.drop_index("ix_heads_core_id", table_name="heads")
    op.drop_table("heads")
    op.drop_table("environments")
    op.drop_table("cores")
    op.drop_table("schema_version")
