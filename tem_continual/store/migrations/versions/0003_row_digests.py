"""Row digests: ``row_digest`` on cores, core_keys, environments and heads, ``state_digest``
on heads, computed here for the rows already stored (see ``tem_continual/store/digests.py``).

Head files written before this schema name their environment and core but not their version;
they stay valid (``load`` checks what they name).

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-16
"""

from __future__ import annotations

import datetime

import sqlalchemy as sa
from alembic import context, op

from tem_continual.store import digests

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

_KEYS = {
    "cores": ("id",),
    "core_keys": ("key", "core_id"),
    "environments": ("name",),
    "heads": ("env", "version"),
}


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="microseconds")


def upgrade() -> None:
    for table in _KEYS:
        op.add_column(table, sa.Column("row_digest", sa.String(64), nullable=True))
    op.add_column("heads", sa.Column("state_digest", sa.String(64), nullable=True))
    if context.is_offline_mode():
        # the digests are computed from each row's values, which a SQL script cannot read
        raise RuntimeError(
            "migration 0003 computes every row's digest from its values: run it online "
            "(tem-continual store upgrade), not as --sql"
        )
    conn = op.get_bind()
    for table, key in _KEYS.items():
        names = {*digests.COLUMNS[table], *key}
        if table == "heads":
            names |= {"metrics", "deleted_at"}
        cols = [sa.column(c) for c in sorted(names)]
        if table == "heads":
            cols.append(sa.column("deleted", sa.Boolean))
        t = sa.table(table, *cols, sa.column("row_digest"), sa.column("state_digest"))
        rows = conn.execute(sa.select(*[t.c[c.name] for c in cols])).mappings().all()
        for row in rows:
            values = {"row_digest": digests.digest(table, row)}
            if table == "heads":
                values["state_digest"] = digests.state_digest({**row, **values})
            where = [t.c[k] == row[k] for k in key]
            conn.execute(sa.update(t).where(*where).values(**values))
    version_table = sa.table(
        "schema_version",
        sa.column("version", sa.Integer),
        sa.column("revision", sa.String),
        sa.column("applied_at", sa.String),
    )
    op.bulk_insert(version_table, [{"version": 3, "revision": revision, "applied_at": _now()}])


def downgrade() -> None:
    op.execute("DELETE FROM schema_version WHERE version = 3")
    op.drop_column("heads", "state_digest")
    for table in _KEYS:
        op.drop_column(table, "row_digest")
