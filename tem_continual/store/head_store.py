"""HeadStore: one frozen core, versioned heads per environment.

The vocabulary is peft's (the core is the frozen base, a head is the small adapter Θ_X loaded
onto it by name) and the versioning MLflow's registry's (integers per environment, next = max
+ 1, never reused, deletes are soft). ``HeadStore.load("target2")`` returns a ready-to-predict
TEM: the stored core, frozen, plus that environment's latest head, in eval mode.

Write order: the tensors go to a content-addressed safetensors file first (atomic, fsynced, see
``blobs.py``), the database row is committed after, so a committed version always has its file.
Nothing here unpickles anything: tensors are safetensors, configuration is JSON.
"""

from __future__ import annotations

import builtins
import datetime
import functools
import json
import math
import os
import sqlite3
import threading
from collections.abc import Callable, Iterator, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from sqlalchemy import Connection, false, func, insert, select, update
from sqlalchemy import exc as sa_exc

from tem_continual.errors import (
    CoreMismatchError,
    IntegrityError,
    NotFoundError,
    ProtocolError,
    StoreError,
    TemContinualError,
)
from tem_continual.names import check_name
from tem_continual.store import blobs, db, digests
from tem_continual.store.schema import SCHEMA_VERSION, core_keys, cores, environments, heads
from tem_continual.store.urls import mask_secrets, secrets_in
from tem_continual.typed import JsonObject, field, from_mapping

if TYPE_CHECKING:
    from tem_continual.models.tem import TEM, Core, Head, TEMArchitecture
    from tem_continual.protocol import Protocol

ENV_VAR = "TEM_CONTINUAL_STORE"
DEFAULT_LOCATION = "store"
DB_FILE = "store.db"
BLOB_DIR = "blobs"
_LIST_LIMIT = 20
#: Versions are 32-bit integers in the database (PostgreSQL's INTEGER).
MAX_VERSION = 2**31 - 1
#: ``clean`` removes orphan blobs and temporary files only when older than this (a writer
#: puts its file before committing its row, so a younger orphan may be about to be named).
CLEAN_MIN_AGE_S = 600.0

F = TypeVar("F", bound=Callable[..., Any])


# Values stored with a head -------------------------------------------------------------


@dataclass(frozen=True)
class Provenance:
    """Where a head came from: enough to re-create its environment and judge its data.

    ``env_spec`` is ``EnvSpec.to_dict()`` (``EnvSpec.from_dict`` re-creates the spec, and
    ``make_env`` the environment); ``dataset_hash`` the sha256 of the data it was fitted on;
    ``target_observations`` / ``target_transitions`` how much target data was used; ``method``
    the adaptation method (e.g. "paper" for Algorithm 1, "source" for the source head).
    ``extra`` holds anything else and is stored flattened next to these keys.

    ``save_head`` also takes a plain mapping: these keys are checked when present, any other
    key is stored as given (a run key, a step number) and can be searched with ``find_head``.
    """

    env_spec: JsonObject | None = None
    dataset_hash: str | None = None
    target_observations: int | None = field(None, min=0)
    target_transitions: int | None = field(None, min=0)
    method: str | None = None
    extra: JsonObject = field({})

    def to_dict(self) -> JsonObject:
        d = asdict(self)
        extra = d.pop("extra")
        return {**extra, **d}


_PROVENANCE_KEYS = (
    "env_spec",
    "dataset_hash",
    "target_observations",
    "target_transitions",
    "method",
)


@dataclass(frozen=True)
class CoreInfo:
    id: str
    architecture: JsonObject
    n_params: int
    blob_sha256: str
    blob_size: int
    file: str
    created_at: str
    tags: JsonObject
    keys: list[str]

    def to_dict(self) -> JsonObject:
        return asdict(self)


@dataclass(frozen=True)
class HeadInfo:
    """One stored head version, as ``show`` reports it."""

    env: str
    version: int
    core_id: str
    architecture: JsonObject
    created_at: str
    protocol_name: str | None
    protocol: JsonObject | None
    provenance: JsonObject
    parent: tuple[str, int] | None
    metrics: JsonObject
    deleted: bool
    deleted_at: str | None
    n_params: int
    blob_sha256: str
    blob_size: int
    file: str
    #: What is wrong with the row (unreadable JSON, a digest that does not match); show(...,
    #: strict=False) reports a damaged row so instead of raising.
    problems: tuple[str, ...] = ()

    def to_dict(self) -> JsonObject:
        d = asdict(self)
        d["problems"] = list(self.problems)
        d["parent"] = (
            None if self.parent is None else {"env": self.parent[0], "version": self.parent[1]}
        )
        return d

    def __getitem__(self, key: str) -> Any:
        """``info["provenance"]`` works as ``info.provenance`` (callers that treat it as JSON)."""
        if not isinstance(key, str) or key.startswith("_") or key not in self.__dataclass_fields__:
            raise KeyError(key)
        return getattr(self, key)


@dataclass(frozen=True)
class EnvironmentInfo:
    """One environment, as ``list`` reports it: live versions, their cores, latest metrics."""

    name: str
    versions: list[int]
    deleted_versions: list[int]
    latest: int | None
    core_ids: list[str]
    head_bytes: int | None
    head_params: int | None
    latest_metrics: JsonObject
    created_at: str
    #: Damaged rows of this environment, one line each (the rest of the listing is still true).
    problems: tuple[str, ...] = ()

    def to_dict(self) -> JsonObject:
        d = asdict(self)
        d["problems"] = list(self.problems)
        return d


@dataclass(frozen=True)
class Problem:
    """One thing ``verify`` found wrong; ``str()`` is the line the CLI prints.

    ``table`` is set for a problem of a catalogue row (``file`` is then the database), unset
    for a problem of a blob file; ``key`` names a core key or the database check concerned.
    """

    file: str
    reason: str
    env: str | None = None
    version: int | None = None
    core_id: str | None = None
    table: str | None = None
    key: str | None = None

    def __str__(self) -> str:
        if self.env is not None:
            who = f"environment {self.env!r}" + (
                f" version {self.version}" if self.version is not None else ""
            )
        elif self.key is not None and self.table == "core_keys":
            who = f"core key {self.key!r} of core {self.core_id}"
        elif self.core_id is not None:
            who = f"core {self.core_id}"
        else:
            who = "store"
        where = f"table {self.table} in {self.file}" if self.table else f"file {self.file}"
        return f"{who}: {where}: {self.reason}"

    def to_dict(self) -> JsonObject:
        return {**asdict(self), "message": str(self)}


# Helpers ------------------------------------------------------------------------------


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="microseconds")


def _dumps(value: Any, what: str) -> str:
    try:
        return json.dumps(value, sort_keys=True, allow_nan=False, separators=(",", ":"))
    except (TypeError, ValueError, RecursionError) as exc:
        raise StoreError(f"{what}: cannot be stored as JSON ({exc})") from None


def _loads(text: str | None) -> Any:
    return None if text is None else json.loads(text)


def _json_problem(value: Any, column: str, *, nullable: bool = False) -> str | None:
    """What is wrong with a JSON-object column's text, or None (the one JSON column check)."""
    if value is None and nullable:
        return None
    if not isinstance(value, str):
        return f"column {column} is {type(value).__name__}, not JSON text"
    try:
        parsed = json.loads(value)
    except (ValueError, RecursionError) as exc:
        return f"column {column} is not valid JSON ({_short(str(exc))})"
    if not isinstance(parsed, dict):
        return f"column {column} is not a JSON object"
    return None


def _json_or(value: Any, default: Any) -> Any:
    """A JSON column's value, or ``default`` when it is damaged (the problem is reported)."""
    try:
        parsed = json.loads(value)
    except (TypeError, ValueError, RecursionError):
        return default
    return parsed if isinstance(parsed, dict) else default


def _short(text: str, limit: int = 120) -> str:
    """One line of at most ``limit`` characters (damaged schema text can hold newlines)."""
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _listing(items: builtins.list[str], limit: int = _LIST_LIMIT) -> str:
    if not items:
        return "none"
    shown = ", ".join(items[:limit])
    return shown if len(items) <= limit else f"{shown} (and {len(items) - limit} more)"


def _check_version(version: object, what: str = "version") -> int:
    if isinstance(version, bool) or not isinstance(version, int) or not 1 <= version <= MAX_VERSION:
        shown: Any = version
        if isinstance(version, int) and abs(version) > 10**20:
            shown = f"an integer of {version.bit_length()} bits"
        elif not isinstance(version, int):
            shown = _short(repr(version), 60)
        raise StoreError(f"{what}: expected an integer from 1 to {MAX_VERSION}, got {shown}")
    return version


def _guarded(method: F) -> F:
    """Report database and file-system failures as StoreError naming the store."""

    @functools.wraps(method)
    def wrapper(self: HeadStore, *args: Any, **kwargs: Any) -> Any:
        try:
            return method(self, *args, **kwargs)
        except TemContinualError:
            raise
        except sa_exc.SQLAlchemyError as exc:
            detail = _short(
                mask_secrets(str(getattr(exc, "orig", None) or exc), self._secrets), 300
            )
            if "readonly database" in detail or "read-only" in detail:
                detail += " (the store is read-only for this user; reading works, writing not)"
            raise StoreError(f"store {self.location}: database error: {detail}") from exc
        except OSError as exc:
            raise StoreError(
                f"store {self.location}: {mask_secrets(str(exc), self._secrets)}"
            ) from exc
        except (UnicodeError, sqlite3.Error) as exc:  # damaged text or pages met below SQLAlchemy
            detail = _short(mask_secrets(str(exc), self._secrets))
            raise StoreError(f"store {self.location}: database error: {detail}") from exc

    return wrapper  # type: ignore[return-value]


_TORCH_DTYPES: dict[str, str] = {}


def _safetensors_dtype(tensor: Any) -> str:
    if not _TORCH_DTYPES:
        import torch

        _TORCH_DTYPES.update(
            {
                str(torch.float32): "F32",
                str(torch.float16): "F16",
                str(torch.bfloat16): "BF16",
                str(torch.float64): "F64",
                str(torch.int64): "I64",
                str(torch.int32): "I32",
                str(torch.int16): "I16",
                str(torch.int8): "I8",
                str(torch.uint8): "U8",
                str(torch.bool): "BOOL",
            }
        )
    return _TORCH_DTYPES.get(str(tensor.dtype), str(tensor.dtype))


@functools.lru_cache(maxsize=64)
def _architecture(arch_json: str) -> TEMArchitecture:
    from tem_continual.models.tem import TEMArchitecture

    return TEMArchitecture.from_dict(json.loads(arch_json), source="stored architecture")


def _arch_json(arch: TEMArchitecture) -> str:
    return json.dumps(arch.to_dict(), sort_keys=True, separators=(",", ":"))


@functools.lru_cache(maxsize=64)
def _expected(part: str, arch_json: str) -> dict[str, tuple[str, tuple[int, ...]]]:
    """name -> (safetensors dtype, shape) of a head's or a core's tensors for an architecture."""
    import torch

    from tem_continual.models.tem import Core, Head

    with torch.device("meta"):
        module = (Head if part == "head" else Core)(_architecture(arch_json))
    return {k: (_safetensors_dtype(v), tuple(v.shape)) for k, v in module.state_dict().items()}


def _fit(expected: Mapping[str, tuple[str, tuple[int, ...]]], header: Mapping[str, Any]) -> str:
    """'' when the file's tensors are exactly the expected ones, else what differs."""
    missing = sorted(set(expected) - set(header))
    extra = sorted(set(header) - set(expected))
    if missing:
        return f"missing tensors {_listing(missing, 5)}"
    if extra:
        return f"unexpected tensors {_listing(extra, 5)}"
    for name, (dtype, shape) in expected.items():
        got = (header[name]["dtype"], tuple(header[name]["shape"]))
        if got != (dtype, shape):
            return f"tensor {name} is {got[0]} {list(got[1])}, expected {dtype} {list(shape)}"
    return ""


def _header_of_tensors(tensors: Mapping[str, Any]) -> dict[str, JsonObject]:
    return {k: {"dtype": _safetensors_dtype(v), "shape": list(v.shape)} for k, v in tensors.items()}


def _build(part: str, arch_json: str, tensors: Mapping[str, Any]) -> Any:
    """A Head or Core holding exactly ``tensors`` (checked against the architecture first).

    A core is built on the meta device and takes the loaded tensors as its parameters (no
    random initialisation of millions of weights); a head is small, and building it on the CPU
    and copying the tensors in is faster than going through the meta device. Neither touches
    the caller's random number generator state.
    """
    import torch

    from tem_continual.models.tem import Core, Head

    arch = _architecture(arch_json)
    if part == "head":
        with torch.random.fork_rng(devices=[]):
            module = Head(arch)
        module.load_state_dict(dict(tensors), strict=True)
        return module
    with torch.device("meta"):
        module = Core(arch)
    module.load_state_dict(dict(tensors), strict=True, assign=True)
    return module


def _n_params(header: Mapping[str, Any]) -> int:
    return sum(math.prod(e["shape"]) for e in header.values())


def _insert_ignore(conn: Connection, table: Any, values: Mapping[str, object]) -> None:
    """INSERT a row unless its primary key exists (race-free: ON CONFLICT DO NOTHING)."""
    dialect = conn.dialect.name
    if dialect in ("sqlite", "postgresql"):
        if dialect == "sqlite":
            from sqlalchemy.dialects.sqlite import insert as dialect_insert
        else:
            from sqlalchemy.dialects.postgresql import insert as dialect_insert
        conn.execute(dialect_insert(table).values(**values).on_conflict_do_nothing())
        return
    key = [c for c in table.primary_key.columns]
    exists = conn.execute(select(*key).where(*[c == values[c.name] for c in key])).first()
    if exists is None:
        conn.execute(insert(table).values(**values))


class _DefaultOrInstance:
    """A method that, looked up on the class, runs on the default store.

    ``HeadStore.load("target2")`` opens the default store (``$TEM_CONTINUAL_STORE``, else
    ``./store``) and loads from it; ``store.load("target2")`` loads from ``store``.
    """

    def __init__(self, func: Callable[..., Any]) -> None:
        self.func = func
        functools.update_wrapper(self, func)  # type: ignore[arg-type]

    def __get__(self, obj: Any, owner: type | None = None) -> Callable[..., Any]:
        if obj is not None:
            return self.func.__get__(obj, owner)
        assert owner is not None
        func = self.func

        @functools.wraps(func)
        def on_default_store(*args: Any, **kwargs: Any) -> Any:
            return func(owner.default(), *args, **kwargs)  # type: ignore[attr-defined]

        return on_default_store


# The store ----------------------------------------------------------------------------


class HeadStore:
    """Cores and versioned heads in a database (SQLite or any SQLAlchemy URL) plus blob files.

    ``location``: a directory (``store.db`` and ``blobs/`` inside it) or a SQLAlchemy URL, then
    with ``blob_dir``. Default: ``$TEM_CONTINUAL_STORE``, else ``./store``. A location that
    holds no store yet raises NotFoundError and nothing is created, unless ``create=True`` (what
    writers such as ``tem-continual run`` ask for); ``upgrade=True`` migrates an older schema on
    open (otherwise an older store raises SchemaVersionError that says how to upgrade it).

    Reading never writes: the catalogue is read through a read-only connection, so a store
    owned by another user (or on a read-only file system) reads as its owner's does; the
    read-write connection is opened on the first write.

    A store instance caches each core it has loaded: after the first ``load`` only the head's
    blob is read, and models loaded from one store share one frozen core module.
    """

    _defaults: dict[str, HeadStore] = {}  # noqa: RUF012
    _secrets: builtins.list[str] = []  # noqa: RUF012 (set per store before anything can fail)
    _defaults_lock = threading.Lock()

    def __init__(
        self,
        location: str | os.PathLike[str] | None = None,
        blob_dir: str | os.PathLike[str] | None = None,
        *,
        create: bool = False,
        upgrade: bool = False,
    ) -> None:
        loc = self._resolve(location)
        self._secrets = secrets_in(loc)
        if "://" in loc:
            url = db.parse_url(loc)
            if blob_dir is None:
                raise StoreError(
                    f"store {db.display(url)}: a database URL needs "
                    "blob_dir, the directory (shared by every machine) holding the tensor files"
                )
            self.location = db.display(url)
            self.directory: Path | None = None
        else:
            self.directory = Path(loc)
            self.location = str(self.directory)
            path = self.directory / DB_FILE
            try:
                if self.directory.exists() and not self.directory.is_dir():
                    raise StoreError(f"store {loc}: not a directory")
                if not path.exists():
                    if not create:
                        raise NotFoundError(
                            f"no store at {loc} (no {DB_FILE} there); save a core and heads "
                            f"into it first, or choose another location (--store or ${ENV_VAR})"
                        )
                    self.directory.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise StoreError(f"store {loc}: cannot use it ({exc})") from None
            url = db.sqlite_url(path)
        self.blobs = blobs.BlobDir(
            Path(blob_dir) if blob_dir is not None else self.directory / BLOB_DIR  # type: ignore[operator]
        )
        self._url = url
        self._db_name = str(path) if self.directory is not None else self.location
        self._cores: dict[str, Core] = {}
        self._lock = threading.Lock()
        self._read_write: Any = None
        self._engine: Any = None
        try:
            if create:
                self._create_database_file()
            self._engine = self._open_reader()
            #: None if the schema was current on open, else the schema version found (0: new)
            self.upgraded_from = self._ensure_schema(create=create, upgrade=upgrade)
        except BaseException:
            self.close()
            raise

    @_guarded
    def _open_reader(self) -> Any:
        sqlite = self._url.get_backend_name() == "sqlite"
        if not sqlite:
            return self._writer()  # one engine; PostgreSQL permissions decide
        try:
            return db.make_engine(self._url, readonly=True)
        except NotFoundError:
            raise NotFoundError(
                f"no store at {self.location} (no database there); save a core and heads into "
                f"it first, or choose another location (--store or ${ENV_VAR})"
            ) from None

    @_guarded
    def _create_database_file(self) -> None:
        """SQLite creates a missing database file on the read-write connection (writers only)."""
        if self._url.get_backend_name() != "sqlite" or db._is_memory(self._url):
            return
        if not Path(str(self._url.database)).exists():
            with self._writer().connect():
                pass

    def _writer(self) -> Any:
        """The read-write engine, opened on first use (reading stores never open one)."""
        if self._read_write is None:
            if self._url.get_backend_name() == "sqlite" and db._is_memory(self._url):
                self._read_write = self._engine or db.make_engine(self._url)
            else:
                self._read_write = db.make_engine(self._url)
        return self._read_write

    @_guarded
    def _ensure_schema(self, *, create: bool, upgrade: bool) -> int | None:
        return db.ensure_schema(
            self._engine, self.location, create=create, upgrade=upgrade, writer=self._writer
        )

    @staticmethod
    def location_given(location: str | os.PathLike[str] | None = None) -> str:
        """The location, as text, a store opened with ``location`` uses (``None``:
        ``$TEM_CONTINUAL_STORE``, else ``./store``): what another process (a Ray worker) needs
        to open the same store. A URL keeps its password; it is for connecting, not printing."""
        return HeadStore._resolve(location)

    @staticmethod
    def _resolve(location: str | os.PathLike[str] | None) -> str:
        if location is None:
            location = os.environ.get(ENV_VAR) or DEFAULT_LOCATION
        try:
            text = os.fspath(location)
        except TypeError:
            raise StoreError(
                f"store location: expected a directory or a database URL, got {location!r}"
            ) from None
        if isinstance(text, bytes) or not text or "\x00" in text:
            raise StoreError(f"store location: {location!r} is not a usable path or URL")
        return text

    @classmethod
    def default(cls) -> HeadStore:
        """The store at ``$TEM_CONTINUAL_STORE`` (else ``./store``), opened once per process.

        Reopened when the location changes or its database file is replaced.
        """
        loc = cls._resolve(None)
        key = loc
        if "://" not in loc:
            try:
                st = (Path(loc) / DB_FILE).stat()
                key = f"{Path(loc).resolve()}\0{st.st_dev}:{st.st_ino}"
            except OSError:
                key = f"{loc}\0missing"
        with cls._defaults_lock:
            store = cls._defaults.get(key)
            if store is None:
                store = cls(loc)
                for old in [k for k in cls._defaults if k.split("\0")[0] == key.split("\0")[0]]:
                    cls._defaults.pop(old).close()  # the database file was replaced
                cls._defaults[key] = store
            return store

    def close(self) -> None:
        for engine in {id(e): e for e in (self._engine, self._read_write) if e}.values():
            engine.dispose()

    def __enter__(self) -> HeadStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"HeadStore({self.location!r}, blob_dir={str(self.blobs.root)!r})"

    @property
    def schema_version(self) -> int:
        return SCHEMA_VERSION

    # Cores ----------------------------------------------------------------------------

    @_guarded
    def save_core(
        self,
        model_or_core: TEM | Core,
        architecture: TEMArchitecture | Mapping[str, Any] | None = None,
        *,
        key: str | None = None,
        tags: Mapping[str, Any] | None = None,
    ) -> str:
        """Store a core once (content-addressed); return its id, the sha256 of its tensors.

        ``architecture`` defaults to a TEM's own. ``key`` records what the core was trained
        from (e.g. a protocol settings hash plus the dataset hash) for :meth:`find_core`;
        ``tags`` are free-form JSON, merged into the core's tags when it is already stored.
        """
        from tem_continual.models.tem import TEM, Core, TEMArchitecture

        if isinstance(model_or_core, TEM):
            core = model_or_core.core
            arch = architecture if architecture is not None else model_or_core.arch
        elif isinstance(model_or_core, Core):
            core = model_or_core
            if architecture is None:
                raise StoreError("save_core: a Core needs its architecture (TEMArchitecture)")
            arch = architecture
        else:
            raise StoreError(
                f"save_core: expected a TEM or a Core, got {type(model_or_core).__name__}"
            )
        if not isinstance(arch, TEMArchitecture):
            if not isinstance(arch, Mapping):
                raise StoreError(f"save_core: architecture: expected a mapping, got {arch!r}")
            arch = TEMArchitecture.from_dict(dict(arch), source="save_core architecture")
        if key is not None and (not isinstance(key, str) or not 0 < len(key) <= 255):
            raise StoreError(f"save_core: key: expected a string of 1-255 characters, got {key!r}")
        if tags is not None and not isinstance(tags, Mapping):
            raise StoreError(f"save_core: tags: expected a mapping, got {tags!r}")
        _dumps(dict(tags or {}), "save_core: tags")
        arch_json = _arch_json(arch)
        tensors = core.state_dict()
        problem = _fit(_expected("core", arch_json), _header_of_tensors(tensors))
        if problem:
            raise CoreMismatchError(
                f"save_core: the core does not match its architecture: {problem}"
            )
        data = blobs.encode(tensors, {})
        core_id = blobs.tensor_digest(data, arch_json)
        data = blobs.encode(
            tensors,
            {
                "format": "tem-continual/core",
                "architecture": json.loads(arch_json),
                "core_id": core_id,
            },
        )
        sha, size = self.blobs.put(data)
        header, _, _ = blobs.parse_header(data)
        now = _now()
        with db.write(self._writer()) as conn:
            new_row = {
                "id": core_id,
                "architecture": arch_json,
                "blob_sha256": sha,
                "blob_size": size,
                "n_params": _n_params(header),
                "created_at": now,
                "tags": "{}",
            }
            new_row["row_digest"] = digests.digest("cores", new_row)
            _insert_ignore(conn, cores, new_row)
            row = conn.execute(select(cores).where(cores.c.id == core_id).with_for_update()).one()
            problems = _row_problems("cores", row)
            if problems:
                raise IntegrityError(
                    f"save_core: core {core_id}: its row in {self._db_name} is damaged "
                    f"({problems[0]}); run tem-continual verify"
                )
            merged = {**_json_or(row.tags, {}), **(tags or {})}
            values = {
                **row._mapping,
                "tags": _dumps(merged, "tags"),
                "blob_sha256": sha,
                "blob_size": size,
            }
            values["row_digest"] = digests.digest("cores", values)
            conn.execute(update(cores).where(cores.c.id == core_id).values(**values))
            if key is not None:
                kv = {"key": key, "core_id": core_id, "created_at": now}
                kv["row_digest"] = digests.digest("core_keys", kv)
                _insert_ignore(conn, core_keys, kv)
        return core_id

    @_guarded
    def find_core(
        self,
        key: str | None = None,
        *,
        tags: Mapping[str, Any] | None = None,
        architecture: TEMArchitecture | None = None,
    ) -> str | None:
        """The newest core recorded under ``key`` (and carrying ``tags``, of ``architecture``).

        Returns None when none matches: the caller then trains a core and saves it.
        """
        with db.read(self._engine) as conn:
            q = select(cores.c.id, cores.c.tags, cores.c.architecture, cores.c.created_at)
            if key is not None:
                q = q.join(core_keys, core_keys.c.core_id == cores.c.id).where(
                    core_keys.c.key == key
                )
                q = q.order_by(core_keys.c.created_at.desc(), cores.c.created_at.desc())
            else:
                q = q.order_by(cores.c.created_at.desc())
            want_arch = _arch_json(architecture) if architecture is not None else None
            for row in conn.execute(q):
                if want_arch is not None and row.architecture != want_arch:
                    continue
                have = _json_or(row.tags, {})
                if tags and any(have.get(k, object()) != v for k, v in tags.items()):
                    continue
                return row.id
        return None

    @_guarded
    def list_cores(self) -> builtins.list[CoreInfo]:
        with db.read(self._engine) as conn:
            keys: dict[str, builtins.list[str]] = {}
            for k in conn.execute(select(core_keys).order_by(core_keys.c.created_at)):
                keys.setdefault(k.core_id, []).append(k.key)
            rows = conn.execute(select(cores).order_by(cores.c.created_at)).all()
        for r in rows:
            problems = _row_problems("cores", r)
            if problems:
                raise IntegrityError(
                    f"core {r.id}: table cores in {self._db_name}: {problems[0]}; "
                    "run tem-continual verify"
                )
        return [
            CoreInfo(
                id=r.id,
                architecture=json.loads(r.architecture),
                n_params=r.n_params,
                blob_sha256=r.blob_sha256,
                blob_size=r.blob_size,
                file=str(self.blobs.path(r.blob_sha256)),
                created_at=r.created_at,
                tags=json.loads(r.tags),
                keys=keys.get(r.id, []),
            )
            for r in rows
        ]

    @_guarded
    def load_core(self, core_id: str) -> Core:
        """The stored core, frozen (requires_grad False) and in eval mode; cached per store."""
        with db.read(self._engine) as conn:
            return self._core(conn, core_id, needed_by=None)

    def _core(self, conn: Connection, core_id: str, needed_by: str | None) -> Core:
        core = self._cores.get(core_id)
        if core is not None:
            return core
        row = conn.execute(select(cores).where(cores.c.id == core_id)).first()
        if row is None:
            known = [r.id for r in conn.execute(select(cores.c.id).order_by(cores.c.id))]
            raise NotFoundError(
                f"store {self.location}: no core {core_id!r}"
                + (f" (needed by {needed_by})" if needed_by else "")
                + f"; cores: {_listing(known)}"
            )
        what = f"core {core_id}" + (f" (needed by {needed_by})" if needed_by else "")
        problems = _row_problems("cores", row)
        if problems:
            raise IntegrityError(f"{what}: table cores in {self._db_name}: {problems[0]}")
        data, finding = self._core_blob(row)
        if finding is not None:
            raise IntegrityError(f"{what}: file {self._file(row.blob_sha256)}: {finding.reason}")
        core = _build("core", row.architecture, blobs.decode(data))
        core.eval()
        core.requires_grad_(False)
        with self._lock:
            return self._cores.setdefault(core_id, core)

    # Heads ----------------------------------------------------------------------------

    @_guarded
    def save_head(
        self,
        env: str,
        model_or_head: TEM | Head,
        core_id: str | None = None,
        *,
        protocol: Protocol | Mapping[str, Any] | None = None,
        provenance: Provenance | Mapping[str, Any] | None = None,
        metrics: Mapping[str, Any] | None = None,
        parent: int | tuple[str, int] | None = None,
    ) -> int:
        """Store a head for ``env`` as its next version (max + 1, never reused); return it.

        ``core_id`` is the stored core it runs on (for a TEM, the id of its own core, which must
        be stored already). ``parent`` is the version it was adapted from: an int (same
        environment) or ``(env, version)``. Refuses a head whose shapes do not fit the core, or
        a TEM whose core is not ``core_id``, naming both ids.
        """
        from tem_continual.models.tem import TEM, Head

        check_name(env)
        if isinstance(model_or_head, TEM):
            head, model = model_or_head.head, model_or_head
        elif isinstance(model_or_head, Head):
            head, model = model_or_head, None
        else:
            raise StoreError(
                f"save_head: expected a TEM or a Head, got {type(model_or_head).__name__}"
            )
        if core_id is None and model is None:
            raise StoreError(f"save_head {env!r}: a Head needs the core_id of the core it runs on")
        protocol_name, protocol_json = self._protocol(protocol)
        prov_json = _dumps(self._provenance(provenance), "provenance")
        if metrics is not None and not isinstance(metrics, Mapping):
            raise StoreError(f"metrics: expected a mapping, got {metrics!r}")
        metrics_json = _dumps(dict(metrics or {}), "metrics")
        parent_key = self._parent(env, parent)

        with db.read(self._engine) as conn:
            own_id = None
            if model is not None:
                own_json = _arch_json(model.arch)
                own = blobs.encode(model.core.state_dict(), {})
                own_id = blobs.tensor_digest(own, own_json)
                core_id = core_id or own_id
            row = conn.execute(select(cores).where(cores.c.id == core_id)).first()
            if row is None:
                known = [r.id for r in conn.execute(select(cores.c.id).order_by(cores.c.id))]
                raise NotFoundError(
                    f"save_head {env!r}: no core {core_id!r} in store {self.location} "
                    f"(save_core it first); cores: {_listing(known)}"
                )
        arch_json = row.architecture
        if own_id is not None and own_id != core_id:
            raise CoreMismatchError(
                f"save_head {env!r}: the model's core is {own_id}, not core {core_id}; "
                "save the model's core with save_core, or pass its id"
            )
        tensors = head.state_dict()
        problem = _fit(_expected("head", arch_json), _header_of_tensors(tensors))
        if problem:
            head_id = blobs.tensor_digest(blobs.encode(tensors, {}), arch_json)
            raise CoreMismatchError(
                f"save_head {env!r}: head {head_id} does not fit core {core_id}: {problem}"
            )
        n_params = _n_params(_header_of_tensors(tensors))
        with db.write(self._writer()) as conn:
            now = _now()
            env_row = {"name": env, "next_version": 1, "created_at": now}
            env_row["row_digest"] = digests.digest("environments", env_row)
            _insert_ignore(conn, environments, env_row)
            if parent_key is not None:
                self._head_row(conn, *parent_key, include_deleted=True, what="parent")
            counter = conn.execute(
                select(environments).where(environments.c.name == env).with_for_update()
            ).one()
            problems = _row_problems("environments", counter)
            if problems:  # a damaged counter must not hand out a version (and be re-signed)
                raise IntegrityError(
                    f"save_head {env!r}: table environments in {self._db_name}: {problems[0]}; "
                    "run: tem-continual verify"
                )
            highest = conn.execute(
                select(func.max(heads.c.version)).where(heads.c.env == env)
            ).scalar()
            version = max(counter.next_version, (highest or 0) + 1)
            if version > MAX_VERSION:
                raise StoreError(f"save_head {env!r}: no version numbers left ({MAX_VERSION})")
            env_values = {**counter._mapping, "next_version": version + 1}
            env_values["row_digest"] = digests.digest("environments", env_values)
            conn.execute(
                update(environments).where(environments.c.name == env).values(**env_values)
            )
            values: dict[str, object] = {
                "env": env,
                "version": version,
                "core_id": core_id,
                "architecture": arch_json,
                "created_at": now,
                "protocol_name": protocol_name,
                "protocol": protocol_json,
                "provenance": prov_json,
                "parent_env": parent_key[0] if parent_key else None,
                "parent_version": parent_key[1] if parent_key else None,
                "n_params": n_params,
            }
            values["row_digest"] = digests.digest("heads", values)
            values.update(metrics=metrics_json, deleted=False, deleted_at=None)
            values["state_digest"] = digests.state_digest(values)
            # The file names its row (env, version, row digest), so it is written here, once
            # the version is allocated, and before the row is committed: a crash in between
            # leaves an orphan file that nothing refers to.
            arch = json.loads(arch_json)
            info = blobs.head_info(core_id, arch, env, version, values["row_digest"])
            sha, size = self.blobs.put(blobs.encode(tensors, info))
            conn.execute(insert(heads).values(**values, blob_sha256=sha, blob_size=size))
        return version

    @staticmethod
    def _protocol(protocol: Any) -> tuple[str | None, str | None]:
        from tem_continual.protocol import Protocol

        if protocol is None:
            return None, None
        if isinstance(protocol, Protocol):
            return protocol.name, _dumps(protocol.to_dict(), "protocol")
        if isinstance(protocol, Mapping):
            name = protocol.get("name")
            if name is not None and not isinstance(name, str):
                raise StoreError(f"protocol: name: expected a string, got {name!r}")
            return name, _dumps(dict(protocol), "protocol")
        raise StoreError(f"protocol: expected a Protocol or a mapping, got {protocol!r}")

    @staticmethod
    def _provenance(provenance: Any) -> JsonObject:
        """Provenance as stored: known keys checked (an env spec must re-create), others kept."""
        from tem_continual.protocol import EnvSpec

        if provenance is None:
            return {}
        if isinstance(provenance, Provenance):
            raw = provenance.to_dict()
        elif isinstance(provenance, Mapping):
            raw = dict(provenance)
        else:
            raise StoreError(f"provenance: expected a Provenance or a mapping, got {provenance!r}")
        bad = [k for k in raw if not isinstance(k, str)]
        if bad:
            raise StoreError(f"provenance: keys must be strings, got {bad[0]!r}")
        if isinstance(raw.get("env_spec"), EnvSpec):
            raw["env_spec"] = raw["env_spec"].to_dict()
        known = {k: raw[k] for k in _PROVENANCE_KEYS if raw.get(k) is not None}
        try:
            checked = from_mapping(Provenance, known, source="provenance")
            if checked.env_spec is not None:
                spec = EnvSpec.from_dict(checked.env_spec, source="provenance: env_spec")
                raw["env_spec"] = spec.to_dict()
        except ProtocolError as exc:
            raise StoreError(str(exc)) from None
        return raw

    @staticmethod
    def _parent(env: str, parent: Any) -> tuple[str, int] | None:
        if parent is None:
            return None
        if isinstance(parent, tuple) and len(parent) == 2:
            return check_name(parent[0], "parent environment"), _check_version(
                parent[1], "parent version"
            )
        if isinstance(parent, int) and not isinstance(parent, bool):
            return env, _check_version(parent, "parent version")
        raise StoreError(f"parent: expected a version or (env, version), got {parent!r}")

    def _head_row(
        self,
        conn: Connection,
        env: str,
        version: int | None,
        *,
        include_deleted: bool = False,
        what: str = "",
        for_update: bool = False,
    ) -> Any:
        """One head row; ``for_update`` locks it until the transaction ends (PostgreSQL's
        default isolation lets another writer change a row read without it; SQLite's
        BEGIN IMMEDIATE already serialises writers)."""
        if version is None:
            stmt = (
                select(heads)
                .where(heads.c.env == env, heads.c.deleted == false())
                .order_by(heads.c.version.desc())
                .limit(1)
            )
        else:
            stmt = select(heads).where(heads.c.env == env, heads.c.version == version)
        row = conn.execute(stmt.with_for_update() if for_update else stmt).first()
        if version is not None and row is not None and row.deleted and not include_deleted:
            row = None
        if row is None:
            raise self._not_found(conn, env, version, what)
        return row

    def _not_found(
        self, conn: Connection, env: str, version: int | None, what: str
    ) -> NotFoundError:
        prefix = f"{what}: " if what else ""
        rows = conn.execute(
            select(heads.c.version, heads.c.deleted)
            .where(heads.c.env == env)
            .order_by(heads.c.version)
        ).all()
        live = [str(r.version) for r in rows if not r.deleted]
        gone = [str(r.version) for r in rows if r.deleted]
        if rows:
            deleted_note = f"; deleted: {_listing(gone)}" if gone else ""
            if version is None:
                return NotFoundError(
                    f"{prefix}environment {env!r} has no live version in store {self.location} "
                    f"(every version is deleted: {_listing(gone)})"
                )
            state = " was deleted" if str(version) in gone else " does not exist"
            return NotFoundError(
                f"{prefix}environment {env!r} version {version}{state} in store "
                f"{self.location}; versions: {_listing(live)}{deleted_note}"
            )
        names = [
            r.env
            for r in conn.execute(
                select(heads.c.env)
                .where(heads.c.deleted == false())
                .group_by(heads.c.env)
                .order_by(heads.c.env)
            )
        ]
        return NotFoundError(
            f"{prefix}no environment {env!r} in store {self.location}; "
            f"environments: {_listing(names)}"
        )

    # The checks (one copy each: loading raises what verify reports) -----------------

    def _file(self, sha: Any) -> str:
        return str(self.blobs.path(sha)) if blobs.is_sha256(sha) else "(no file: bad sha256)"

    def _core_blob(self, row: Any) -> tuple[bytes, _Finding | None]:
        """A core's file bytes, or what is wrong: present, intact, hashes to its id, fits."""
        data, reason = self.blobs.fetch(row.blob_sha256, row.blob_size)
        if reason:
            return b"", _Finding(reason)
        try:
            header, _, _ = blobs.parse_header(data)
            digest = blobs.tensor_digest(data, row.architecture)
        except blobs.BadFile as exc:
            return b"", _Finding(f"not a safetensors file ({exc})")
        if digest != row.id:
            return b"", _Finding(f"its tensors hash to {digest}, not to the core's id")
        try:
            problem = _fit(_expected("core", row.architecture), header)
        except (TemContinualError, ValueError, TypeError) as exc:
            return b"", _Finding(f"architecture unreadable ({_short(str(exc))})")
        if problem:
            return b"", _Finding(f"does not match the core's architecture: {problem}")
        return data, None

    def _head_blob(self, row: Any) -> tuple[bytes, _Finding | None]:
        """A head's file bytes, or what is wrong: present, intact, names its row, fits its core."""
        data, reason = self.blobs.fetch(row.blob_sha256, row.blob_size)
        if reason:
            return b"", _Finding(reason)
        try:
            header, meta, _ = blobs.parse_header(data)
        except blobs.BadFile as exc:
            return b"", _Finding(f"not a safetensors file ({exc})")
        info = blobs.file_info(meta)
        recorded = info.get("core_id")
        if recorded != row.core_id:
            return b"", _Finding(
                f"file records core {recorded}, but the version's core is {row.core_id}",
                mismatch=True,
            )
        try:
            problem = _fit(_expected("head", row.architecture), header)
        except (TemContinualError, ValueError, TypeError) as exc:
            return b"", _Finding(f"architecture unreadable ({_short(str(exc))})")
        if problem:
            return b"", _Finding(
                f"head {row.blob_sha256} does not fit core {row.core_id}: {problem}",
                mismatch=True,
            )
        owner = blobs.owner_problem(info, row.env, row.version, row.row_digest)
        if owner:
            return b"", _Finding(owner)
        return data, None

    def _load_head(self, row: Any) -> Head:
        who = f"environment {row.env!r} version {row.version}"
        problems = _row_problems("heads", row)
        if problems:
            raise IntegrityError(
                f"{who}: table heads in {self._db_name}: {problems[0]}; refusing to load it "
                "(run tem-continual verify)"
            )
        data, finding = self._head_blob(row)
        if finding is not None:
            error = CoreMismatchError if finding.mismatch else IntegrityError
            raise error(f"{who}: file {self._file(row.blob_sha256)}: {finding.reason}")
        return _build("head", row.architecture, blobs.decode(data))

    def _load(self, env: str, version: int | None = None, *, core_id: str | None = None) -> TEM:
        """A ready-to-predict TEM for ``env``: the stored core (frozen) plus its head, eval mode.

        ``version`` defaults to the latest live version. ``core_id``, when given, must be the
        head's core (refused with both ids otherwise). Unknown names or versions raise
        NotFoundError listing what exists; damaged files or rows raise IntegrityError, and a
        head file that does not name this environment and version is refused.
        """
        from tem_continual.models.tem import TEM

        check_name(env)
        if version is not None:
            _check_version(version)
        with db.read(self._engine) as conn:
            row = self._head_row(conn, env, version)
            if core_id is not None and core_id != row.core_id:
                raise CoreMismatchError(
                    f"environment {env!r} version {row.version} runs on core {row.core_id}, "
                    f"not on core {core_id}"
                )
            head = self._load_head(row)
            core = self._core(conn, row.core_id, needed_by=f"{env!r} version {row.version}")
        arch = _architecture(row.architecture)
        model = TEM(arch, head=head, core=core)
        model.eval()
        return model

    load = _DefaultOrInstance(_guarded(_load))

    @_guarded
    def find_head(self, env: str, *, core_id: str | None = None, **provenance: Any) -> int | None:
        """The newest live version of ``env`` whose provenance has all the given values.

        ``store.find_head("target2", run_key=k, step=2)`` finds the head a run already stored
        (None when there is none); ``core_id`` restricts to heads on that core. A damaged row
        matches nothing (``verify`` reports it).
        """
        check_name(env)
        with db.read(self._engine) as conn:
            q = (
                select(heads)
                .where(heads.c.env == env, heads.c.deleted == false())
                .order_by(heads.c.version.desc())
            )
            for row in conn.execute(q):
                if core_id is not None and row.core_id != core_id:
                    continue
                if _row_problems("heads", row):
                    continue
                have = json.loads(row.provenance)
                if all(k in have and have[k] == v for k, v in provenance.items()):
                    return row.version
        return None

    @_guarded
    def find_source(self, key: str, env: str) -> tuple[str, int] | None:
        """A stored source model: (core id, version) of ``env``'s newest live head on a core
        recorded under ``key``, or None. The runner reuses a source trained from the same
        settings and data so."""
        check_name(env)
        with db.read(self._engine) as conn:
            q = (
                select(heads)
                .join(core_keys, core_keys.c.core_id == heads.c.core_id)
                .where(core_keys.c.key == key, heads.c.env == env, heads.c.deleted == false())
                .order_by(core_keys.c.created_at.desc(), heads.c.version.desc())
            )
            for row in conn.execute(q):
                if not _row_problems("heads", row):
                    return row.core_id, row.version
        return None

    @_guarded
    def record_metrics(self, env: str, version: int, metrics: Mapping[str, Any]) -> JsonObject:
        """Merge ``metrics`` into a live version's metrics (new keys win); return the result."""
        check_name(env)
        _check_version(version)
        if not isinstance(metrics, Mapping):
            raise StoreError(f"metrics: expected a mapping, got {_short(repr(metrics))}")
        _dumps(dict(metrics), "metrics")
        with db.write(self._writer()) as conn:
            row = self._head_row(conn, env, version, for_update=True)
            self._refuse_damaged(row, "record_metrics")
            merged = {**json.loads(row.metrics), **metrics}
            self._update_state(conn, row, metrics=_dumps(merged, "metrics"))
        return merged

    def _refuse_damaged(self, row: Any, what: str) -> None:
        problems = _row_problems("heads", row)
        if problems:
            raise IntegrityError(
                f"{what}: environment {row.env!r} version {row.version}: table heads in "
                f"{self._db_name}: {problems[0]}; run tem-continual verify"
            )

    @staticmethod
    def _update_state(conn: Connection, row: Any, **changes: Any) -> None:
        """Change a head's metrics or deletion flag, keeping its state digest true."""
        values = {**row._mapping, **changes}
        conn.execute(
            update(heads)
            .where(heads.c.env == row.env, heads.c.version == row.version)
            .values(**changes, state_digest=digests.state_digest(values))
        )

    # Reading the catalogue ------------------------------------------------------------

    @_guarded
    def show(self, env: str, version: int | None = None, *, strict: bool = True) -> HeadInfo:
        """One version's record (the latest live one by default; a deleted one when named).

        A damaged row raises IntegrityError naming it; with ``strict=False`` it is returned
        with its readable fields and ``problems`` saying what is wrong (the CLI shows it so).
        """
        check_name(env)
        if version is not None:
            _check_version(version)
        with db.read(self._engine) as conn:
            row = self._head_row(conn, env, version, include_deleted=True)
        info = self._info(row)
        if strict and info.problems:
            raise IntegrityError(
                f"environment {env!r} version {row.version}: table heads in {self._db_name}: "
                f"{info.problems[0]}; run tem-continual verify"
            )
        return info

    def _info(self, row: Any) -> HeadInfo:
        protocol = None if row.protocol is None else _json_or(row.protocol, None)
        return HeadInfo(
            env=row.env,
            version=row.version,
            core_id=row.core_id,
            architecture=_json_or(row.architecture, {}),
            created_at=row.created_at,
            protocol_name=row.protocol_name,
            protocol=protocol,
            provenance=_json_or(row.provenance, {}),
            parent=None if row.parent_env is None else (row.parent_env, row.parent_version),
            metrics=_json_or(row.metrics, {}),
            deleted=bool(row.deleted),
            deleted_at=row.deleted_at,
            n_params=row.n_params,
            blob_sha256=row.blob_sha256,
            blob_size=row.blob_size,
            file=self._file(row.blob_sha256),
            problems=tuple(_row_problems("heads", row)),
        )

    @_guarded
    def versions(self, env: str, *, include_deleted: bool = False) -> builtins.list[int]:
        check_name(env)
        with db.read(self._engine) as conn:
            q = select(heads.c.version).where(heads.c.env == env).order_by(heads.c.version)
            if not include_deleted:
                q = q.where(heads.c.deleted == false())
            return [r.version for r in conn.execute(q)]

    @_guarded
    def list(self, *, include_deleted: bool = False) -> builtins.list[EnvironmentInfo]:
        """Every environment with live versions (all, with ``include_deleted``), by name.

        A damaged row is named in its environment's ``problems`` and the listing goes on.
        """
        with db.read(self._engine) as conn:
            created = {
                r.name: r.created_at
                for r in conn.execute(select(environments.c.name, environments.c.created_at))
            }
            rows = conn.execute(select(heads).order_by(heads.c.env, heads.c.version)).all()
        out: builtins.list[EnvironmentInfo] = []
        i = 0
        while i < len(rows):
            j = i
            while j < len(rows) and rows[j].env == rows[i].env:
                j += 1
            group = rows[i:j]
            live = [r for r in group if not r.deleted]
            if live or include_deleted:
                latest = live[-1] if live else None
                problems = tuple(
                    f"version {r.version}: {p}" for r in group for p in _row_problems("heads", r)
                )
                out.append(
                    EnvironmentInfo(
                        name=rows[i].env,
                        versions=[r.version for r in live],
                        deleted_versions=[r.version for r in group if r.deleted],
                        latest=latest.version if latest else None,
                        core_ids=sorted({r.core_id for r in live}),
                        head_bytes=latest.blob_size if latest else None,
                        head_params=latest.n_params if latest else None,
                        latest_metrics=_json_or(latest.metrics, {}) if latest else {},
                        created_at=created.get(rows[i].env, ""),
                        problems=problems,
                    )
                )
            i = j
        return out

    @_guarded
    def counts(self) -> dict[str, int]:
        """How many cores, live head versions and deleted ones the catalogue holds."""
        with db.read(self._engine) as conn:
            n_cores = conn.execute(select(func.count()).select_from(cores)).scalar_one()
            live = conn.execute(
                select(func.count()).select_from(heads).where(heads.c.deleted == false())
            ).scalar_one()
            total = conn.execute(select(func.count()).select_from(heads)).scalar_one()
        return {"cores": n_cores, "heads": live, "deleted_heads": total - live}

    # Integrity and deletion -----------------------------------------------------------

    @_guarded
    def verify(self) -> builtins.list[Problem]:
        """Check the catalogue, every file and the links between them; list every problem.

        Rows: the database's own integrity check (SQLite), each row's digest, JSON columns.
        Files (of every core and every head version, deleted ones included, as they can be
        restored): present, recorded size and sha256, well-formed safetensors; a core's
        tensors hash to its id and fit its architecture; a head's tensors fit its core and its
        file names its core, environment, version and row. Links: a head's core, environment
        and parent exist and it has its core's architecture; a core key's core exists; an
        environment's counter is above its versions. Never stops at the first problem; an
        empty list means the store is sound. Orphan and temporary files are not problems
        (see :meth:`leftovers`).
        """
        problems: builtins.list[Problem] = []
        where = self._db_name
        with db.read(self._engine) as conn:
            for line in self._database_check(conn):
                problems.append(Problem(file=where, reason=line, table="database", key="check"))
            tables: dict[str, builtins.list[Any]] = {}
            for name, table in (
                ("cores", cores),
                ("core_keys", core_keys),
                ("environments", environments),
                ("heads", heads),
            ):
                try:
                    tables[name] = conn.execute(select(table)).all()
                except sa_exc.DatabaseError as exc:
                    reason = f"cannot be read ({mask_secrets(str(getattr(exc, 'orig', exc)))})"
                    problems.append(Problem(file=where, reason=reason, table=name))
                    tables[name] = []
        core_rows = sorted(tables["cores"], key=lambda r: str(r.id))
        head_rows = sorted(tables["heads"], key=lambda r: (str(r.env), _sort_int(r.version)))
        core_arch = {r.id: r.architecture for r in core_rows}
        env_rows = {r.name: r for r in tables["environments"]}
        versions = {(r.env, r.version) for r in head_rows}

        for r in core_rows:
            for p in _row_problems("cores", r):
                problems.append(Problem(file=where, reason=p, core_id=r.id, table="cores"))
            _, finding = self._core_blob(r)
            if finding is not None:
                problems.append(
                    Problem(file=self._file(r.blob_sha256), reason=finding.reason, core_id=r.id)
                )
        for r in sorted(tables["core_keys"], key=lambda r: (str(r.key), str(r.core_id))):
            reasons = _row_problems("core_keys", r)
            if r.core_id not in core_arch:
                reasons.append(f"its core {r.core_id} is not in the store")
            for p in reasons:
                problems.append(
                    Problem(file=where, reason=p, core_id=r.core_id, table="core_keys", key=r.key)
                )
        highest: dict[str, int] = {}
        for r in head_rows:
            if isinstance(r.version, int):
                highest[r.env] = max(highest.get(r.env, 0), r.version)
        for r in sorted(env_rows.values(), key=lambda r: str(r.name)):
            reasons = _row_problems("environments", r)
            if isinstance(r.next_version, int) and r.next_version <= highest.get(r.name, 0):
                reasons.append(
                    f"next_version {r.next_version} is not above its highest version "
                    f"{highest[r.name]}"
                )
            for p in reasons:
                problems.append(Problem(file=where, reason=p, env=r.name, table="environments"))
        checked: dict[tuple[Any, ...], _Finding | None] = {}
        for r in head_rows:
            reasons = _row_problems("heads", r)
            if r.core_id not in core_arch:
                reasons.append(f"its core {r.core_id} is not in the store")
            elif core_arch[r.core_id] != r.architecture:
                reasons.append(f"its architecture is not its core's ({r.core_id})")
            if r.env not in env_rows:
                reasons.append("its environment has no row in table environments")
            if r.parent_env is not None and (r.parent_env, r.parent_version) not in versions:
                reasons.append(
                    f"its parent {r.parent_env!r} version {r.parent_version} is not in the store"
                )
            for p in reasons:
                problems.append(
                    Problem(file=where, reason=p, env=r.env, version=r.version, table="heads")
                )
            if r.core_id not in core_arch:
                continue
            k = (r.blob_sha256, r.blob_size, r.core_id, r.env, r.version, r.row_digest)
            if k not in checked:
                checked[k] = self._head_blob(r)[1]
            finding = checked[k]
            if finding is not None:
                note = " (deleted version)" if r.deleted else ""
                problems.append(
                    Problem(
                        file=self._file(r.blob_sha256),
                        reason=finding.reason + note,
                        env=r.env,
                        version=r.version,
                    )
                )
        return problems

    def _database_check(self, conn: Connection) -> builtins.list[str]:
        """The database's own structural check (SQLite ``PRAGMA quick_check``)."""
        if conn.dialect.name != "sqlite":
            return []
        try:
            lines = [str(r[0]) for r in conn.exec_driver_sql("PRAGMA quick_check(20)")]
        except sa_exc.DatabaseError as exc:
            return [f"integrity check failed ({getattr(exc, 'orig', exc)})"]
        return [] if lines == ["ok"] else [f"integrity check: {_short(x)}" for x in lines]

    @_guarded
    def leftovers(self) -> tuple[builtins.list[Path], builtins.list[Path]]:
        """(orphan blob files no row refers to, temporary files of interrupted writes).

        Both are harmless: a writer puts its file before committing the row, so a crash (or a
        write in progress) leaves them. Deleted versions' files are not orphans (``restore``).
        """
        with db.read(self._engine) as conn:
            named = {r[0] for r in conn.execute(select(cores.c.blob_sha256))}
            named |= {r[0] for r in conn.execute(select(heads.c.blob_sha256))}
        orphans = [p for p in self.blobs.files() if p.name[: -len(blobs.SUFFIX)] not in named]
        return orphans, list(self.blobs.temporaries())

    @_guarded
    def clean(self, *, min_age_s: float = CLEAN_MIN_AGE_S) -> builtins.list[Path]:
        """Remove orphan blobs and temporary files older than ``min_age_s``; return them.

        Never touches a file a row refers to (live or deleted). The age guard keeps a file a
        concurrent writer has just put, and is about to name in its row, out of reach.
        """
        import time

        orphans, temporaries = self.leftovers()
        now = time.time()
        removed: builtins.list[Path] = []
        for path in [*orphans, *temporaries]:
            try:
                if now - path.stat().st_mtime < min_age_s:
                    continue
                path.unlink()
            except FileNotFoundError:
                continue
            removed.append(path)
        return removed

    @_guarded
    def rm(self, env: str, version: int | None = None) -> builtins.list[int]:
        """Soft-delete one version, or every live version of ``env``; return those deleted.

        The rows and files stay (``show`` still reports them, flagged deleted, and ``restore``
        brings them back); their numbers are never given out again.
        """
        return self._set_deleted(env, version, deleted=True)

    @_guarded
    def restore(self, env: str, version: int | None = None) -> builtins.list[int]:
        """Undo ``rm``: make one deleted version (or every deleted one of ``env``) live again."""
        return self._set_deleted(env, version, deleted=False)

    def _set_deleted(self, env: str, version: int | None, *, deleted: bool) -> builtins.list[int]:
        check_name(env)
        if version is not None:
            _check_version(version)
        with db.write(self._writer()) as conn:
            if version is not None:
                row = self._head_row(conn, env, version, include_deleted=True, for_update=True)
                if bool(row.deleted) == deleted:
                    state = "was deleted already" if deleted else "is not deleted"
                    raise NotFoundError(
                        f"environment {env!r} version {version} {state} in store {self.location}"
                    )
                chosen = [row]
            else:
                chosen = conn.execute(
                    select(heads)
                    .where(heads.c.env == env, heads.c.deleted == (not deleted))
                    .with_for_update()
                ).all()
                if not chosen:
                    if deleted:
                        raise self._not_found(conn, env, None, "")
                    raise NotFoundError(
                        f"environment {env!r} has no deleted version to restore in store "
                        f"{self.location}"
                    )
            for row in chosen:
                self._refuse_damaged(row, "rm" if deleted else "restore")
            stamp = _now() if deleted else None
            for row in chosen:
                self._update_state(conn, row, deleted=deleted, deleted_at=stamp)
        return sorted(r.version for r in chosen)

    def iter_files(self) -> Iterator[Path]:
        """Every finished blob file on disk (referenced or not)."""
        return self.blobs.files()


@dataclass(frozen=True)
class _Finding:
    """What is wrong with a file; ``mismatch``: the head does not fit its core."""

    reason: str
    mismatch: bool = False


_JSON_COLUMNS = {
    "cores": (("architecture", False), ("tags", False)),
    "heads": (("architecture", False), ("provenance", False), ("metrics", False)),
}


def _row_problems(table: str, row: Any) -> builtins.list[str]:
    """What is wrong with one catalogue row as read (the one row check): digests, JSON."""
    m = row._mapping
    out: builtins.list[str] = []
    for column, nullable in _JSON_COLUMNS.get(table, ()):
        problem = _json_problem(m[column], column, nullable=nullable)
        if problem:
            out.append(problem)
    if table == "heads" and m["protocol"] is not None:
        problem = _json_problem(m["protocol"], "protocol")
        if problem:
            out.append(problem)
    recorded = m["row_digest"]
    if recorded is None:
        out.append("the row has no row_digest")
    elif digests.digest(table, m) != recorded:
        out.append("the row does not match its row_digest (changed or damaged)")
    if table == "heads":
        state = m["state_digest"]
        try:
            ok = state is not None and digests.state_digest(m) == state
        except (TypeError, ValueError):
            ok = False
        if not ok:
            out.append("metrics or deletion do not match its state_digest (changed or damaged)")
    return out


def _sort_int(value: Any) -> int:
    return value if isinstance(value, int) else -1
