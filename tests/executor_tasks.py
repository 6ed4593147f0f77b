"""Pieces of work the executor tests send to Ray workers (importable there: the tests put this
folder on the workers' PYTHONPATH). Each takes and returns plain data."""

from __future__ import annotations

import hashlib
import os
import signal
import time
from pathlib import Path
from typing import Any

import torch
from store_writer import TINY_ARCH, tiny_head

from tem_continual.errors import StoreError
from tem_continual.models.tem import TEM
from tem_continual.protocol import Phase1Config
from tem_continual.store import HeadStore
from tem_continual.training.phases import train_phase1


def train_tiny(seed: int) -> str:
    """Train a tiny TEM's abstractor for a few steps from ``seed``; the sha256 of its weights."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    frames = torch.randint(0, 256, (24, 16, 16, 3), dtype=torch.uint8, generator=gen)
    model = TEM(TINY_ARCH)
    train_phase1(model, frames, Phase1Config(epochs=2, batch_size=8), seed=seed, progress=False)
    h = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().contiguous().numpy().tobytes())
    return h.hexdigest()


def threads(_: Any) -> dict[str, Any]:
    return {"torch": torch.get_num_threads(), "omp": os.environ.get("OMP_NUM_THREADS")}


def env(name: str) -> str | None:
    return os.environ.get(name)


def gpus_seen(_: Any) -> dict[str, Any]:
    """The GPUs Ray gave this task and what it left visible to torch."""
    import ray

    return {"ids": ray.get_gpu_ids(), "visible": os.environ.get("CUDA_VISIBLE_DEVICES")}


def die(_: Any) -> None:
    """Kill this worker process, as the OOM killer or a lost node would."""
    os.kill(os.getpid(), signal.SIGKILL)


def refuse(item: int) -> int:
    if item == 2:
        raise StoreError(f"piece {item}: refused on purpose")
    return item


def save_piece(job: dict[str, Any]) -> dict[str, Any]:
    """Save the head of one piece of a run into a shared store, exactly once.

    Each attempt leaves ``<markers>/<piece>.<pid>``. The first attempt of ``job["slow"]``
    waits (up to 30 s) before saving, so the test kills its worker mid-task; the first attempt of
    ``job["crash"]`` kills its own worker right after the commit. A retry finds a version a
    killed attempt committed (by run key and piece) instead of saving a second one.
    """
    import ray

    piece, markers = job["piece"], Path(job["markers"])
    first = not any(markers.glob(f"{piece}.*"))
    (markers / f"{piece}.{os.getpid()}").write_text("started")
    with HeadStore(job["location"], job["blob_dir"]) as store:
        version = store.find_head(job["env"], run_key=job["run"], piece=piece)
        if version is None:
            if first and piece == job["slow"]:
                time.sleep(30.0)  # until the test kills this worker
            version = store.save_head(
                job["env"],
                tiny_head(piece),
                job["core_id"],
                provenance={"run_key": job["run"], "piece": piece, "method": "test"},
            )
            if first and piece == job["crash"]:
                os.kill(os.getpid(), signal.SIGKILL)
    return {
        "piece": piece,
        "version": version,
        "node": ray.get_runtime_context().get_node_id(),
    }
