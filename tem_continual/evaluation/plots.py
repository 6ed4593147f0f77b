"""Figures: the error-step curves (paper Fig. 8a, with the trivial lines) and trajectory strips
(Fig. 8b: ground truth over each model's prediction). matplotlib with the Agg backend."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

TRIVIAL = ("copy_last_frame", "mean_image")
COLOURS = {
    "tem": "tab:blue",
    "tem_latent": "tab:orange",
    "oh": "tab:green",
    "copy_last_frame": "tab:red",
    "mean_image": "tab:purple",
}


def save_figure(fig: Any, path: str | Path) -> Path:
    """Write a laid-out matplotlib figure to ``path`` (its folder made) and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def error_curves_png(
    scores: dict[str, Any], path: str | Path, title: str = "", metric: str = "mse"
) -> Path:
    """Plot per-step errors of every model in ``scores["models"]`` (the output of
    :func:`~tem_continual.evaluation.metrics.evaluate`); trivial predictors dashed."""
    path = Path(path)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    for name, res in scores["models"].items():
        values = res["k_step"][metric]
        steps = np.arange(1, len(values) + 1)
        style = {"linestyle": "--", "linewidth": 1.2} if name in TRIVIAL else {"linewidth": 2}
        if name in COLOURS:
            style["color"] = COLOURS[name]
        ax.plot(steps, values, label=name.replace("_", " "), **style)
    ax.set_xlabel("prediction step k")
    ylabel = {"mse": "MSE per pixel (pixels in [0, 1])", "psnr": "PSNR (dB)", "ssim": "SSIM"}
    ax.set_ylabel(ylabel.get(metric, metric))
    ax.set_title(title or f"{scores['horizon']}-step prediction error")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)


def trajectory_strip_png(
    truth: np.ndarray,
    predictions: dict[str, np.ndarray],
    path: str | Path,
    steps: int = 10,
    trajectories: int = 3,
) -> Path:
    """A grid per trajectory: the ground truth o_1..o_n on top, each model's prediction below.

    ``truth`` (N, K+1, S, S, 3) uint8 with o_0 first; ``predictions`` name -> (N, K, S, S, 3).
    Column 0 shows o_0 (the only frame the models were given).
    """
    path = Path(path)
    n = min(trajectories, truth.shape[0])
    k = min(steps, truth.shape[1] - 1)
    rows = [("ground truth", truth[:, : k + 1])]
    for name, pred in predictions.items():
        rows.append((name, np.concatenate([truth[:, :1], pred[:, :k]], axis=1)))
    fig, axes = plt.subplots(
        n * len(rows),
        k + 1,
        figsize=(1.0 * (k + 1), 1.0 * n * len(rows) + 0.4),
        dpi=100,
        squeeze=False,
    )
    for t in range(n):
        for r, (name, frames) in enumerate(rows):
            for c in range(k + 1):
                ax = axes[t * len(rows) + r, c]
                ax.imshow(frames[t, c], interpolation="nearest")
                ax.set_xticks([])
                ax.set_yticks([])
                if t == 0 and r == 0:
                    ax.set_title("o_0" if c == 0 else f"k={c}", fontsize=7)
                if c == 0:
                    ax.set_ylabel(f"#{t} {name}" if r == 0 else name, fontsize=6)
    fig.tight_layout(pad=0.2, h_pad=0.1, w_pad=0.1)
    return save_figure(fig, path)
