"""Shared by the store tests: tiny models, a store on SQLite or PostgreSQL, writer processes.

``store_location`` is parametrised over the backends: SQLite always, PostgreSQL when
``TEM_CONTINUAL_TEST_DB_URL`` is set (each test then gets a fresh schema of that database,
dropped afterwards). Writer processes come from a multiprocessing forkserver that imported
torch once, so a test can start and SIGKILL dozens of real processes in a few seconds.
"""

from __future__ import annotations

import multiprocessing
import os
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import torch
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url
from store_writer import PRELOAD

from tem_continual.models.tem import TEMArchitecture
from tem_continual.protocol import ModelConfig
from tem_continual.store import HeadStore

DB_URL_VAR = "TEM_CONTINUAL_TEST_DB_URL"
OTHER_ARCH = TEMArchitecture(
    ModelConfig(
        latent_dim=8, head_channels=6, core_channels=[8], predictor_hidden=16, predictor_factors=16
    ),
    n_actions=3,
    frame_size=16,
)


def same_tensors(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


@dataclass(frozen=True)
class StoreLocation:
    """Where a test's store lives: a directory (SQLite) or a URL plus a blob directory."""

    backend: str
    location: str
    blob_dir: str | None
    root: Path

    def open(self, **kwargs: Any) -> HeadStore:
        kwargs.setdefault("create", True)  # the tests write into a fresh location
        return HeadStore(self.location, self.blob_dir, **kwargs)

    @property
    def blobs(self) -> Path:
        return Path(self.blob_dir) if self.blob_dir else Path(self.location) / "blobs"

    def cli_args(self) -> list[str]:
        args = ["--store", self.location]
        return [*args, "--blob-dir", self.blob_dir] if self.blob_dir else args


BACKENDS = [
    pytest.param("sqlite", id="sqlite"),
    pytest.param("postgresql", id="postgresql", marks=pytest.mark.postgres),
]


def make_location(backend: str, tmp_path: Path):
    """A generator: yields a fresh StoreLocation, then drops a PostgreSQL schema it made."""
    if backend == "sqlite":
        yield StoreLocation("sqlite", str(tmp_path / "store"), None, tmp_path)
        return
    url = os.environ.get(DB_URL_VAR)
    if not url:
        pytest.skip(f"{DB_URL_VAR} is not set")
    schema = f"t_{uuid.uuid4().hex[:16]}"
    admin = create_engine(url)
    with admin.begin() as conn:
        conn.execute(text(f"CREATE SCHEMA {schema}"))
    base = make_url(url)
    scoped = base.update_query_dict({"options": f"-csearch_path={schema}"})
    try:
        yield StoreLocation(
            "postgresql",
            scoped.render_as_string(hide_password=False),
            str(tmp_path / "blobs"),
            tmp_path,
        )
    finally:
        with admin.begin() as conn:
            conn.execute(text(f"DROP SCHEMA IF EXISTS {schema} CASCADE"))
        admin.dispose()


# Writer processes ----------------------------------------------------------------------

_CTX: Any = None


def context():
    """The forkserver context (started on first use, with torch and the store preloaded)."""
    global _CTX
    if _CTX is None:
        _CTX = multiprocessing.get_context("forkserver")
        _CTX.set_forkserver_preload(PRELOAD)
    return _CTX


def drain(conn: Any) -> list[bytes]:
    """Every message a (finished or killed) writer sent."""
    out = []
    while True:
        try:
            if not conn.poll(0):
                break
            out.append(conn.recv_bytes())
        except (EOFError, OSError):
            break
    return out
