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

Reading never writes: a store opened for reading uses a read-only SQLite connection
(``mode=ro``, falling back to ``immutable=1`` when the folder cannot hold the WAL's ``-shm``
file, as on a store owned by another user), skips ``journal_mode``, and creates no file; the
read-write connection is opened on the first write only.
"""

from __future__ import annotations

import contextlib
import functools
import importlib.util
import os
import sqlite3
import urllib.parse
import weakref
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import NoReturn

from sqlalchemy import Connection, Engine, create_engine, event, inspect, text
from sqlalchemy.engine import URL, make_url
from sqlalchemy.pool import QueuePool, StaticPool

from tem_continual.errors import NotFoundError, SchemaVersionError, StoreError
from tem_continual.store.schema import SCHEMA_VERSION
from tem_continual.store.urls import mask_secrets, secrets_in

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
    """A SQLAlchemy URL; a bare ``postgresql://`` gets the installed driver (psycopg2 first)."""
    try:
        parsed = make_url(url)
    except Exception as exc:  # sqlalchemy raises ArgumentError, or ValueError for bad ports
        hidden = secrets_in(url)
        raise StoreError(
            f"{mask_secrets(url, hidden)!r} is not a database URL "
            f"({mask_secrets(str(exc), hidden)})"
        ) from None
    if parsed.drivername == "postgresql":
        parsed = parsed.set(drivername=_postgres_driver(parsed))
    return parsed


def _postgres_driver(url: URL) -> str:
    for module, driver in (("psycopg2", "postgresql+psycopg2"), ("psycopg", "postgresql+psycopg")):
        if importlib.util.find_spec(module) is not None:
            return driver
    raise StoreError(
        f"store {display(url)}: no PostgreSQL driver is installed; install one with "
        "pip install 'tem-continual[postgres]' (psycopg2)"
    )


def display(url: URL) -> str:
    """The URL as messages show it: password and secret query parameters masked."""
    return mask_secrets(url.render_as_string(hide_password=True))


def make_engine(url: URL, *, readonly: bool = False) -> Engine:
    """An engine for ``url``; ``readonly`` SQLite files open with ``mode=ro`` and write nothing.

    A read-only engine on a SQLite file that does not exist raises NotFoundError (SQLite would
    otherwise create it).
    """
    try:
        if url.get_backend_name() == "sqlite":
            engine = _sqlite_engine(url, readonly=readonly)
        else:
            engine = create_engine(url, pool_pre_ping=True)
    except StoreError:
        raise
    except sqlite3.DatabaseError as exc:  # the read-only probe: not a database, damaged
        raise StoreError(f"store {display(url)}: database error: {exc}") from None
    except Exception as exc:  # unknown dialect, missing driver
        hidden = secrets_in(url.render_as_string(hide_password=False))
        raise StoreError(
            f"cannot use database {display(url)} ({mask_secrets(str(exc), hidden)})"
        ) from None
    _engines.add(engine)
    return engine


def _is_memory(url: URL) -> bool:
    return url.database in (None, "", ":memory:")


def _decode_text(raw: bytes) -> str:
    # A damaged database may hold bytes that are not UTF-8; reading them must not stop a
    # listing or the verifier (the row's digest then reports the damage).
    return raw.decode("utf-8", "surrogateescape")


def _readonly_connect(path: str) -> sqlite3.Connection:
    """A read-only connection to an existing database file.

    ``mode=ro`` first. Where that cannot open the WAL index: if this user may write the
    folder, a crashed writer left a WAL to recover, and one read-write open recovers it (as
    the owner's next open would); otherwise (a store owned by someone else, a read-only file
    system) the file is read as it is, with ``immutable=1``.
    """
    if not os.path.exists(path):
        raise NotFoundError(f"no store at {path} (no such database file)")
    uri = "file:" + urllib.parse.quote(os.path.abspath(path)) + "?mode=ro"
    kwargs: dict = {"timeout": BUSY_TIMEOUT_S, "check_same_thread": False, "uri": True}
    for attempt in range(2):
        conn = sqlite3.connect(uri, **kwargs)
        try:
            conn.execute("PRAGMA schema_version").fetchone()
            return conn
        except sqlite3.OperationalError as exc:
            conn.close()
            if "unable to open" not in str(exc) and "readonly" not in str(exc):
                raise
        folder = os.path.dirname(os.path.abspath(path))
        if attempt or not (os.access(folder, os.W_OK) and os.access(path, os.W_OK)):
            break
        recover = sqlite3.connect(path, timeout=BUSY_TIMEOUT_S)
        try:
            recover.execute("PRAGMA schema_version").fetchone()
        finally:
            recover.close()
    return sqlite3.connect(uri + "&immutable=1", **kwargs)


def _sqlite_engine(url: URL, *, readonly: bool = False) -> Engine:
    memory = _is_memory(url)
    readonly = readonly and not memory
    kwargs: dict = {"connect_args": {"timeout": BUSY_TIMEOUT_S, "check_same_thread": False}}
    if memory:
        kwargs["poolclass"] = StaticPool
    if readonly:
        path = str(url.database)
        _readonly_connect(path).close()  # NotFoundError now, not at the first query
        # "sqlite://" would make SQLAlchemy pick the in-memory pool (SingletonThreadPool),
        # which closes connections other threads still use once more than five read at once
        kwargs = {"creator": lambda: _readonly_connect(path), "poolclass": QueuePool}
        engine = create_engine("sqlite://", **kwargs)
    else:
        engine = create_engine(url, **kwargs)

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection, _record) -> None:
        dbapi_connection.isolation_level = None  # the store issues BEGIN itself (below)
        if readonly:
            dbapi_connection.text_factory = _decode_text
        cur = dbapi_connection.cursor()
        try:
            cur.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
            if not memory and not readonly:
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


def ensure_schema(
    engine: Engine,
    where: str,
    *,
    create: bool,
    upgrade: bool,
    writer: Callable[[], Engine] | None = None,
) -> int | None:
    """Check the database is at this code's schema; create an empty one, upgrade when asked.

    Returns None when the schema was already current, else the schema version found before
    (0 for an empty database). Raises SchemaVersionError for an older schema without
    ``upgrade`` (saying how to upgrade) or for a newer one, and StoreError for a database that
    holds other tables but no store. ``engine`` is read from; ``writer`` (default: ``engine``)
    gives the engine that creates or upgrades, asked for only when it must.
    """
    with read(engine) as conn:
        rev, has_tables = _state(conn)
    if rev == head_revision():
        return None
    if not create and not upgrade:
        _refuse(rev, has_tables, where)  # decided from a read: a read-only store works too
    if writer is not None:
        engine = writer()
    with write(engine) as conn:
        _lock_schema(conn)
        rev, has_tables = _state(conn)
        if rev == head_revision():
            return None
        if rev is None and not has_tables and create:
            _upgrade(conn)
            return 0
        if rev is not None and rev in known_revisions() and upgrade:
            _upgrade(conn)
            return int(rev)
        _refuse(rev, has_tables, where)


def _refuse(rev: str | None, has_tables: bool, where: str) -> NoReturn:
    """Raise what a store that is not at this schema (and may not be changed) gets."""
    if rev is None:
        if has_tables:
            raise StoreError(
                f"{where}: the database holds tables but no tem-continual store "
                "(no alembic_version table); use an empty database or another location"
            )
        raise NotFoundError(f"{where}: no store there yet (the database is empty)")
    if rev not in known_revisions():
        raise SchemaVersionError(
            f"{where}: the store has schema version {_version_of(rev)}, newer than this "
            f"tem-continual's {SCHEMA_VERSION}; upgrade the tem-continual package to use it"
        )
    raise SchemaVersionError(
        f"{where}: the store has schema version {_version_of(rev)}, this tem-continual "
        f"needs {SCHEMA_VERSION}; back it up, then run: {UPGRADE_HINT.format(where=where)} "
        "(or open it with HeadStore(..., upgrade=True))"
    )


def _upgrade(conn: Connection, target: str = "head") -> None:
    from alembic import command

    command.upgrade(_config(conn), target)


def migrate_to(conn: Connection, revision: str) -> None:
    """Run migrations up to ``revision`` on an open connection (tests build old stores so)."""
    _upgrade(conn, revision)
