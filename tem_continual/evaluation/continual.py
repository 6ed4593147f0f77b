"""The scorer of continual prediction (paper section IV-F, Fig. 11).

After each step of the sequence every environment seen so far is re-tested on its own test
trajectories. :func:`score` is the one scorer every caller uses (the runner, the adaptation
sweep, the benchmarks): one model on one environment gives an :class:`EnvScore` (its K-step
curve in MSE per pixel in [0, 1], PSNR and SSIM, its one-step error over the test transitions
and a sha256 of its predicted frames, so "bit-identical after later adaptations" is checked,
not assumed). :func:`references` scores the predictors a target is measured against.
``forgetting`` turns the one-step matrix into per-environment forgetting: error after the last
step minus error right after learning that environment.
"""

from __future__ import annotations

import hashlib
from typing import Any, Literal

import numpy as np

from tem_continual.evaluation.metrics import (
    CopyLastFrame,
    MeanImage,
    Predicts,
    context_one_step_errors,
    frame_scores,
    split_context,
    unroll_predictions,
)
from tem_continual.evaluation.records import EnvScore, References, StepRecord

Scored = Literal["tem", "finetuned"]


def score(
    model: Predicts, frames: Any, actions: Any, unroll: str = "pixel", context: int = 1
) -> EnvScore:
    """Score ``model`` on test trajectories after ``context`` observed frames: K-step curves,
    one-step error, prediction hash."""
    f = np.asarray(frames)
    a = np.asarray(actions)
    pred = unroll_predictions(model, f, a, unroll=unroll, context=context)
    n, k = pred.shape[:2]
    scores = frame_scores(pred, split_context(f, a, context)[3])
    curves = {name: [float(v) for v in s.view(n, k).mean(dim=0)] for name, s in scores.items()}
    one = context_one_step_errors(model, f, a, unroll, context)
    return EnvScore(
        kstep=curves["mse"],
        kstep_psnr=curves["psnr"],
        kstep_ssim=curves["ssim"],
        one_step=one["mse"],
        one_step_psnr=one["psnr"],
        one_step_ssim=one["ssim"],
        mean_kstep=float(np.mean(curves["mse"])) if k else 0.0,
        predictions_sha256=hashlib.sha256(np.ascontiguousarray(pred).tobytes()).hexdigest(),
    )


def score_copy_last(frames: Any, actions: Any, context: int = 1) -> EnvScore:
    return score(CopyLastFrame(), frames, actions, context=context)


def references(
    frames: Any,
    actions: Any,
    oh_full: Predicts,
    oh_unadapted: Predicts,
    context: int = 1,
    training_observations: Any = None,
) -> References:
    """A target's references: copy-last, the Oh model trained on it, the unadapted source Oh,
    and, given the environment's D_T frames, their mean image."""
    mean = None
    if training_observations is not None:
        mean = score(MeanImage(training_observations), frames, actions, context=context)
    return References(
        copy_last=score_copy_last(frames, actions, context),
        oh_full=score(oh_full, frames, actions, context=context),
        oh_unadapted=score(oh_unadapted, frames, actions, context=context),
        mean_image=mean,
    )


def _score_of(step: StepRecord, model: Scored, env: str) -> EnvScore:
    scores = step.scored
    return (scores.tem if model == "tem" else scores.finetuned)[env]


def one_step_matrix(steps: list[StepRecord], envs: list[str], model: Scored) -> list[list[Any]]:
    """M[i][j] = one-step error of ``model`` on env j after step i; None where j > i."""
    return [
        [_score_of(step, model, env).one_step if j <= i else None for j, env in enumerate(envs)]
        for i, step in enumerate(steps)
    ]


def forgetting(matrix: list[list[Any]], envs: list[str]) -> dict[str, float]:
    """Per env j: M[last][j] - M[j][j] (positive = worse now than right after learning it)."""
    last = len(matrix) - 1
    return {env: float(matrix[last][j] - matrix[j][j]) for j, env in enumerate(envs) if j <= last}


def bit_identical(steps: list[StepRecord], envs: list[str], model: Scored) -> dict[str, bool]:
    """Per env: were the model's predictions on it identical after every later step?"""
    out = {}
    for j, env in enumerate(envs[: len(steps)]):
        hashes = {_score_of(steps[i], model, env).predictions_sha256 for i in range(j, len(steps))}
        out[env] = len(hashes) == 1
    return out
