"""The Oh et al. baseline models of one run folder: the source model, the chain, oh_full.

The forgetting baseline walks the sequence: trained on the source (``finetuned-0``), then
fine-tuned on each target's D_T in turn (``finetuned-<i>``). A target's ``oh_full`` reference is
an Oh model trained on that target's D_T: from scratch (``oh_full-<env>``) or, with
``baseline.oh_full: finetuned``, the chain's model right after that target. The runner and the
adaptation sweep both reach these models through this one class, so both mean the same model by
the same name. Files are checkpoints (models/checkpoint.py) under ``<out>/baseline/``; one that
exists is never trained again, which is what makes a run resumable.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from tem_continual.data import Transitions
from tem_continual.models import checkpoint
from tem_continual.models.oh import OhModel
from tem_continual.protocol import Protocol
from tem_continual.trainers import OhTrainer
from tem_continual.training.resume import resumable


class BaselineChain:
    """Oh models of a run folder, trained on first use and kept as files."""

    def __init__(self, out: Path, protocol: Protocol, trainer: OhTrainer) -> None:
        self.root = Path(out) / "baseline"
        self.protocol = protocol
        self.trainer = trainer

    def path(self, kind: str, name: str) -> Path:
        return self.root / f"{kind}-{name}.safetensors"

    def finetuned_path(self, i: int) -> Path:
        """The chain's model after step ``i`` (0: trained on the source only)."""
        return self.path("finetuned", str(i))

    def oh_full_path(self, i: int, env: str) -> Path:
        """Step ``i``'s oh_full reference (``baseline.oh_full`` decides which model it is)."""
        if self.protocol.baseline.oh_full == "finetuned":
            return self.finetuned_path(i)
        return self.scratch_path(env)

    def scratch_path(self, env: str) -> Path:
        """Oh trained from scratch on ``env``'s own D_T, whatever ``baseline.oh_full`` says."""
        return self.path("oh_full", env)

    def finetuned(self, i: int) -> OhModel:
        return checkpoint.load(self.finetuned_path(i), OhModel)

    def source(self) -> OhModel:
        return self.finetuned(0)

    def oh_full(self, i: int, env: str) -> OhModel:
        return checkpoint.load(self.oh_full_path(i, env), OhModel)

    # Training on first use; each returns the seconds it spent (0.0 when the file existed) ----
    def ensure_source(self, transitions: Transitions, seed: int) -> float:
        return self._ensure(self.finetuned_path(0), lambda: self.trainer.train(transitions, seed))

    def ensure_finetuned(self, i: int, transitions: Transitions, seed: int) -> float:
        """Fine-tune the chain's model of step i - 1 on step i's D_T (section IV-F)."""
        return self._ensure(
            self.finetuned_path(i),
            lambda: self.trainer.finetune(self.finetuned(i - 1), transitions, seed=seed),
        )

    def ensure_oh_full(self, i: int, env: str, transitions: Transitions, seed: int) -> float:
        """Train oh_full from scratch (with ``oh_full: finetuned`` the chain provides it)."""
        if self.protocol.baseline.oh_full == "finetuned":
            return 0.0
        return self.ensure_scratch(env, lambda: transitions, seed)

    def ensure_scratch(self, env: str, transitions: Callable[[], Transitions], seed: int) -> float:
        """Oh from scratch on ``env`` (an unseen look's reference, evaluation.unseen_oh_full);
        ``transitions`` is called only when the model is not kept yet (it may collect)."""
        return self._ensure(self.scratch_path(env), lambda: self.trainer.train(transitions(), seed))

    def scratch(self, env: str) -> OhModel:
        return checkpoint.load(self.scratch_path(env), OhModel)

    @staticmethod
    def _ensure(path: Path, train: Callable[[], OhModel]) -> float:
        if path.exists():
            return 0.0
        t = time.perf_counter()
        with resumable(path.parent / f".{path.stem}.resume"):  # a kill loses one epoch at most
            model = train()
        seconds = round(time.perf_counter() - t, 3)
        checkpoint.save(model, path)
        return seconds
