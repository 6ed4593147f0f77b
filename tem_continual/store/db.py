"""The store's database connection: engines for SQLite and PostgreSQL, transactions, migrations.

SQLite: WAL journal, a busy timeout, foreign keys on and ``synchronous=FULL``, all set on every
new connection. pysqlite's own transaction handling is switched off and the store issues
``BEGIN`` itself, ``BEGIN IMMEDIATE`` for writes, so two writers queue on the database lock
(for up to the busy timeout) instead of failing when one upgrades a read to a write.

PostgreSQL (or any other SQLAlchemy URL): plain transactions; version numbers are allocated
under a row lock (see ``HeadStore.save_head``) and schema creation or upgrade under an advisory
lock, so many machines can share one database.

Schema: Alembic migrations in ``migrations/versions`` (revision ids are the schema version,
zero-padded), run programmatically on an open connection; no alembic.ini is read at runtime.
"""

from __future__ import annotations

import contextlib
import functools
import os
import weakref
from collections.abc import Iterator
from pathlib import Path

from sqlalchemy import Connection, Engine, create_engine, event, inspect, text
from sqlalchemy.engine import URL, make_url
from sqlalchemy.pool import StaticPool

from tem_continual.errors import NotFoundError, SchemaVersionError, StoreError
from tem_continual.store.schema import SCHEMA_VERSION

BUSY_TIMEOUT_S = 60.0
MIGRATIONS = Path(__file__).with_name("migrations")
UPGRADE_HINT = "tem-continual store upgrade --store {where}"

_engines: weakref.WeakSet[Engine] = weakref.WeakSet()


def _after_fork_in_child() -> None:
    # A forked child (a DataLoader worker, a multiprocessing pool) must not reuse the parent's
    # database connections; it opens its own on first use.
    for engine in list(_engines):
        engine.dispose(close=False)


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


def sqlite_url(path: Path) -> URL:
    return URL.create("sqlite", database=str(path))


def parse_url(url: str) -> URL:
    try:
        return make_url(url)
    except Exception as exc:  # sqlalchemy raises ArgumentError, or ValueError for bad ports
        raise StoreError(f"{url!r} is not a database URL ({exc})") from None


def make_engine(url: URL) -> Engine:
    try:
        if url.get_backend_name() == "sqlite":
            engine = _sqlite_engine(url)
        else:
            engine = create_engine(url, pool_pre_ping=True)
    except StoreError:
        raise
    except Exception as exc:  # unknown dialect, missing driver
        safe = url.render_as_string(hide_password=True)
        raise StoreError(f"cannot use database {safe} ({exc})") from None
    _engines.add(engine)
    return engine


def _sqlite_engine(url: URL) -> Engine:
    memory = url.database in (None, "", ":memory:")
    kwargs: dict = {"connect_args": {"timeout": BUSY_TIMEOUT_S, "check_same_thread": False}}
    if memory:
        kwargs["poolclass"] = StaticPool
    engine = create_engine(url, **kwargs)

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection, _record) -> None:
        dbapi_connection.isolation_level = None  # the store issues BEGIN itself (below)
        cur = dbapi_connection.cursor()
        try:
            cur.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
            if not memory:
                cur.execute("PRAGMA journal_mode = WAL")
            cur.execute("PRAGMA synchronous = FULL")
            cur.execute("PRAGMA foreign_keys = ON")
        finally:
            cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Connection) -> None:
        write = conn.get_execution_options().get("tem_write", False)
        conn.exec_driver_sql("BEGIN IMMEDIATE" if write else "BEGIN")

    return engine


@contextlib.contextmanager
def read(engine: Engine) -> Iterator[Connection]:
    with engine.connect() as conn, conn.begin():
        yield conn


@contextlib.contextmanager
def write(engine: Engine) -> Iterator[Connection]:
    """A write transaction: SQLite takes the database's write lock at BEGIN."""
    with engine.connect() as conn:
        conn.execution_options(tem_write=True)
        with conn.begin():
            yield conn


# Schema version -----------------------------------------------------------------------


@functools.lru_cache(maxsize=1)
def _script():
    from alembic.script import ScriptDirectory

    return ScriptDirectory(str(MIGRATIONS))


def _config(conn: Connection):
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    cfg.attributes["connection"] = conn
    return cfg


def known_revisions() -> list[str]:
    """Every migration revision, oldest first."""
    return [r.revision for r in reversed(list(_script().walk_revisions()))]


def head_revision() -> str:
    head = _script().get_current_head()
    assert head is not None
    return head


def current_revision(conn: Connection) -> str | None:
    from alembic.runtime.migration import MigrationContext

    return MigrationContext.configure(conn).get_current_revision()


def _lock_schema(conn: Connection) -> None:
    if conn.dialect.name == "postgresql":
        conn.execute(
            text(
                "SELECT pg_advisory_xact_lock("
                "hashtext('tem-continual schema ' || current_schema()))"
            )
        )


def _state(conn: Connection) -> tuple[str | None, bool]:
    """(current revision, whether the database holds any table at all)."""
    rev = current_revision(conn)
    if rev is not None:
        return rev, True
    return None, bool(inspect(conn).get_table_names())


def _version_of(rev: str) -> str:
    return str(int(rev)) if rev.isdigit() else rev


def ensure_schema(engine: Engine, where: str, *, create: bool, upgrade: bool) -> int | None:
    """Check the database is at this code's schema; create an empty one, upgrade when asked.

    Returns None when the schema was already current, else the schema version found before
    (0 for an empty database). Raises SchemaVersionError for an older schema without
    ``upgrade`` (saying how to upgrade) or for a newer one, and StoreError for a database that
    holds other tables but no store.
    """
    with read(engine) as conn:
        rev, _ = _state(conn)
    if rev == head_revision():
        return None
    with write(engine) as conn:
        _lock_schema(conn)
        rev, has_tables = _state(conn)
        if rev == head_revision():
            return None
        if rev is None:
            if has_tables:
                raise StoreError(
                    f"{where}: the database holds tables but no tem-continual store "
                    "(no alembic_version table); use an empty database or another location"
                )
            if not create:
                raise NotFoundError(f"{where}: no store there yet (the database is empty)")
            _upgrade(conn)
            return 0
        if rev not in known_revisions():
            raise SchemaVersionError(
                f"{where}: the store has schema version {_version_of(rev)}, newer than this "
                f"tem-continual's {SCHEMA_VERSION}; upgrade the tem-continual package to use it"
            )
        if not upgrade:
            raise SchemaVersionError(
                f"{where}: the store has schema version {_version_of(rev)}, this tem-continual "
                f"needs {SCHEMA_VERSION}; back it up, then run: {UPGRADE_HINT.format(where=where)} "
                "(or open it with HeadStore(..., upgrade=True))"
            )
        _upgrade(conn)
        return int(rev)


def _upgrade(conn: Connection, target: str = "head") -> None:
    from alembic import command

    command.upgrade(_config(conn), target)


def migrate_to(conn: Connection, revision: str) -> None:
    """Run migrations up to ``revision`` on an open connection (tests build old stores so)."""
    _upgrade(conn, revision)
