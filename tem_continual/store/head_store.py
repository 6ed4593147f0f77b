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
from tem_continual.store import blobs, db
from tem_continual.store.schema import SCHEMA_VERSION, core_keys, cores, environments, heads
from tem_continual.typed import field, from_mapping

if TYPE_CHECKING:
    from tem_continual.models.tem import TEM, Core, Head, TEMArchitecture
    from tem_continual.protocol import Protocol

ENV_VAR = "TEM_CONTINUAL_STORE"
DEFAULT_LOCATION = "store"
DB_FILE = "store.db"
BLOB_DIR = "blobs"
_LIST_LIMIT = 20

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

    env_spec: dict[str, Any] | None = None
    dataset_hash: str | None = None
    target_observations: int | None = field(None, min=0)
    target_transitions: int | None = field(None, min=0)
    method: str | None = None
    extra: dict[str, Any] = field({})

    def to_dict(self) -> dict[str, Any]:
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
    architecture: dict[str, Any]
    n_params: int
    blob_sha256: str
    blob_size: int
    file: str
    created_at: str
    tags: dict[str, Any]
    keys: list[str]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class HeadInfo:
    """One stored head version, as ``show`` reports it."""

    env: str
    version: int
    core_id: str
    architecture: dict[str, Any]
    created_at: str
    protocol_name: str | None
    protocol: dict[str, Any] | None
    provenance: dict[str, Any]
    parent: tuple[str, int] | None
    metrics: dict[str, Any]
    deleted: bool
    deleted_at: str | None
    n_params: int
    blob_sha256: str
    blob_size: int
    file: str

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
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
    latest_metrics: dict[str, Any]
    created_at: str

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Problem:
    """One thing ``verify`` found wrong; ``str()`` is the line the CLI prints."""

    file: str
    reason: str
    env: str | None = None
    version: int | None = None
    core_id: str | None = None

    def __str__(self) -> str:
        if self.env is not None:
            who = f"environment {self.env!r} version {self.version}"
        else:
            who = f"core {self.core_id}"
        return f"{who}: file {self.file}: {self.reason}"

    def to_dict(self) -> dict[str, Any]:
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


def _listing(items: builtins.list[str], limit: int = _LIST_LIMIT) -> str:
    if not items:
        return "none"
    shown = ", ".join(items[:limit])
    return shown if len(items) <= limit else f"{shown} (and {len(items) - limit} more)"


def _check_version(version: object, what: str = "version") -> int:
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise StoreError(f"{what}: expected a positive integer, got {version!r}")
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
            detail = getattr(exc, "orig", None) or exc
            raise StoreError(f"store {self.location}: database error: {detail}") from exc
        except OSError as exc:
            raise StoreError(f"store {self.location}: {exc}") from exc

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


def _header_of_tensors(tensors: Mapping[str, Any]) -> dict[str, Any]:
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


def _insert_ignore(conn: Connection, table: Any, values: dict[str, Any]) -> None:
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
    with ``blob_dir``. Default: ``$TEM_CONTINUAL_STORE``, else ``./store``. ``create=False``
    refuses a location that holds no store yet instead of creating one; ``upgrade=True``
    migrates an older schema on open (otherwise an older store raises SchemaVersionError that
    says how to upgrade it).

    A store instance caches each core it has loaded: after the first ``load`` only the head's
    blob is read, and models loaded from one store share one frozen core module.
    """

    _defaults: dict[str, HeadStore] = {}  # noqa: RUF012
    _defaults_lock = threading.Lock()

    def __init__(
        self,
        location: str | os.PathLike[str] | None = None,
        blob_dir: str | os.PathLike[str] | None = None,
        *,
        create: bool = True,
        upgrade: bool = False,
    ) -> None:
        loc = self._resolve(location)
        if "://" in loc:
            url = db.parse_url(loc)
            if blob_dir is None:
                raise StoreError(
                    f"store {url.render_as_string(hide_password=True)}: a database URL needs "
                    "blob_dir, the directory (shared by every machine) holding the tensor files"
                )
            self.location = url.render_as_string(hide_password=True)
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
        self._engine = db.make_engine(url)
        self._cores: dict[str, Any] = {}
        self._lock = threading.Lock()
        try:
            #: None if the schema was current on open, else the schema version found (0: new)
            self.upgraded_from = self._ensure_schema(create=create, upgrade=upgrade)
        except BaseException:
            self._engine.dispose()
            raise

    @_guarded
    def _ensure_schema(self, *, create: bool, upgrade: bool) -> int | None:
        return db.ensure_schema(self._engine, self.location, create=create, upgrade=upgrade)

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
                store = cls(loc, create=False)
                for old in [k for k in cls._defaults if k.split("\0")[0] == key.split("\0")[0]]:
                    cls._defaults.pop(old).close()  # the database file was replaced
                cls._defaults[key] = store
            return store

    def close(self) -> None:
        self._engine.dispose()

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
        with db.write(self._engine) as conn:
            _insert_ignore(
                conn,
                cores,
                {
                    "id": core_id,
                    "architecture": arch_json,
                    "blob_sha256": sha,
                    "blob_size": size,
                    "n_params": _n_params(header),
                    "created_at": now,
                    "tags": "{}",
                },
            )
            row = conn.execute(
                select(cores.c.tags).where(cores.c.id == core_id).with_for_update()
            ).one()
            merged = {**json.loads(row.tags), **(tags or {})}
            conn.execute(
                update(cores)
                .where(cores.c.id == core_id)
                .values(tags=_dumps(merged, "tags"), blob_sha256=sha, blob_size=size)
            )
            if key is not None:
                _insert_ignore(conn, core_keys, {"key": key, "core_id": core_id, "created_at": now})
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
                have = json.loads(row.tags)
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
        data = self.blobs.read(row.blob_sha256, row.blob_size, what)
        path = self.blobs.path(row.blob_sha256)
        try:
            header, _, _ = blobs.parse_header(data)
            digest = blobs.tensor_digest(data, row.architecture)
        except blobs.BadFile as exc:
            raise IntegrityError(f"{what}: file {path}: not a safetensors file ({exc})") from None
        if digest != core_id:
            raise IntegrityError(
                f"{what}: file {path}: its tensors hash to {digest}, not to the core's id"
            )
        problem = _fit(_expected("core", row.architecture), header)
        if problem:
            raise IntegrityError(f"{what}: file {path} does not match its architecture: {problem}")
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
        data = blobs.encode(
            tensors,
            {
                "format": "tem-continual/head",
                "core_id": core_id,
                "architecture": json.loads(arch_json),
                "env": env,
            },
        )
        problem = _fit(_expected("head", arch_json), _header_of_tensors(tensors))
        if problem:
            head_id = blobs.tensor_digest(data, arch_json)
            raise CoreMismatchError(
                f"save_head {env!r}: head {head_id} does not fit core {core_id}: {problem}"
            )
        header, _, _ = blobs.parse_header(data)
        sha, size = self.blobs.put(data)
        with db.write(self._engine) as conn:
            now = _now()
            _insert_ignore(conn, environments, {"name": env, "next_version": 1, "created_at": now})
            if parent_key is not None:
                self._head_row(conn, *parent_key, include_deleted=True, what="parent")
            counter = conn.execute(
                select(environments.c.next_version)
                .where(environments.c.name == env)
                .with_for_update()
            ).scalar_one()
            highest = conn.execute(
                select(func.max(heads.c.version)).where(heads.c.env == env)
            ).scalar()
            version = max(counter, (highest or 0) + 1)
            conn.execute(
                update(environments)
                .where(environments.c.name == env)
                .values(next_version=version + 1)
            )
            conn.execute(
                insert(heads).values(
                    env=env,
                    version=version,
                    core_id=core_id,
                    architecture=arch_json,
                    created_at=now,
                    protocol_name=protocol_name,
                    protocol=protocol_json,
                    provenance=prov_json,
                    parent_env=parent_key[0] if parent_key else None,
                    parent_version=parent_key[1] if parent_key else None,
                    metrics=metrics_json,
                    deleted=False,
                    blob_sha256=sha,
                    blob_size=size,
                    n_params=_n_params(header),
                )
            )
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
    def _provenance(provenance: Any) -> dict[str, Any]:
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
    ) -> Any:
        if version is None:
            row = conn.execute(
                select(heads)
                .where(heads.c.env == env, heads.c.deleted == false())
                .order_by(heads.c.version.desc())
                .limit(1)
            ).first()
        else:
            row = conn.execute(
                select(heads).where(heads.c.env == env, heads.c.version == version)
            ).first()
            if row is not None and row.deleted and not include_deleted:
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

    def _load_head(self, row: Any) -> Head:
        who = f"environment {row.env!r} version {row.version}"
        data = self.blobs.read(row.blob_sha256, row.blob_size, who)
        path = self.blobs.path(row.blob_sha256)
        try:
            header, meta, _ = blobs.parse_header(data)
        except blobs.BadFile as exc:
            raise IntegrityError(f"{who}: file {path}: not a safetensors file ({exc})") from None
        recorded = blobs.file_info(meta).get("core_id")
        if recorded != row.core_id:
            raise CoreMismatchError(
                f"{who}: file {path} records core {recorded}, but the version's core is "
                f"{row.core_id}"
            )
        problem = _fit(_expected("head", row.architecture), header)
        if problem:
            raise CoreMismatchError(
                f"{who}: head {row.blob_sha256} does not fit core {row.core_id}: {problem}"
            )
        return _build("head", row.architecture, blobs.decode(data))

    def _load(self, env: str, version: int | None = None, *, core_id: str | None = None) -> TEM:
        """A ready-to-predict TEM for ``env``: the stored core (frozen) plus its head, eval mode.

        ``version`` defaults to the latest live version. ``core_id``, when given, must be the
        head's core (refused with both ids otherwise). Unknown names or versions raise
        NotFoundError listing what exists; damaged files raise IntegrityError.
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
            core = self._core(conn, row.core_id, needed_by=f"{env!r} version {row.version}")
        arch = _architecture(row.architecture)
        head = self._load_head(row)
        model = TEM(arch, head=head, core=core)
        model.eval()
        return model

    load = _DefaultOrInstance(_guarded(_load))

    @_guarded
    def find_head(self, env: str, *, core_id: str | None = None, **provenance: Any) -> int | None:
        """The newest live version of ``env`` whose provenance has all the given values.

        ``store.find_head("target2", run_key=k, step=2)`` finds the head a run already stored
        (None when there is none); ``core_id`` restricts to heads on that core.
        """
        check_name(env)
        with db.read(self._engine) as conn:
            q = (
                select(heads.c.version, heads.c.core_id, heads.c.provenance)
                .where(heads.c.env == env, heads.c.deleted == false())
                .order_by(heads.c.version.desc())
            )
            for row in conn.execute(q):
                if core_id is not None and row.core_id != core_id:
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
                select(heads.c.core_id, heads.c.version)
                .join(core_keys, core_keys.c.core_id == heads.c.core_id)
                .where(core_keys.c.key == key, heads.c.env == env, heads.c.deleted == false())
                .order_by(core_keys.c.created_at.desc(), heads.c.version.desc())
                .limit(1)
            )
            row = conn.execute(q).first()
        return None if row is None else (row.core_id, row.version)

    @_guarded
    def record_metrics(self, env: str, version: int, metrics: Mapping[str, Any]) -> dict[str, Any]:
        """Merge ``metrics`` into a live version's metrics (new keys win); return the result."""
        check_name(env)
        _check_version(version)
        if not isinstance(metrics, Mapping):
            raise StoreError(f"metrics: expected a mapping, got {metrics!r}")
        _dumps(dict(metrics), "metrics")
        with db.write(self._engine) as conn:
            row = self._head_row(conn, env, version)
            merged = {**json.loads(row.metrics), **metrics}
            conn.execute(
                update(heads)
                .where(heads.c.env == env, heads.c.version == version)
                .values(metrics=_dumps(merged, "metrics"))
            )
        return merged

    # Reading the catalogue ------------------------------------------------------------

    @_guarded
    def show(self, env: str, version: int | None = None) -> HeadInfo:
        """One version's record (the latest live one by default; a deleted one when named)."""
        check_name(env)
        if version is not None:
            _check_version(version)
        with db.read(self._engine) as conn:
            row = self._head_row(conn, env, version, include_deleted=True)
        return self._info(row)

    def _info(self, row: Any) -> HeadInfo:
        return HeadInfo(
            env=row.env,
            version=row.version,
            core_id=row.core_id,
            architecture=json.loads(row.architecture),
            created_at=row.created_at,
            protocol_name=row.protocol_name,
            protocol=_loads(row.protocol),
            provenance=json.loads(row.provenance),
            parent=None if row.parent_env is None else (row.parent_env, row.parent_version),
            metrics=json.loads(row.metrics),
            deleted=bool(row.deleted),
            deleted_at=row.deleted_at,
            n_params=row.n_params,
            blob_sha256=row.blob_sha256,
            blob_size=row.blob_size,
            file=str(self.blobs.path(row.blob_sha256)),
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
        """Every environment with live versions (all, with ``include_deleted``), by name."""
        cols = (
            heads.c.env,
            heads.c.version,
            heads.c.core_id,
            heads.c.blob_size,
            heads.c.n_params,
            heads.c.deleted,
            heads.c.metrics,
        )
        with db.read(self._engine) as conn:
            created = {
                r.name: r.created_at
                for r in conn.execute(select(environments.c.name, environments.c.created_at))
            }
            rows = conn.execute(select(*cols).order_by(heads.c.env, heads.c.version)).all()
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
                out.append(
                    EnvironmentInfo(
                        name=rows[i].env,
                        versions=[r.version for r in live],
                        deleted_versions=[r.version for r in group if r.deleted],
                        latest=latest.version if latest else None,
                        core_ids=sorted({r.core_id for r in live}),
                        head_bytes=latest.blob_size if latest else None,
                        head_params=latest.n_params if latest else None,
                        latest_metrics=json.loads(latest.metrics) if latest else {},
                        created_at=created.get(rows[i].env, ""),
                    )
                )
            i = j
        return out

    # Integrity and deletion -----------------------------------------------------------

    @_guarded
    def verify(self) -> builtins.list[Problem]:
        """Re-hash and re-check every core and every live head's file; list what is wrong.

        Checks: the file exists, has the recorded size and sha256, is well-formed safetensors;
        a core's tensors hash to its id and fit its architecture; a head's tensors fit its
        core and its file names that core. An empty list means the store is sound.
        """
        problems: builtins.list[Problem] = []
        with db.read(self._engine) as conn:
            core_rows = conn.execute(select(cores).order_by(cores.c.id)).all()
            head_rows = conn.execute(
                select(heads)
                .where(heads.c.deleted == false())
                .order_by(heads.c.env, heads.c.version)
            ).all()
        core_arch = {r.id: r.architecture for r in core_rows}
        for r in core_rows:
            path = str(self.blobs.path(r.blob_sha256))
            reason = self._check_core(r)
            if reason:
                problems.append(Problem(file=path, reason=reason, core_id=r.id))
        checked: dict[tuple[str, str], str | None] = {}
        for r in head_rows:
            path = str(self.blobs.path(r.blob_sha256))
            if r.core_id not in core_arch:
                reason: str | None = f"its core {r.core_id} is not in the store"
            else:
                k = (r.blob_sha256, r.core_id)
                if k not in checked:
                    checked[k] = self._check_head(r)
                reason = checked[k]
            if reason:
                problems.append(Problem(file=path, reason=reason, env=r.env, version=r.version))
        return problems

    def _check_core(self, r: Any) -> str | None:
        if not blobs.is_sha256(r.blob_sha256):
            return f"recorded sha256 {r.blob_sha256!r} is malformed"
        data, reason = self._read_for_check(r.blob_sha256, r.blob_size)
        if reason:
            return reason
        try:
            header, _, _ = blobs.parse_header(data)
            digest = blobs.tensor_digest(data, r.architecture)
        except blobs.BadFile as exc:
            return f"not a safetensors file ({exc})"
        if digest != r.id:
            return f"its tensors hash to {digest}, not to the core's id"
        try:
            problem = _fit(_expected("core", r.architecture), header)
        except TemContinualError as exc:
            return f"architecture unreadable ({exc})"
        return f"does not match the core's architecture: {problem}" if problem else None

    def _check_head(self, r: Any) -> str | None:
        if not blobs.is_sha256(r.blob_sha256):
            return f"recorded sha256 {r.blob_sha256!r} is malformed"
        data, reason = self._read_for_check(r.blob_sha256, r.blob_size)
        if reason:
            return reason
        try:
            header, meta, _ = blobs.parse_header(data)
        except blobs.BadFile as exc:
            return f"not a safetensors file ({exc})"
        recorded = blobs.file_info(meta).get("core_id")
        if recorded != r.core_id:
            return f"file records core {recorded}, the version's core is {r.core_id}"
        try:
            problem = _fit(_expected("head", r.architecture), header)
        except TemContinualError as exc:
            return f"architecture unreadable ({exc})"
        return f"head does not fit core {r.core_id}: {problem}" if problem else None

    def _read_for_check(self, sha: str, size: int) -> tuple[bytes, str | None]:
        path = self.blobs.path(sha)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            return b"", "missing"
        except OSError as exc:
            return b"", f"cannot be read ({exc})"
        return data, blobs.check_bytes(data, sha, size)

    @_guarded
    def rm(self, env: str, version: int | None = None) -> builtins.list[int]:
        """Soft-delete one version, or every live version of ``env``; return those deleted.

        The rows and files stay (``show`` still reports them, flagged deleted); their numbers
        are never given out again.
        """
        check_name(env)
        if version is not None:
            _check_version(version)
        with db.write(self._engine) as conn:
            if version is not None:
                self._head_row(conn, env, version)
                chosen = [version]
            else:
                chosen = [
                    r.version
                    for r in conn.execute(
                        select(heads.c.version).where(
                            heads.c.env == env, heads.c.deleted == false()
                        )
                    )
                ]
                if not chosen:
                    raise self._not_found(conn, env, None, "")
            conn.execute(
                update(heads)
                .where(heads.c.env == env, heads.c.version.in_(chosen))
                .values(deleted=True, deleted_at=_now())
            )
        return sorted(chosen)

    def iter_files(self) -> Iterator[Path]:
        """Every finished blob file on disk (referenced or not)."""
        return self.blobs.files()
