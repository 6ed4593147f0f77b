"""What a store-test writer process runs: tiny models and the save loop. Imports nothing heavy
beyond torch and tem_continual (which the forkserver preloads), so a writer starts in
milliseconds."""

from __future__ import annotations

from typing import Any

import torch

from tem_continual.models.tem import TEM, Head, TEMArchitecture
from tem_continual.protocol import ModelConfig
from tem_continual.store import HeadStore

TINY = ModelConfig(
    latent_dim=8, head_channels=4, core_channels=[8], predictor_hidden=16, predictor_factors=16
)
TINY_ARCH = TEMArchitecture(TINY, n_actions=3, frame_size=16)

#: Imported by the forkserver before it forks any writer (module names, importable from the
#: installed packages, since Python 3.11's forkserver does not apply the parent's sys.path).
PRELOAD = [
    "torch",
    "tem_continual.models.tem",
    "tem_continual.models.checkpoint",
    "tem_continual.store",
    "alembic.command",
    "alembic.config",
    "alembic.runtime.migration",
    "alembic.script",
    "sqlalchemy.dialects.sqlite",
    "sqlalchemy.dialects.postgresql",
]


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


def writer(
    location: str, blob_dir: str | None, env: str, seeds: list[int], conn: Any, barrier: Any
) -> None:
    """Save one head per seed for ``env`` (metrics record the seed); report each commit.

    Sends b"ready" once the store is open and the core saved, then "<version> <seed>" after
    each save_head returned (so after its commit). Killed at any moment by the tests.
    """
    torch.set_num_threads(1)
    store = HeadStore(location, blob_dir, create=True)
    core_id = store.save_core(tiny_model(0), key="writer")
    if barrier is not None:
        barrier.wait()
    conn.send_bytes(b"ready")
    for seed in seeds:
        version = store.save_head(env, tiny_head(seed), core_id, metrics={"seed": seed})
        conn.send_bytes(f"{version} {seed}".encode())
    conn.close()
