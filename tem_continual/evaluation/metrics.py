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

Context (``evaluation.context: C``): a model first sees C observed frames with the C - 1
actions between them (o_{-C+1} .. o_0), then predicts K steps; a trajectory of T steps gives
K = T - C + 1. C = 1 is the paper's protocol. TEM's unroll (``pixel`` or ``latent``) is an
argument of every function here, handed to ``predict``.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
import torch
from torch.nn import functional as F

from tem_continual.errors import TemContinualError
from tem_continual.typed import JsonObject


class Predicts(Protocol):
    def predict(
        self, obs: Any, actions: Any, *, unroll: str = "pixel", context_actions: Any = None
    ) -> np.ndarray: ...


class CopyLastFrame:
    """Predicts the last frame it was given, o_0 (the last context frame), at every step."""

    def predict(
        self, obs: Any, actions: Any, *, unroll: str = "pixel", context_actions: Any = None
    ) -> np.ndarray:
        o = np.asarray(obs)
        if context_actions is not None:
            o = o[..., -1, :, :, :]
        a = np.asarray(actions)
        k = a.shape[-1]
        return np.repeat(o[..., None, :, :, :], k, axis=-4)


class MeanImage:
    """Predicts the mean training image at every step, whatever the input."""

    def __init__(self, observations: Any) -> None:
        frames = torch.as_tensor(np.asarray(observations))
        self.image = frames.to(torch.float64).mean(dim=0).round().to(torch.uint8).numpy()

    def predict(
        self, obs: Any, actions: Any, *, unroll: str = "pixel", context_actions: Any = None
    ) -> np.ndarray:
        o = np.asarray(obs)
        if context_actions is not None:
            o = o[..., -1, :, :, :]
        k = np.asarray(actions).shape[-1]
        shape = (*o.shape[:-3], k, *self.image.shape)
        return np.broadcast_to(self.image, shape).copy()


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


def split_context(frames: Any, actions: Any, context: int = 1) -> tuple[np.ndarray, ...]:
    """Trajectories frames (N, T+1, S, S, 3), actions (N, T) -> (context frames (N, C, ...),
    context actions (N, C - 1), actions to predict along (N, K), true frames (N, K, ...)) with
    K = T - C + 1. Raises when the trajectories are too short for the context."""
    f = np.asarray(frames)
    a = np.asarray(actions)
    if f.ndim != 5 or a.ndim != 2 or f.shape[0] != a.shape[0] or f.shape[1] != a.shape[1] + 1:
        raise TemContinualError(
            f"trajectories: expected frames (N, K+1, S, S, 3) and actions (N, K), got "
            f"{f.shape} and {a.shape}"
        )
    if context < 1 or a.shape[1] - context + 1 < 1:
        raise TemContinualError(
            f"trajectories of {a.shape[1]} steps are too short for evaluation.context "
            f"{context}: they need at least context + 1 frames (horizon + context - 1 steps); "
            "collect longer test trajectories"
        )
    c = context
    return f[:, :c], a[:, : c - 1], a[:, c - 1 :], f[:, c:]


def unroll_predictions(
    model: Predicts,
    frames: Any,
    actions: Any,
    batch_size: int = 16,
    *,
    unroll: str = "pixel",
    context: int = 1,
) -> np.ndarray:
    """The model's K-step unroll after each trajectory's C context frames: frames (N, T+1, S, S,
    3) uint8, actions (N, T) -> predictions (N, K, S, S, 3) uint8 with K = T - C + 1. Only the
    context is given; each prediction is fed back."""
    ctx, past, future, _ = split_context(frames, actions, context)
    out = []
    for i in range(0, len(ctx), batch_size):
        rows = slice(i, i + batch_size)
        if context == 1:
            pred = model.predict(ctx[rows, 0], future[rows], unroll=unroll)
        else:
            pred = model.predict(ctx[rows], future[rows], unroll=unroll, context_actions=past[rows])
        out.append(np.asarray(pred))
    return np.concatenate(out)


def k_step_errors(
    model: Predicts, frames: Any, actions: Any, unroll: str = "pixel", context: int = 1
) -> JsonObject:
    """K-step prediction error along test trajectories, per step k = 1..K.

    Returns ``{"mse": [K floats], "psnr": [...], "ssim": [...], "mean_mse": float}``, each
    averaged over the trajectories; ``unroll`` picks TEM's unroll (``pixel`` or ``latent``),
    ``context`` the observed frames before the first prediction.
    """
    pred = unroll_predictions(model, frames, actions, unroll=unroll, context=context)
    truth = split_context(frames, actions, context)[3]
    n, k = pred.shape[:2]
    scores = frame_scores(pred, truth)
    out: JsonObject = {
        name: [float(v) for v in s.view(n, k).mean(dim=0)] for name, s in scores.items()
    }
    out["mean_mse"] = float(np.mean(out["mse"])) if k else 0.0
    return out


def one_step_errors(
    model: Predicts,
    obs: Any,
    actions: Any,
    next_obs: Any,
    unroll: str = "pixel",
    batch_size: int = 64,
    context_actions: Any = None,
) -> dict[str, float]:
    """One-step error over transitions: obs (N, S, S, 3), actions (N,), next_obs -> mean scores.

    With ``context_actions`` (N, C - 1), obs holds each transition's C context frames
    (N, C, S, S, 3), the last being o_t."""
    o = np.asarray(obs)
    a = np.asarray(actions).reshape(-1, 1)
    past = None if context_actions is None else np.asarray(context_actions)
    preds = []
    for i in range(0, len(o), batch_size):
        rows = slice(i, i + batch_size)
        kw: dict[str, object] = {"unroll": unroll}
        if past is not None:
            kw["context_actions"] = past[rows]
        preds.append(np.asarray(model.predict(o[rows], a[rows], **kw))[:, 0])
    pred = np.concatenate(preds)
    return {name: float(s.mean()) for name, s in frame_scores(pred, next_obs).items()}


def trajectory_contexts(
    frames: Any, actions: Any, context: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every transition (o_t, a_t, o_{t+1}) of trajectories with its C context frames, for
    t >= C - 1: (contexts (M, C, ...), context actions (M, C - 1), a_t (M,), o_{t+1} (M, ...))."""
    f = np.asarray(frames)
    a = np.asarray(actions)
    split_context(f, a, context)
    c, steps = context, a.shape[1]
    ctx = np.stack([f[:, t - c + 1 : t + 1] for t in range(c - 1, steps)], axis=1)
    past = np.stack([a[:, t - c + 1 : t] for t in range(c - 1, steps)], axis=1)
    return (
        ctx.reshape(-1, *ctx.shape[2:]),
        past.reshape(-1, c - 1),
        a[:, c - 1 :].reshape(-1),
        f[:, c:].reshape(-1, *f.shape[2:]),
    )


def context_one_step_errors(
    model: Predicts, frames: Any, actions: Any, unroll: str = "pixel", context: int = 1
) -> dict[str, float]:
    """One-step error over every transition of test trajectories after C context frames
    (C = 1: every transition, from its own frame only)."""
    if context == 1:
        obs, acts, nxt = trajectory_transitions(frames, actions)
        return one_step_errors(model, obs, acts, nxt, unroll)
    if getattr(model, "slides_context", False):  # the windows share their warm-up's work
        f = np.asarray(frames)
        pred = model.one_step_windows(f, actions, context)
        truth = f[:, context:].reshape(-1, *f.shape[2:])
        return {name: float(s.mean()) for name, s in frame_scores(pred, truth).items()}
    ctx, past, acts, nxt = trajectory_contexts(frames, actions, context)
    return one_step_errors(model, ctx, acts, nxt, unroll, context_actions=past)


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
    models: dict[str, tuple[Predicts, str]],
    frames: Any,
    actions: Any,
    training_observations: Any,
    context: int = 1,
) -> JsonObject:
    """Score each named (model, unroll) and the two trivial predictors on test trajectories,
    after ``context`` observed frames.

    Returns ``{"horizon": K, "trajectories": N, "context": C, "models": {name: {"k_step": ...,
    "one_step": ...}}, "ratios": {name: {"mean_mse_to_copy_last": ...,
    "mean_mse_to_mean_image": ..., "max_step_ratio_to_copy_last": ..., "one_step_to_copy_last":
    ..., "mse_to_copy_last": [K], "mse_to_mean_image": [K]}}}``.
    """
    everyone: dict[str, tuple[Predicts, str]] = {
        **models,
        "copy_last_frame": (CopyLastFrame(), "pixel"),
        "mean_image": (MeanImage(training_observations), "pixel"),
    }
    results = {}
    for name, (model, unroll) in everyone.items():
        results[name] = {
            "k_step": k_step_errors(model, frames, actions, unroll, context),
            "one_step": context_one_step_errors(model, frames, actions, unroll, context),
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
            "mse_to_copy_last": step_ratios(mine["mse"], copy_last["mse"]),
            "mse_to_mean_image": step_ratios(mine["mse"], mean_image["mse"]),
        }
    f = np.asarray(frames)
    return {
        "metric": "mean squared error per pixel, pixels in [0, 1]",
        "horizon": int(f.shape[1] - context),
        "context": int(context),
        "trajectories": int(f.shape[0]),
        "models": results,
        "ratios": ratios,
    }


def step_ratios(mine: list[float], reference: list[float]) -> list[float]:
    """Per step k: my MSE over the reference predictor's."""
    return [m / max(r, 1e-12) for m, r in zip(mine, reference, strict=True)]


KS = (1, 10, 30, 50)


def kstep_table(
    curves: dict[str, JsonObject],
    ks: tuple[int, ...] = KS,
    copy_last: str = "copy_last_frame",
    mean_image: str = "mean_image",
) -> list[JsonObject]:
    """Rows of the k = 1 / 10 / 30 / 50 table: per model and each k within its horizon, MSE,
    PSNR, SSIM and the MSE ratios to the copy-last and mean-image predictors.

    ``curves`` maps a model's name to its K-step scores (``{"mse": [...], "psnr": [...],
    "ssim": [...]}``, as :func:`k_step_errors` returns, or ``{"k_step": {...}}`` as
    :func:`evaluate` does); the two references are looked up by name when present."""

    def curve(entry: JsonObject) -> JsonObject:
        return entry.get("k_step", entry)

    refs = {
        "to_copy_last": curve(curves[copy_last])["mse"] if copy_last in curves else None,
        "to_mean_image": curve(curves[mean_image])["mse"] if mean_image in curves else None,
    }
    rows = []
    for name, entry in curves.items():
        c = curve(entry)
        for k in ks:
            if k > len(c["mse"]):
                continue
            row: JsonObject = {"model": name, "k": k, "mse": c["mse"][k - 1]}
            row["psnr"] = c["psnr"][k - 1] if "psnr" in c else None
            row["ssim"] = c["ssim"][k - 1] if "ssim" in c else None
            for key, ref in refs.items():
                row[key] = c["mse"][k - 1] / max(ref[k - 1], 1e-12) if ref else None
            rows.append(row)
    return rows


def kstep_markdown(rows: list[JsonObject]) -> str:
    """The rows of :func:`kstep_table` as a plain-text table."""
    lines = [
        f"{'model':<16} {'k':>3} {'MSE':>8} {'PSNR dB':>8} {'SSIM':>6} {'/copy':>6} {'/mean':>6}"
    ]
    for r in rows:

        def num(v: Any, fmt: str) -> str:
            return format(v, fmt) if v is not None else "-"

        lines.append(
            f"{r['model']:<16} {r['k']:>3} {r['mse']:>8.5f} {num(r['psnr'], '8.2f'):>8} "
            f"{num(r['ssim'], '6.3f'):>6} {num(r['to_copy_last'], '6.3f'):>6} "
            f"{num(r['to_mean_image'], '6.3f'):>6}"
        )
    return "\n".join(lines)
