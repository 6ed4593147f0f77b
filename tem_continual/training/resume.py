"""Epoch checkpoints of training runs, so a long piece killed mid-phase resumes bit for bit.

A piece of a run (the source model, an Oh model, an unseen look's reference) can be an hour of
one core; without this a kill, a Ray worker lost or a session's end throws that hour away.
Inside ``with resumable(folder):`` the n-th call of :func:`tem_continual.training.loop.train`
saves, after each epoch, ``folder/<n>-<desc>.safetensors``: its trainable parameters and
Adam's state as tensors, and in the file's metadata (JSON) the learning-rate schedule, both
random generators' states, the loss history and a fingerprint of the call (samples, epochs,
batch size, learning rate, schedule, seed, parameter shapes). The write is atomic. The same code
run again inside the same folder loads the n-th checkpoint and goes on from the next epoch, so
the result is the uninterrupted run's, bit for bit on CPU. A checkpoint whose fingerprint
differs is refused with its path (the code or the settings changed: remove the folder). Leaving
the block normally removes the folder: the piece's result is stored elsewhere by then.
"""

from __future__ import annotations

import contextlib
import contextvars
import json
import re
import shutil
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save

from tem_continual.atomic import write_atomic
from tem_continual.errors import TemContinualError

_ACTIVE: contextvars.ContextVar[_Folder | None] = contextvars.ContextVar("resume", default=None)


@dataclass
class _Folder:
    path: Path
    calls: int = 0


@contextlib.contextmanager
def resumable(folder: str | Path) -> Iterator[Path]:
    """Within the block, every training run keeps epoch checkpoints under ``folder`` and
    resumes from them; on a normal exit the folder is removed (on an exception it is kept)."""
    state = _Folder(Path(folder))
    token = _ACTIVE.set(state)
    try:
        yield state.path
    finally:
        _ACTIVE.reset(token)
    shutil.rmtree(state.path, ignore_errors=True)


@dataclass
class Restored:
    """What a checkpoint gives back to the loop: epochs done, updates done, the history so far
    (steps, per-epoch terms, samples, seconds)."""

    epochs: int
    updates: int
    steps: list[float]
    epoch_terms: list[dict[str, float]]
    samples: int
    seconds: float


class Checkpoint:
    """One training call's checkpoint file (made by :func:`for_call` inside :func:`resumable`)."""

    def __init__(self, path: Path, fingerprint: dict[str, Any]) -> None:
        self.path = path
        self.fingerprint = fingerprint

    def save(
        self,
        params: Sequence[torch.nn.Parameter],
        optimiser: torch.optim.Optimizer,
        scheduler: Any,
        generator: torch.Generator,
        done: Restored,
    ) -> None:
        tensors: dict[str, torch.Tensor] = {}
        for i, p in enumerate(params):
            tensors[f"param.{i}"] = p.detach().cpu().contiguous()
        state = optimiser.state_dict()
        for i, entry in state["state"].items():
            for name, value in entry.items():
                if torch.is_tensor(value):
                    tensors[f"adam.{i}.{name}"] = value.detach().cpu().contiguous()
        tensors["rng.global"] = torch.get_rng_state()
        tensors["rng.shuffle"] = generator.get_state()
        meta = {
            "fingerprint": self.fingerprint,
            "param_groups": state["param_groups"],
            "scheduler": scheduler.state_dict() if scheduler is not None else None,
            "epochs": done.epochs,
            "updates": done.updates,
            "steps": done.steps,
            "epoch_terms": done.epoch_terms,
            "samples": done.samples,
            "seconds": done.seconds,
        }
        write_atomic(self.path, save(tensors, metadata={"resume": json.dumps(meta)}))

    def restore(
        self,
        params: Sequence[torch.nn.Parameter],
        optimiser: torch.optim.Optimizer,
        scheduler: Any,
        generator: torch.Generator,
    ) -> Restored | None:
        """Load the checkpoint into the run's objects; None when there is none yet."""
        if not self.path.exists():
            return None
        try:
            tensors = load_file(str(self.path))
            with safe_open(str(self.path), framework="pt") as f:
                meta = json.loads(f.metadata()["resume"])
        except (OSError, SafetensorError, ValueError, KeyError, TypeError) as exc:
            raise TemContinualError(
                f"{self.path}: unreadable training checkpoint ({exc}); remove it to start this "
                "phase afresh"
            ) from None
        if meta.get("fingerprint") != self.fingerprint:
            raise TemContinualError(
                f"{self.path}: a checkpoint of another training run (made with "
                f"{meta.get('fingerprint')}, this run is {self.fingerprint}); remove "
                f"{self.path.parent} to start afresh"
            )
        with torch.no_grad():
            for i, p in enumerate(params):
                p.copy_(tensors[f"param.{i}"])
        state: dict[int, dict[str, Any]] = {}
        for key, value in tensors.items():
            if key.startswith("adam."):
                _, i, name = key.split(".", 2)
                param = params[int(i)]
                if value.shape == param.shape:  # moments take the parameter's layout
                    value = torch.empty_like(param).copy_(value)
                state.setdefault(int(i), {})[name] = value
        optimiser.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
        if scheduler is not None:
            scheduler.load_state_dict(meta["scheduler"])
        torch.set_rng_state(tensors["rng.global"])
        generator.set_state(tensors["rng.shuffle"])
        return Restored(
            epochs=int(meta["epochs"]),
            updates=int(meta["updates"]),
            steps=[float(v) for v in meta["steps"]],
            epoch_terms=meta["epoch_terms"],
            samples=int(meta["samples"]),
            seconds=float(meta["seconds"]),
        )


def for_call(desc: str, fingerprint: dict[str, Any]) -> Checkpoint | None:
    """The checkpoint of this training call inside the active :func:`resumable` block (calls
    are numbered in order, so a rerun of the same code meets the same files), or None."""
    folder = _ACTIVE.get()
    if folder is None:
        return None
    n = folder.calls
    folder.calls += 1
    slug = re.sub(r"[^A-Za-z0-9]+", "-", desc).strip("-")[:60] or "train"
    return Checkpoint(folder.path / f"{n:02d}-{slug}.safetensors", fingerprint)
