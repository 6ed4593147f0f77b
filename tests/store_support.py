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

from tem_continual.models.tem import TEM, Head, TEMArchitecture
from tem_continual.protocol import ModelConfig
from tem_continual.store import HeadStore

DB_URL_VAR = "TEM_CONTINUAL_TEST_DB_URL"
TINY = ModelConfig(
    latent_dim=8, head_channels=4, core_channels=[8], predictor_hidden=16, predictor_factors=16
)
TINY_ARCH = TEMArchitecture(TINY, n_actions=3, frame_size=16)
OTHER_ARCH = TEMArchitecture(
    ModelConfig(
        latent_dim=8, head_channels=6, core_channels=[8], predictor_hidden=16, predictor_factors=16
    ),
    n_actions=3,
    frame_size=16,
)


def tiny_model(seed: int = 0, arch: TEMArchitecture = TINY_ARCH) -> TEM:
    """A small TEM with every weight random (the predictor's zero-initialised output too)."""
    gen = torch.Generator().manual_seed(seed)
    model = TEM(arch)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.3)
    return model


def tiny_head(seed: int, arch: TEMArchitecture = TINY_ARCH) -> Head:
    gen = torch.Generator().manual_seed(10_000 + seed)
    head = Head(arch)
    with torch.no_grad():
        for p in head.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.3)
    return head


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
        _CTX.set_forkserver_preload(["store_support"])
    return _CTX


def writer(
    location: str, blob_dir: str | None, env: str, seeds: list[int], conn: Any, barrier: Any
) -> None:
    """Save one head per seed for ``env`` (metrics record the seed); report each commit.

    Sends b"ready" once the store is open and the core saved, then "<version> <seed>" after
    each save_head returned (so after its commit). Killed at any moment by the tests.
    """
    torch.set_num_threads(1)
    store = HeadStore(location, blob_dir)
    core_id = store.save_core(tiny_model(0), key="writer")
    if barrier is not None:
        barrier.wait()
    conn.send_bytes(b"ready")
    for seed in seeds:
        version = store.save_head(env, tiny_head(seed), core_id, metrics={"seed": seed})
        conn.send_bytes(f"{version} {seed}".encode())
    conn.close()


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
