"""Core lookup: free-form tags on each core and the keys it was recorded under.

The continual runner reuses a core trained from the same protocol settings and data; it finds
one by key (``HeadStore.find_core(key=...)``). Existing cores get empty tags and no key.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-13
"""

from __future__ import annotations

import datetime

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="microseconds")


def upgrade() -> None:
    op.add_column("cores", sa.Column("tags", sa.Text, nullable=False, server_default="{}"))
    op.create_table(
        "core_keys",
        sa.Column("key", sa.String(255), nullable=False),
        sa.Column("core_id", sa.String(64), nullable=False),
        sa.Column("created_at", sa.String(32), nullable=False),
        sa.PrimaryKeyConstraint("key", "core_id", name="pk_core_keys"),
        sa.ForeignKeyConstraint(["core_id"], ["cores.id"], name="fk_core_keys_core_id_cores"),
    )
    op.create_index("ix_core_keys_core_id", "core_keys", ["core_id"])
    version_table = sa.table(
        "schema_version",
        sa.column("version", sa.Integer),
        sa.column("revision", sa.String),
        sa.column("applied_at", sa.String),
    )
    op.bulk_insert(version_table, [{"version": 2, "revision": revision, "applied_at": _now()}])


def downgrade() -> None:
    op.execute("DELETE FROM schema_version WHERE version = 2")
    op.drop_index("ix_core_keys_core_id", table_name="core_keys")
    op.drop_table("core_keys")
    # A plain ALTER TABLE ... DROP COLUMN (SQLite >= 3.35): batch mode would copy the table,
    # which foreign keys from heads forbid.
    op.drop_column("cores", "tags")
