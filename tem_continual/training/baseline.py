"""Training the Oh et al. 2015 baseline: the multi-step curriculum and sequential fine-tuning.

Each stage of the curriculum trains a k-step objective (k = 1, then 3, then 5 in the original):
from o_t the model predicts ô_{t+1}, feeds ô_{t+1} (not o_{t+1}) back in, and so on for k steps,
backpropagating through its own predictions; the loss is ||ô_{t+j} - o_{t+j}||² summed over the
pixels and averaged over the k steps and the batch. Windows of k consecutive transitions are cut
from D_T by :mod:`tem_continual.training.windows`.

``finetune`` is the same curriculum started from an already trained model: the continual runner
calls it to carry the baseline from one environment to the next (the paper's sequential
fine-tuning, which forgets).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from tem_continual.device import model_device
from tem_continual.models.abstractor import reconstruction_error
from tem_continual.models.base import to_float
from tem_continual.models.oh import OhModel
from tem_continual.protocol import BaselineConfig, CurriculumStage
from tem_continual.seeds import seed_for
from tem_continual.training.loop import History, LossFn, Terms, cycled, train
from tem_continual.training.windows import (
    Windows,
    as_windows,
    windows_from_trajectories,
    windows_from_transitions,
)

__all__ = [
    "Windows",
    "finetune",
    "multistep_loss",
    "multistep_loss_fn",
    "run_curriculum",
    "train_oh",
    "windows_from_trajectories",
    "windows_from_transitions",
]


def multistep_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean over batch and steps of ||ô_{t+j} - o_{t+j}||²; pred, target (B, k, 3, S, S)."""
    return reconstruction_error(pred.flatten(0, 1), target.flatten(0, 1)).mean()


def multistep_loss_fn(model: OhModel, windows: Windows) -> LossFn:
    """The minibatch loss of a k-step stage: unroll from o_t feeding predictions back.

    With ``history`` h > 1 the windows hold h - 1 more steps: the first h frames are the
    stacked input, the last k the targets."""
    h = model.history
    device = model_device(model)

    def loss_fn(idx: torch.Tensor) -> tuple[torch.Tensor, Terms]:
        frames = to_float(windows.pool[windows.index[idx]].to(device))
        x0 = model.stack(frames[:, :h]).contiguous()
        target = frames[:, h:].contiguous()
        pred = model.multistep(x0, windows.actions[idx, h - 1 :].to(device))
        loss = multistep_loss(pred, target)
        return loss, {"mse": loss.detach() / target[0, 0].numel()}

    return loss_fn


def run_curriculum(
    model: OhModel,
    data: Any,
    stages: Sequence[CurriculumStage],
    *,
    seed: int = 0,
    progress: bool = True,
    desc: str = "oh",
    samples_per_epoch: int = 0,
) -> list[History]:
    """Train ``model`` in place through ``stages``; ``data`` is Transitions or Trajectories.

    An epoch draws ``max(len(windows), samples_per_epoch)`` windows, cycling through small
    data, so a model fine-tuned on 10 transitions gets as many updates as one on 5000 (the same
    rule as the TEM dynamics head; a small budget must not mean a small amount of training).
    """
    histories = []
    model.train()
    for i, stage in enumerate(stages):
        windows = as_windows(data, stage.steps + model.history - 1)
        # len(windows) is never 0: as_windows refuses data without a k-step window
        loss_fn, per_epoch = cycled(
            multistep_loss_fn(model, windows), len(windows), samples_per_epoch
        )
        histories.append(
            train(
                loss_fn,
                list(model.parameters()),
                per_epoch,
                epochs=stage.epochs,
                batch_size=stage.batch_size,
                lr=stage.lr,
                schedule=stage.schedule,
                seed=seed_for("curriculum_stage", seed, stage=i),
                model=model,
                desc=f"{desc} {stage.steps}-step",
                progress=progress,
            )
        )
    model.eval()
    return histories


def train_oh(
    model: OhModel, data: Any, cfg: BaselineConfig, *, seed: int = 0, progress: bool = True
) -> list[History]:
    """The Oh et al. curriculum (``cfg.curriculum``) on one environment's D_T, in place."""
    return run_curriculum(model, data, cfg.curriculum, seed=seed, progress=progress)


def finetune(
    model: OhModel,
    data: Any,
    cfg: BaselineConfig | Sequence[CurriculumStage],
    *,
    seed: int = 0,
    progress: bool = True,
    samples_per_epoch: int = 0,
) -> list[History]:
    """Fine-tune a trained baseline on a new environment's D_T (Transitions, Trajectories or
    Windows), in place, with ``cfg.finetune_stages`` (or the stages given)."""
    stages = cfg.finetune_stages if isinstance(cfg, BaselineConfig) else list(cfg)
    return run_curriculum(
        model,
        data,
        stages,
        seed=seed,
        progress=progress,
        desc="oh finetune",
        samples_per_epoch=samples_per_epoch,
    )
