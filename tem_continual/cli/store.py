"""Store commands: ``ls``, ``show``, ``verify``, ``rm`` and ``store upgrade``.

sqlite-utils conventions: a human-readable table by default, ``--json`` for machines, errors on
stderr with exit status 1. Every command takes ``--store`` (a directory or a database URL,
default ``$TEM_CONTINUAL_STORE``, else ``./store``) and ``--blob-dir`` (needed with a URL).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Sequence
from typing import Any

import click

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


def _options(func: Callable[..., Any]) -> Callable[..., Any]:
    return _store_option(_blob_option(func))


def _open(location: str | None, blob_dir: str | None, **kwargs: Any):
    from tem_continual.store import HeadStore

    return HeadStore(location, blob_dir, create=False, **kwargs)


def _emit_json(value: Any) -> None:
    click.echo(json.dumps(value, indent=2, sort_keys=True))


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


def _metrics_text(metrics: dict[str, Any], limit: int = 60) -> str:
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
        if as_json:
            _emit_json([e.to_dict() for e in envs])
            return
        if not envs:
            click.echo(f"no environments in store {store.location}")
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
        click.echo(table(headers + (["deleted"] if include_deleted else []), rows))

    @main.command("show")
    @click.argument("env")
    @click.option(
        "--version",
        "version",
        type=click.IntRange(min=1),
        default=None,
        help="Version to show (default: the latest live one; deleted ones can be named).",
    )
    @_options
    @_json_option
    def show(
        env: str, version: int | None, location: str | None, blob_dir: str | None, as_json: bool
    ) -> None:
        """Show one stored head version: core, provenance, protocol, metrics, file."""
        with _open(location, blob_dir) as store:
            info = store.show(env, version)
            versions = store.versions(env)
        if as_json:
            _emit_json(info.to_dict())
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
            click.echo(f"{k.ljust(width)}  {v}")

    @main.command("verify")
    @_options
    @_json_option
    def verify(location: str | None, blob_dir: str | None, as_json: bool) -> None:
        """Re-hash every stored file; exit 1 listing each bad one."""
        with _open(location, blob_dir) as store:
            problems = store.verify()
            n_cores = len(store.list_cores())
            n_heads = sum(len(e.versions) for e in store.list())
        if as_json:
            _emit_json(
                {
                    "ok": not problems,
                    "cores": n_cores,
                    "heads": n_heads,
                    "problems": [p.to_dict() for p in problems],
                }
            )
        elif problems:
            for p in problems:
                click.echo(str(p))
        else:
            click.echo(f"ok: {n_cores} cores and {n_heads} head versions verified")
        if problems:
            click.echo(f"verify: {len(problems)} bad file(s) in store {store.location}", err=True)
            sys.exit(1)

    @main.command("rm")
    @click.argument("env")
    @click.option(
        "--version",
        "version",
        type=click.IntRange(min=1),
        default=None,
        help="Delete only this version (default: every live version of ENV).",
    )
    @_options
    def rm(env: str, version: int | None, location: str | None, blob_dir: str | None) -> None:
        """Soft-delete a head version (or all of ENV's); numbers are never reused."""
        with _open(location, blob_dir) as store:
            gone = store.rm(env, version)
        click.echo(f"deleted {env} version {_ranges(gone)}")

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
            click.echo(f"store {store.location} is at schema version {store.schema_version}")
        else:
            click.echo(
                f"upgraded store {store.location} from schema version {old} "
                f"to {store.schema_version}"
            )
