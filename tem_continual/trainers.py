"""The runner's trainers: TEM on the source (phase I + II), adaptation, and the Oh baseline.

Each trainer is a small object holding the protocol's settings, so the runner can be handed
another one (a test hands in tiny or deliberately forgetful ones) without the runner changing.
Seeds derive from the protocol's seed and the step, so a resumed run trains exactly what an
uninterrupted one would.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import load_file, save

from tem_continual.atomic import write_atomic
from tem_continual.data import Transitions, observations
from tem_continual.device import resolve_device
from tem_continual.envs import ACTIONS
from tem_continual.errors import TemContinualError
from tem_continual.models.oh import OhArchitecture, OhModel
from tem_continual.models.tem import TEM
from tem_continual.protocol import Protocol
from tem_continual.training.adapt import Adaptation, adapt
from tem_continual.training.baseline import finetune, train_oh
from tem_continual.training.phases import train_phase1, train_phase2


class TEMTrainer:
    """Trains TEM's source model (Phase I then Phase II) and adapts heads (Algorithm 1)."""

    def __init__(self, protocol: Protocol, progress: bool = True) -> None:
        self.protocol = protocol
        self.progress = progress

    def train_source(self, observations: torch.Tensor, transitions: object) -> TEM:
        p = self.protocol
        torch.manual_seed(p.seed)
        model = TEM.build(p.model, len(ACTIONS), p.data.frame_size).to(resolve_device(p.device))
        train_phase1(model, observations, p.training.phase1, seed=p.seed, progress=self.progress)
        train_phase2(
            model,
            transitions,
            p.training.phase2,
            seed=p.seed + 1,
            progress=self.progress,
            context=p.phase2_context,
        )
        return model.cpu().eval()

    def adapt(
        self,
        source: TEM,
        source_observations: torch.Tensor,
        target_transitions: Transitions,
        step: int,
    ) -> Adaptation:
        """A head for a target: from its first ``adapt.target_observations`` observations
        (zero-interaction methods) or its first ``adapt.transitions`` transitions."""
        p = self.protocol
        return adapt(
            source,
            source_observations,
            observations(target_transitions, p.adapt.target_observations),
            p.adapt,
            kl_weight=p.training.phase1.kl_weight,
            free_nats=p.training.phase1.free_nats,
            seed=p.seed + 100 + step,
            progress=self.progress,
            target_transitions=target_transitions,
        )


class OhTrainer:
    """The Oh et al. baseline: trained on the source, fine-tuned along the sequence."""

    def __init__(self, protocol: Protocol, progress: bool = True) -> None:
        self.protocol = protocol
        self.progress = progress

    def new(self, seed: int) -> OhModel:
        torch.manual_seed(seed)
        return OhModel.build(self.protocol.baseline, len(ACTIONS), self.protocol.data.frame_size)

    def train(self, transitions: object, seed: int) -> OhModel:
        """An Oh model trained from scratch with the curriculum on one environment's D_T."""
        model = self.new(seed).to(resolve_device(self.protocol.device))
        train_oh(model, transitions, self.protocol.baseline, seed=seed, progress=self.progress)
        return model.cpu().eval()

    def finetune(
        self, model: OhModel, transitions: object, seed: int, samples_per_epoch: int = 0
    ) -> OhModel:
        """Fine-tune ``model`` in place on a new environment's D_T (section IV-F);
        ``samples_per_epoch`` gives a small data budget as many updates as a full one."""
        model.to(resolve_device(self.protocol.device))
        finetune(
            model,
            transitions,
            self.protocol.baseline,
            seed=seed,
            progress=self.progress,
            samples_per_epoch=samples_per_epoch,
        )
        return model.cpu().eval()


def save_oh(model: OhModel, path: Path) -> None:
    """Write an Oh model as safetensors with its architecture JSON in the metadata, atomically."""
    tensors = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    write_atomic(path, save(tensors, metadata={"architecture": json.dumps(model.arch.to_dict())}))


def load_oh(path: Path) -> OhModel:
    """Read a model written by :func:`save_oh` (no pickle)."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        arch = OhArchitecture.from_dict(json.loads(meta["architecture"]), source=str(path))
        model = OhModel(arch)
        model.load_state_dict(load_file(str(path)))
    except (OSError, KeyError, ValueError, RuntimeError) as exc:
        raise TemContinualError(f"{path}: cannot load the baseline checkpoint ({exc})") from None
    model.eval()
    return model
