"""Prediction error (paper section IV-C): K-step unrolls, one-step error, trivial predictors.

Every score goes through a model's ``predict`` call (uint8 frames in, uint8 frames out), as a
user's would. The K-step error unrolls from o_0 along the test trajectory's actions, each
predicted frame fed back as the next input (``predict`` does that; it is never given o_1..o_K).

Normalisation: **mean squared error per pixel, with pixels in [0, 1]**, averaged over the three
channels, the pixels and the test trajectories, per step k = 1..K. PSNR (dB, peak 1) and SSIM
(11x11 gaussian window, σ = 1.5, per channel, valid region) are computed per frame and
averaged the same way. Everything returned is plain floats and lists, ready for JSON.

Two trivial predictors are scored beside the models: :class:`CopyLastFrame` (predicts o_0 at
every step, the last frame it was given) and :class:`MeanImage` (the mean training image).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any, Protocol

import numpy as np
import torch
from torch.nn import functional as F

from tem_continual.errors import TemContinualError


class Predicts(Protocol):
    def predict(self, obs: Any, actions: Any) -> np.ndarray: ...


class CopyLastFrame:
    """Predicts the last frame it was given, o_0, at every step."""

    def predict(self, obs: Any, actions: Any) -> np.ndarray:
        o = np.asarray(obs)
        a = np.asarray(actions)
        k = a.shape[-1]
        return np.repeat(o[..., None, :, :, :], k, axis=-4)


class MeanImage:
    """Predicts the mean training image at every step, whatever the input."""

    def __init__(self, observations: Any) -> None:
        frames = torch.as_tensor(np.asarray(observations))
        self.image = frames.to(torch.float64).mean(dim=0).round().to(torch.uint8).numpy()

    def predict(self, obs: Any, actions: Any) -> np.ndarray:
        o = np.asarray(obs)
        k = np.asarray(actions).shape[-1]
        shape = (*o.shape[:-3], k, *self.image.shape)
        return np.broadcast_to(self.image, shape).copy()


@contextlib.contextmanager
def unroll_as(model: Any, mode: str | None) -> Iterator[None]:
    """For TEM, score with the ``pixel`` (the paper's) or ``latent`` unroll; no-op otherwise."""
    if mode is None or not isinstance(getattr(model, "unroll", None), str):
        yield
        return
    old = model.unroll
    model.unroll = mode
    try:
        yield
    finally:
        model.unroll = old


def _float(frames: Any) -> torch.Tensor:
    """uint8 (..., H, W, 3) -> float64 (N, 3, H, W) in [0, 1], leading dims flattened."""
    t = torch.as_tensor(np.asarray(frames))
    if t.dtype != torch.uint8:
        raise TemContinualError(f"expected uint8 frames, got {t.dtype}")
    return t.reshape(-1, *t.shape[-3:]).movedim(-1, 1).to(torch.float64) / 255.0


def mse_per_frame(pred: Any, truth: Any) -> torch.Tensor:
    """MSE per pixel in [0, 1] of each frame; uint8 (..., H, W, 3) -> (N,)."""
    return (_float(pred) - _float(truth)).pow(2).flatten(1).mean(dim=1)


def psnr_per_frame(pred: Any, truth: Any) -> torch.Tensor:
    """PSNR in dB (peak 1) of each frame; identical frames are capped at 100 dB."""
    mse = mse_per_frame(pred, truth)
    return (10.0 * torch.log10(1.0 / mse.clamp(min=1e-10))).clamp(max=100.0)


def _gaussian_1d(size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float32) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


def ssim_per_frame(
    pred: Any, truth: Any, window: int = 11, sigma: float = 1.5, batch_size: int = 256
) -> torch.Tensor:
    """SSIM (Wang et al. 2004) of each frame: gaussian window, per channel, mean over the valid
    region and the channels, pixels in [0, 1] (C1 = 0.01², C2 = 0.03²). The gaussian is applied
    as two 1-d passes (it is separable), in float32."""
    x_all, y_all = _float(pred).float(), _float(truth).float()
    size = min(window, x_all.shape[-1], x_all.shape[-2])
    g = _gaussian_1d(size, sigma)
    c1, c2 = 0.01**2, 0.03**2
    out = []
    for i in range(0, len(x_all), batch_size):
        x, y = x_all[i : i + batch_size], y_all[i : i + batch_size]
        maps = torch.cat([x, y, x * x, y * y, x * y], dim=1)  # (B, 15, H, W)
        ch = maps.shape[1]
        maps = F.conv2d(maps, g.view(1, 1, 1, size).expand(ch, 1, 1, size), groups=ch)
        maps = F.conv2d(maps, g.view(1, 1, size, 1).expand(ch, 1, size, 1), groups=ch)
        mx, my, xx, yy, xy = maps.chunk(5, dim=1)
        vx, vy, cxy = xx - mx * mx, yy - my * my, xy - mx * my
        s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
        out.append(s.flatten(1).mean(dim=1).double())
    return torch.cat(out) if out else torch.zeros(0, dtype=torch.float64)


def frame_scores(pred: Any, truth: Any) -> dict[str, torch.Tensor]:
    return {
        "mse": mse_per_frame(pred, truth),
        "psnr": psnr_per_frame(pred, truth),
        "ssim": ssim_per_frame(pred, truth),
    }


def unroll_predictions(
    model: Predicts, frames: Any, actions: Any, batch_size: int = 16
) -> np.ndarray:
    """The model's K-step unroll from each o_0: frames (N, K+1, S, S, 3) uint8, actions (N, K)
    -> predictions (N, K, S, S, 3) uint8. Only o_0 is given; each prediction is fed back."""
    f = np.asarray(frames)
    a = np.asarray(actions)
    if f.ndim != 5 or a.ndim != 2 or f.shape[0] != a.shape[0] or f.shape[1] != a.shape[1] + 1:
        raise TemContinualError(
            f"trajectories: expected frames (N, K+1, S, S, 3) and actions (N, K), got "
            f"{f.shape} and {a.shape}"
        )
    out = [
        np.asarray(model.predict(f[i : i + batch_size, 0], a[i : i + batch_size]))
        for i in range(0, len(f), batch_size)
    ]
    return np.concatenate(out)


def k_step_errors(
    model: Predicts, frames: Any, actions: Any, unroll: str | None = None
) -> dict[str, Any]:
    """K-step prediction error along test trajectories, per step k = 1..K.

    Returns ``{"mse": [K floats], "psnr": [...], "ssim": [...], "mean_mse": float}``, each
    averaged over the trajectories; ``unroll`` picks TEM's unroll (``pixel`` or ``latent``).
    """
    f = np.asarray(frames)
    with unroll_as(model, unroll):
        pred = unroll_predictions(model, f, actions)
    n, k = pred.shape[:2]
    scores = frame_scores(pred, f[:, 1:])
    out: dict[str, Any] = {
        name: [float(v) for v in s.view(n, k).mean(dim=0)] for name, s in scores.items()
    }
    out["mean_mse"] = float(np.mean(out["mse"])) if k else 0.0
    return out


def one_step_errors(
    model: Predicts,
    obs: Any,
    actions: Any,
    next_obs: Any,
    unroll: str | None = None,
    batch_size: int = 64,
) -> dict[str, float]:
    """One-step error over transitions: obs (N, S, S, 3), actions (N,), next_obs -> mean scores."""
    o = np.asarray(obs)
    a = np.asarray(actions).reshape(-1, 1)
    with unroll_as(model, unroll):
        pred = np.concatenate(
            [
                np.asarray(model.predict(o[i : i + batch_size], a[i : i + batch_size]))[:, 0]
                for i in range(0, len(o), batch_size)
            ]
        )
    return {name: float(s.mean()) for name, s in frame_scores(pred, next_obs).items()}


def trajectory_transitions(frames: Any, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every (o_t, a_t, o_{t+1}) of trajectories (N, K+1, ...) as flat arrays."""
    f = np.asarray(frames)
    a = np.asarray(actions)
    return (
        f[:, :-1].reshape(-1, *f.shape[2:]),
        a.reshape(-1),
        f[:, 1:].reshape(-1, *f.shape[2:]),
    )


def evaluate(
    models: dict[str, tuple[Predicts, str | None]],
    frames: Any,
    actions: Any,
    training_observations: Any,
) -> dict[str, Any]:
    """Score each named (model, unroll) and the two trivial predictors on test trajectories.

    Returns ``{"horizon": K, "trajectories": N, "models": {name: {"k_step": ..., "one_step":
    ...}}, "ratios": {name: {"mean_mse_to_copy_last": ..., "mean_mse_to_mean_image": ...,
    "max_step_ratio_to_copy_last": ..., "one_step_to_copy_last": ...}}}``.
    """
    everyone: dict[str, tuple[Predicts, str | None]] = {
        **models,
        "copy_last_frame": (CopyLastFrame(), None),
        "mean_image": (MeanImage(training_observations), None),
    }
    obs, acts, nxt = trajectory_transitions(frames, actions)
    results = {}
    for name, (model, unroll) in everyone.items():
        results[name] = {
            "k_step": k_step_errors(model, frames, actions, unroll),
            "one_step": one_step_errors(model, obs, acts, nxt, unroll),
        }
    copy_last = results["copy_last_frame"]["k_step"]
    mean_image = results["mean_image"]["k_step"]
    ratios = {}
    for name in models:
        mine = results[name]["k_step"]
        ratios[name] = {
            "mean_mse_to_copy_last": mine["mean_mse"] / max(copy_last["mean_mse"], 1e-12),
            "mean_mse_to_mean_image": mine["mean_mse"] / max(mean_image["mean_mse"], 1e-12),
            "max_step_ratio_to_copy_last": max(
                m / max(c, 1e-12) for m, c in zip(mine["mse"], copy_last["mse"], strict=True)
            ),
            "one_step_to_copy_last": results[name]["one_step"]["mse"]
            / max(results["copy_last_frame"]["one_step"]["mse"], 1e-12),
        }
    f = np.asarray(frames)
    return {
        "metric": "mean squared error per pixel, pixels in [0, 1]",
        "horizon": int(f.shape[1] - 1),
        "trajectories": int(f.shape[0]),
        "models": results,
        "ratios": ratios,
    }
