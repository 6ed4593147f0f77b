"""Evaluation: K-step and one-step prediction error, PSNR, SSIM, trivial predictors, figures."""

from tem_continual.evaluation.metrics import (
    CopyLastFrame,
    MeanImage,
    evaluate,
    k_step_errors,
    kstep_table,
    one_step_errors,
    unroll_predictions,
)

__all__ = [
    "CopyLastFrame",
    "MeanImage",
    "evaluate",
    "k_step_errors",
    "kstep_table",
    "one_step_errors",
    "unroll_predictions",
]
