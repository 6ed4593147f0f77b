"""The store's tables (SQLAlchemy 2 Core) and its schema version.

Tables, one row each per:
  ``schema_version``  migration applied (version, Alembic revision, time); the current schema is
                      the highest version, and Alembic's own ``alembic_version`` agrees with it;
  ``cores``           shared core: content-addressed id, architecture JSON, blob, free-form tags;
  ``core_keys``       lookup key a core was recorded under (a core may carry several keys);
  ``environments``    environment name and its next version number (the per-env counter);
  ``heads``           head version: (env, version) is the key; core id, architecture JSON,
                      protocol, provenance, parent, metrics, soft-delete flag, blob.

Every row of ``cores``, ``core_keys``, ``environments`` and ``heads`` carries ``row_digest``,
the sha256 of its own content (``digests.py``); ``heads`` also ``state_digest`` over what
changes after the save (metrics, deletion).

JSON columns are TEXT holding strict JSON (sorted keys, no NaN), so the same bytes are stored
under SQLite and PostgreSQL and read the same from the ``sqlite3`` shell. Times are ISO 8601 UTC
strings. Changes to these tables go through a new migration in ``migrations/versions``; the
test suite checks that the migrated database and this module agree.
"""

from __future__ import annotations

from sqlalchemy import (
    BigInteger,
    Boolean,
    Column,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    PrimaryKeyConstraint,
    String,
    Table,
    Text,
    false,
)

#: The schema this code reads and writes; migration revision ids are this number, zero-padded.
SCHEMA_VERSION = 3

metadata = MetaData(
    naming_convention={
        "ix": "ix_%(table_name)s_%(column_0_N_name)s",
        "uq": "uq_%(table_name)s_%(column_0_N_name)s",
        "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
        "pk": "pk_%(table_name)s",
    }
)

SHA = String(64)
TIME = String(32)
NAME = String(64)

schema_version = Table(
    "schema_version",
    metadata,
    Column("version", Integer, primary_key=True, autoincrement=False),
    Column("revision", String(32), nullable=False),
    Column("applied_at", TIME, nullable=False),
)

cores = Table(
    "cores",
    metadata,
    Column("id", SHA, primary_key=True),
    Column("architecture", Text, nullable=False),
    Column("blob_sha256", SHA, nullable=False),
    Column("blob_size", BigInteger, nullable=False),
    Column("n_params", BigInteger, nullable=False),
    Column("created_at", TIME, nullable=False),
    Column("tags", Text, nullable=False, server_default="{}"),
    Column("row_digest", SHA, nullable=True),
)

core_keys = Table(
    "core_keys",
    metadata,
    Column("key", String(255), nullable=False),
    Column("core_id", SHA, ForeignKey("cores.id"), nullable=False),
    Column("created_at", TIME, nullable=False),
    Column("row_digest", SHA, nullable=True),
    PrimaryKeyConstraint("key", "core_id"),
    Index(None, "core_id"),
)

environments = Table(
    "environments",
    metadata,
    Column("name", NAME, primary_key=True),
    Column("next_version", Integer, nullable=False, server_default="1"),
    Column("created_at", TIME, nullable=False),
    Column("row_digest", SHA, nullable=True),
)

heads = Table(
    "heads",
    metadata,
    Column("env", NAME, ForeignKey("environments.name"), nullable=False),
    Column("version", Integer, nullable=False, autoincrement=False),
    Column("core_id", SHA, ForeignKey("cores.id"), nullable=False),
    Column("architecture", Text, nullable=False),
    Column("created_at", TIME, nullable=False),
    Column("protocol_name", String(255), nullable=True),
    Column("protocol", Text, nullable=True),
    Column("provenance", Text, nullable=False, server_default="{}"),
    Column("parent_env", NAME, nullable=True),
    Column("parent_version", Integer, nullable=True),
    Column("metrics", Text, nullable=False, server_default="{}"),
    Column("deleted", Boolean, nullable=False, server_default=false()),
    Column("deleted_at", TIME, nullable=True),
    Column("blob_sha256", SHA, nullable=False),
    Column("blob_size", BigInteger, nullable=False),
    Column("n_params", BigInteger, nullable=False),
    Column("row_digest", SHA, nullable=True),
    Column("state_digest", SHA, nullable=True),
    PrimaryKeyConstraint("env", "version"),
    Index(None, "core_id"),
)
