"""The runner's trainers: TEM on the source (phase I + II), adaptation, and the Oh baseline.

Each trainer is a small object holding the protocol's settings, so the runner can be handed
another one (a test hands in tiny or deliberately forgetful ones) without the runner changing.
Seeds are named streams of the protocol's seed (seeds.py), so a resumed run trains exactly what an
uninterrupted one would.
"""

from __future__ import annotations

import dataclasses

import torch

from tem_continual.data import Transitions, first_observations, replay_depth
from tem_continual.device import resolve_device
from tem_continual.envs import ACTIONS
from tem_continual.errors import DatasetError
from tem_continual.models.base import to_float
from tem_continual.models.localiser import depth_target
from tem_continual.models.oh import OhModel
from tem_continual.models.tem import TEM
from tem_continual.protocol import Protocol
from tem_continual.seeds import seed_for, seed_torch
from tem_continual.training.adapt import Adaptation, adapt
from tem_continual.training.baseline import finetune, train_oh
from tem_continual.training.family import (
    start_family,
    train_family_alignment,
    train_family_phase1,
)
from tem_continual.training.localiser import train_localiser
from tem_continual.training.phases import train_phase1, train_phase2

#: Frames whose mean look vector makes a family look's stored head (its first ones).
LOOK_FRAMES = 64


def _family_poses(transitions: object, n: int) -> torch.Tensor | None:
    """The poses of the family's N pose-paired frames: the first N of the source D_T's
    (every look replays them), or None when D_T carries none."""
    poses = getattr(transitions, "poses", None)
    if poses is None or len(poses) < n:
        return None
    return torch.as_tensor(poses)[:n]


class TEMTrainer:
    """Trains TEM's source model (Phase I then Phase II) and adapts heads (Algorithm 1)."""

    def __init__(self, protocol: Protocol, progress: bool = True) -> None:
        self.protocol = protocol
        self.progress = progress

    def train_source(
        self,
        observations: torch.Tensor,
        transitions: object,
        looks: torch.Tensor | None = None,
        localiser_looks: torch.Tensor | None = None,
    ) -> TEM:
        """Phase I then II. A look-conditioned core (``model.look_dim``) follows phase I on the
        source (unless ``family_start: scratch``) with the family pass over the pose-paired
        frames ``looks`` (M, N, S, S, 3) (the source's observations alone when there is none),
        and its source head is the one it makes for the source's first frames. An edge
        localiser trains on ``localiser_looks`` (L, N', S, S, 3) (default: ``looks``;
        ``EnvironmentFamily.localiser_frames``)."""
        p = self.protocol
        seed_torch(seed_for("tem_init", p.seed))
        model = TEM.build(p.model, len(ACTIONS), p.data.frame_size).to(resolve_device(p.device))
        phase1, phase2 = seed_for("phase1", p.seed), seed_for("phase2", p.seed)
        cfg1 = p.training.phase1
        if model.core.looks is None or cfg1.family_start == "source":
            train_phase1(model, observations, cfg1, seed=phase1, progress=self.progress)
        if model.core.looks is not None:
            frames = looks if looks is not None else torch.as_tensor(observations)[None]
            if cfg1.family_start == "source":
                start_family(model)
            if cfg1.align_epochs > 0 and looks is not None:
                train_family_alignment(
                    model,
                    frames,
                    cfg1,
                    seed=seed_for("phase1_align", p.seed),
                    progress=self.progress,
                )
            family_cfg = dataclasses.replace(
                p.training.phase1, epochs=p.training.phase1.family_epochs
            )
            train_family_phase1(
                model,
                frames,
                family_cfg,
                seed=seed_for("phase1_family", p.seed),
                progress=self.progress,
                poses=_family_poses(transitions, frames.shape[1]) if looks is not None else None,
            )
            if model.core.localiser is not None:
                pairs = frames if localiser_looks is None else localiser_looks
                train_localiser(
                    model,
                    pairs,
                    cfg1,
                    seed=seed_for("phase1_localiser", p.seed),
                    progress=self.progress,
                    depth=self._depth(transitions, pairs.shape[1]),
                )
            device = next(model.parameters()).device
            source = torch.as_tensor(observations)[:LOOK_FRAMES].to(device)
            model.head = model.look_head(to_float(source))
        train_phase2(
            model,
            transitions,
            p.training.phase2,
            seed=phase2,
            progress=self.progress,
            context=p.phase2_context,
        )
        return model.cpu().eval()

    def _depth(self, transitions: object, n: int) -> torch.Tensor | None:
        """The depth targets of D_T's first ``n`` poses for the localiser's geometry term
        (``localiser_depth`` > 0), rendered again from the source's scenario; else None."""
        if self.protocol.training.phase1.localiser_depth <= 0:
            return None
        if not isinstance(transitions, Transitions):
            raise DatasetError(
                "training.phase1.localiser_depth: the depth term replays the source's D_T, "
                f"which needs its transitions (got {type(transitions).__name__})"
            )
        return depth_target(replay_depth(self.protocol.source, transitions, n))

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
            first_observations(target_transitions, p.adapt.target_observations),
            p.adapt,
            kl_weight=p.training.phase1.kl_weight,
            free_nats=p.training.phase1.free_nats,
            seed=seed_for("adapt", p.seed, step=step),
            progress=self.progress,
            target_transitions=target_transitions,
        )


class OhTrainer:
    """The Oh et al. baseline: trained on the source, fine-tuned along the sequence."""

    def __init__(self, protocol: Protocol, progress: bool = True) -> None:
        self.protocol = protocol
        self.progress = progress

    def new(self, seed: int) -> OhModel:
        seed_torch(seed)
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
