"""Store commands: ``ls``, ``show``, ``verify``, ``rm``, ``restore`` and ``store upgrade``.

sqlite-utils conventions: a human-readable table by default, ``--json`` for machines, errors on
stderr with exit status 1. Every command takes ``--store`` (a directory or a database URL,
default ``$TEM_CONTINUAL_STORE``, else ``./store``) and ``--blob-dir`` (needed with a URL).
Read commands (ls, show, verify without --clean) open the store read-only and create nothing;
a damaged catalogue row is named on stderr, the rest is printed, and the exit status is 1.
"""

from __future__ import annotations

import json
import shlex
import sys
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import click

if TYPE_CHECKING:
    from tem_continual.typed import JsonObject

_store_option = click.option(
    "--store",
    "location",
    metavar="DIR|URL",
    default=None,
    help="Store directory or SQLAlchemy URL (default: $TEM_CONTINUAL_STORE, else ./store).",
)
_blob_option = click.option(
    "--blob-dir",
    metavar="DIR",
    default=None,
    help="Directory of the tensor files; required when --store is a database URL.",
)
_json_option = click.option("--json", "as_json", is_flag=True, help="Print JSON, not a table.")


def _echo(text: str, **kwargs: Any) -> None:
    """click.echo for text read from a store: a damaged catalogue's undecodable bytes (kept as
    surrogate escapes, store/db.py) print as backslash escapes instead of stopping the command."""
    click.echo(text.encode("utf-8", "backslashreplace").decode("utf-8"), **kwargs)


def _version_option(help_text: str) -> Callable[..., Any]:
    from tem_continual.store.head_store import MAX_VERSION

    return click.option(
        "--version",
        "version",
        type=click.IntRange(min=1, max=MAX_VERSION),
        default=None,
        help=help_text,
    )


def _options(func: Callable[..., Any]) -> Callable[..., Any]:
    return _store_option(_blob_option(func))


def _open(location: str | None, blob_dir: str | None, **kwargs: Any):
    from tem_continual.store import HeadStore

    return HeadStore(location, blob_dir, create=False, **kwargs)


def _store_args(location: str | None, blob_dir: str | None, store: Any) -> str:
    """The ``--store`` / ``--blob-dir`` options that name this store again in a printed
    command: a folder as it is, a database URL as ``URL`` (its password is never printed)."""
    if location is None:
        return ""
    out = f" --store {shlex.quote(str(store.directory))}" if store.directory else " --store URL"
    return out + (f" --blob-dir {shlex.quote(blob_dir)}" if blob_dir else "")


def _interactive() -> bool:
    """Whether a person can answer a question (stdin is a terminal)."""
    return sys.stdin.isatty()


def _report_damage(lines: Sequence[str], where: str) -> None:
    """Name every damaged row on stderr (after the output) and exit 1."""
    if not lines:
        return
    for line in lines:
        _echo(f"damaged: {line}", err=True)
    _echo(
        f"{len(lines)} damaged catalogue row(s) in store {where}; run: tem-continual verify",
        err=True,
    )
    sys.exit(1)


def _emit_json(value: Any) -> None:
    _echo(json.dumps(value, indent=2, sort_keys=True))


def table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A plain aligned table with a dashed rule under the header, as sqlite-utils prints."""
    cells = [[str(h) for h in headers]] + [["" if c is None else str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _ranges(versions: Sequence[int]) -> str:
    """[1, 2, 3, 5] -> '1-3,5'."""
    out: list[str] = []
    i = 0
    while i < len(versions):
        j = i
        while j + 1 < len(versions) and versions[j + 1] == versions[j] + 1:
            j += 1
        out.append(str(versions[i]) if i == j else f"{versions[i]}-{versions[j]}")
        i = j + 1
    return ",".join(out) or "-"


def _metrics_text(metrics: JsonObject, limit: int = 60) -> str:
    parts = []
    for k, v in sorted(metrics.items()):
        if isinstance(v, float):
            v = f"{v:.4g}"
        elif not isinstance(v, (int, str)) or isinstance(v, bool):
            v = json.dumps(v, sort_keys=True)
        parts.append(f"{k}={v}")
    text = " ".join(parts)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def register(main: click.Group) -> None:
    @main.command("ls")
    @_options
    @_json_option
    @click.option("--all", "include_deleted", is_flag=True, help="Include deleted versions.")
    def ls(
        location: str | None, blob_dir: str | None, as_json: bool, include_deleted: bool
    ) -> None:
        """List stored environments: versions, core, head size, latest metrics."""
        with _open(location, blob_dir) as store:
            envs = store.list(include_deleted=include_deleted)
        damage = [f"environment {e.name!r} {p}" for e in envs for p in e.problems]
        if as_json:
            _emit_json([e.to_dict() for e in envs])
            _report_damage(damage, store.location)
            return
        if not envs:
            _echo(f"no environments in store {store.location}")
            return
        rows = [
            [
                e.name,
                _ranges(e.versions),
                e.latest if e.latest is not None else "-",
                ",".join(c[:12] for c in e.core_ids) or "-",
                e.head_bytes if e.head_bytes is not None else "-",
                _metrics_text(e.latest_metrics),
            ]
            + ([_ranges(e.deleted_versions)] if include_deleted else [])
            for e in envs
        ]
        headers = ["env", "versions", "latest", "core", "head_bytes", "metrics"]
        _echo(table(headers + (["deleted"] if include_deleted else []), rows))
        _report_damage(damage, store.location)

    @main.command("show")
    @click.argument("env")
    @_version_option("Version to show (default: the latest live one; deleted ones can be named).")
    @_options
    @_json_option
    def show(
        env: str, version: int | None, location: str | None, blob_dir: str | None, as_json: bool
    ) -> None:
        """Show one stored head version: core, provenance, protocol, metrics, file."""
        with _open(location, blob_dir) as store:
            info = store.show(env, version, strict=False)
            versions = store.versions(env)
        damage = [f"environment {env!r} version {info.version}: {p}" for p in info.problems]
        if as_json:
            _emit_json(info.to_dict())
            _report_damage(damage, store.location)
            return
        parent = f"{info.parent[0]} version {info.parent[1]}" if info.parent else "-"
        protocol = info.protocol_name or ("(unnamed)" if info.protocol else "-")
        rows = [
            ("env", info.env),
            ("version", f"{info.version}" + (" (deleted)" if info.deleted else "")),
            ("versions", _ranges(versions)),
            ("core", info.core_id),
            ("created", info.created_at),
            ("parent", parent),
            ("protocol", protocol),
            ("provenance", json.dumps(info.provenance, sort_keys=True)),
            ("metrics", json.dumps(info.metrics, sort_keys=True)),
            ("head", f"{info.n_params} parameters, {info.blob_size} bytes"),
            ("file", info.file),
        ]
        if info.deleted:
            rows.insert(2, ("deleted", info.deleted_at or "yes"))
        width = max(len(k) for k, _ in rows)
        for k, v in rows:
            _echo(f"{k.ljust(width)}  {v}")
        _report_damage(damage, store.location)

    @main.command("verify")
    @_options
    @_json_option
    @click.option(
        "--clean",
        is_flag=True,
        help="Also delete orphan blob files and leftover temporary files older than 10 minutes "
        "(never a file any row, live or deleted, refers to). Needs write access.",
    )
    def verify(location: str | None, blob_dir: str | None, as_json: bool, clean: bool) -> None:
        """Check the catalogue rows, every stored file and the links between them.

        Lists every problem found (environment, version, file, what is wrong) and exits 1 if
        there is any; also lists orphan files and temporary leftovers, which are harmless.
        """
        with _open(location, blob_dir) as store:
            problems = store.verify()
            counts = store.counts()
            orphans, temporaries = store.leftovers()
            removed = [str(p) for p in store.clean()] if clean else []
        if as_json:
            _emit_json(
                {
                    "ok": not problems,
                    "store": store.location,
                    "cores": counts["cores"],
                    "heads": counts["heads"],
                    "deleted_heads": counts["deleted_heads"],
                    "problems": [p.to_dict() for p in problems],
                    "orphans": [str(p) for p in orphans],
                    "temporaries": [str(p) for p in temporaries],
                    "removed": removed,
                }
            )
        else:
            for p in problems:
                _echo(str(p))
            for path in orphans:
                _echo(f"orphan: {path} (no row refers to it; harmless)")
            for path in temporaries:
                _echo(f"temporary: {path} (left by an interrupted write; harmless)")
            for path in removed:
                _echo(f"removed: {path}")
            if not problems:
                deleted = counts["deleted_heads"]
                _echo(
                    f"ok: {counts['cores']} cores and {counts['heads']} head versions verified"
                    + (f" (and {deleted} deleted ones)" if deleted else "")
                )
        if problems:
            _echo(f"verify: {len(problems)} problem(s) in store {store.location}", err=True)
            sys.exit(1)

    @main.command("rm")
    @click.argument("env")
    @_version_option("Delete only this version (default: every live version of ENV).")
    @click.option("--yes", "-y", is_flag=True, help="Delete every version without asking.")
    @_options
    def rm(
        env: str, version: int | None, yes: bool, location: str | None, blob_dir: str | None
    ) -> None:
        """Soft-delete a head version (or all of ENV's); numbers are never reused.

        Deleting every version asks first on a terminal, and needs --yes otherwise. Nothing is
        removed from disk: ``tem-continual restore ENV`` brings the versions back.
        """
        with _open(location, blob_dir) as store:
            if version is None and not yes:
                live = store.versions(env)
                if not live:
                    store.rm(env)  # raises NotFoundError saying what exists
                question = f"delete every version of {env} ({_ranges(live)}) in {store.location}?"
                if not _interactive():
                    raise click.UsageError(
                        f"rm {env} deletes every version ({_ranges(live)}); "
                        "pass --yes, or --version N for one"
                    )
                if not click.confirm(question, default=False):
                    _echo("nothing deleted")
                    sys.exit(1)
                # exactly what was confirmed: a head saved while the question was open stays
                gone = []
                for v in live:
                    gone += store.rm(env, v)
            else:
                gone = store.rm(env, version)
            where = _store_args(location, blob_dir, store)
        restore = f"tem-continual restore {shlex.quote(env)}{where}"
        if len(gone) == 1:
            hint = f"restore with: {restore} --version {gone[0]}"
        else:  # a bare restore would also bring back versions deleted before
            hint = f"restore each with: {restore} --version V, V in {_ranges(gone)}"
        _echo(f"deleted {env} version {_ranges(gone)} ({hint})")

    @main.command("restore")
    @click.argument("env")
    @_version_option("Restore only this version (default: every deleted version of ENV).")
    @_options
    def restore(env: str, version: int | None, location: str | None, blob_dir: str | None) -> None:
        """Undo rm: make deleted head versions of ENV live again."""
        with _open(location, blob_dir) as store:
            back = store.restore(env, version)
        _echo(f"restored {env} version {_ranges(back)}")

    @main.group("store")
    def store_group() -> None:
        """Maintain the store itself."""

    @store_group.command("upgrade")
    @_options
    def upgrade(location: str | None, blob_dir: str | None) -> None:
        """Migrate an existing store's database to this version's schema (back it up first)."""
        with _open(location, blob_dir, upgrade=True) as store:
            old = store.upgraded_from
        if old is None:
            _echo(f"store {store.location} is at schema version {store.schema_version}")
        else:
            _echo(
                f"upgraded store {store.location} from schema version {old} "
                f"to {store.schema_version}"
            )
