"""TEM's two training phases (paper section II-B), both run by the one loop in ``loop.py``.

Phase I (eq. 4) trains the abstractor alone on D_O:
    L_abs = 1/|D_O| Σ ||ô - o||² + w_KL · max(D_KL(f(z|o) || N(0, I)), free_nats)
with ô decoded from a reparameterised sample z; w_KL = 1 and free_nats = 0 is eq. 4 as printed.

Phase II (eq. 5-7) freezes the abstractor and trains the predictor on D_T:
    L_pred = L_latent + β L_raw,  L_latent = ||ẑ_{t+1} - z_{t+1}||²,  L_raw = ||ô_{t+1} - o_{t+1}||²
with z the posterior means of the frozen encoder and ô_{t+1} = G_X(ẑ_{t+1}) decoded by the frozen
decoder, through which L_raw's gradient flows to the predictor. With ``unroll = k > 1`` the
predictor is unrolled k steps in latent space along windows of consecutive transitions; L_latent
is averaged over the k steps and L_raw over steps 1 and k.

Training for long rollouts (all off by default, which is the paper's recipe): the state is first
warmed on ``context`` true latents (a recurrent core runs h over them; a Markov one uses the
last), optionally with Gaussian noise on them (GameNGen's augmentation); the unroll then feeds
the predictor its own predictions (``feed: own``, Chiappa et al. 2017) or the true latents
(``teacher``), optionally through pixels (decode, quantise with a straight-through gradient,
encode), and its length can grow from ``unroll`` to ``unroll_max`` over the first half of the
updates.

Squared errors are summed over an image's pixels and channels (and over latent dimensions) and
averaged over samples; the logged ``*_mse`` terms are the same errors per pixel, in [0, 1] units.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from tem_continual.device import model_device
from tem_continual.errors import DatasetError
from tem_continual.models.abstractor import kl_to_standard_normal, reconstruction_error
from tem_continual.models.base import quantize, to_float
from tem_continual.models.tem import TEM
from tem_continual.protocol import Phase1Config, Phase2Config
from tem_continual.training.loop import History, LossFn, Terms, current_update, cycled, train
from tem_continual.training.pose import train_pose_core
from tem_continual.training.windows import Windows, as_tensor, as_windows


def abstractor_loss(
    o: torch.Tensor,
    recon: torch.Tensor,
    mean: torch.Tensor,
    logvar: torch.Tensor,
    kl_weight: float = 1.0,
    free_nats: float = 0.0,
) -> tuple[torch.Tensor, Terms]:
    """L_abs of eq. 4 on a batch: mean over samples of ||ô - o||² + w · max(KL, free_nats)."""
    rec = reconstruction_error(recon, o)
    kl = kl_to_standard_normal(mean, logvar)
    loss = (rec + kl_weight * kl.clamp(min=free_nats)).mean()
    pixels = o[0].numel()
    return loss, {"recon_mse": rec.detach().mean() / pixels, "kl": kl.detach().mean()}


def predictor_loss(
    z_hat: torch.Tensor,
    z_next: torch.Tensor,
    o_hat: torch.Tensor,
    o_next: torch.Tensor,
    beta: float,
) -> tuple[torch.Tensor, Terms]:
    """L_pred of eq. 7 on a batch: mean ||ẑ - z||² (eq. 5) + β mean ||ô - o||² (eq. 6)."""
    latent = (z_hat - z_next).pow(2).sum(dim=1).mean()
    raw = reconstruction_error(o_hat, o_next).mean()
    loss = latent + beta * raw
    return loss, {
        "latent": latent.detach(),
        "raw_mse": raw.detach() / o_next[0].numel(),
    }


def abstractor_parameters(model: TEM) -> list[torch.nn.Parameter]:
    """f_X, g_X (the head) and f_S, g_S (the shared encoder and decoder): what phase I trains."""
    return [
        *model.head.parameters(),
        *model.core.encoder.parameters(),
        *model.core.decoder.parameters(),
    ]


def phase1_loss_fn(model: TEM, frames: torch.Tensor, cfg: Phase1Config) -> LossFn:
    """The minibatch loss of phase I over uint8 frames (M, S, S, 3): eq. 4 on a reparameterised
    sample z = mean + σ ε."""

    device = model_device(model)

    def loss_fn(idx: torch.Tensor) -> tuple[torch.Tensor, Terms]:
        o = to_float(frames[idx].to(device))
        mean, logvar = model.posterior(o)
        z = mean + torch.randn_like(mean) * (0.5 * logvar).exp()
        return abstractor_loss(o, model.decode(z), mean, logvar, cfg.kl_weight, cfg.free_nats)

    return loss_fn


def train_phase1(
    model: TEM,
    observations: Any,
    cfg: Phase1Config,
    *,
    seed: int = 0,
    progress: bool = True,
    desc: str = "phase I (abstractor)",
) -> History:
    """Phase I: train the abstractor on D_O, observations (M, S, S, 3) uint8 (eq. 4)."""
    frames = as_tensor(observations)
    model.train()
    return train(
        phase1_loss_fn(model, frames, cfg),
        abstractor_parameters(model),
        len(frames),
        epochs=cfg.epochs,
        batch_size=cfg.batch_size,
        lr=cfg.lr,
        schedule=cfg.schedule,
        seed=seed,
        model=model,
        desc=desc,
        progress=progress,
    )


@torch.no_grad()
def encode_frames(model: TEM, frames: torch.Tensor, batch_size: int = 256) -> torch.Tensor:
    """Posterior means of uint8 frames (M, S, S, 3) -> (M, d) on the model's device, in chunks."""
    device = model_device(model)
    out = [
        model.encode(to_float(frames[i : i + batch_size].to(device)))
        for i in range(0, len(frames), batch_size)
    ]
    if not out:
        return torch.zeros((0, model.arch.model.latent_dim), device=device)
    return torch.cat(out)


def straight_through_quantize(frame: torch.Tensor) -> torch.Tensor:
    """The uint8-level frame forward, the identity's gradient backward."""
    return frame + (quantize(frame) - frame).detach()


def unroll_schedule(cfg: Phase2Config, total_updates: int):
    """Unroll length per update: ``unroll``, growing linearly to ``unroll_max`` over the first
    half of the ``total_updates``, then held there."""
    start, end = cfg.unroll, cfg.longest_unroll
    ramp = max(1, total_updates // 2)

    def length(update: int) -> int:
        if end == start:
            return start
        return start + round((end - start) * min(1.0, update / ramp))

    return length


def phase2_loss_fn(
    model: TEM,
    windows: Windows,
    latents: torch.Tensor,
    cfg: Phase2Config,
    context: int = 1,
    total_updates: int = 1,
) -> LossFn:
    """The minibatch loss of phase II over windows of ``context - 1 + cfg.longest_unroll``
    steps (eq. 5-7).

    ``latents`` are the frozen encoder's posterior means of ``windows.pool``. The state is
    warmed on the first ``context`` latents (plus ``cfg.noise`` Gaussian noise), then the
    predictor is unrolled k steps; L_latent is averaged over the k steps, L_raw (decoded by the
    frozen decoder) over steps 1 and k.
    """
    c = context
    if windows.steps != c - 1 + cfg.longest_unroll:
        raise DatasetError(
            f"phase II: windows have {windows.steps} steps, expected "
            f"{c - 1 + cfg.longest_unroll} (context {c} + unroll {cfg.longest_unroll} - 1)"
        )
    device = latents.device
    length = unroll_schedule(cfg, total_updates)

    def loss_fn(idx: torch.Tensor) -> tuple[torch.Tensor, Terms]:
        k = length(current_update())  # the loop's count, so a resumed run keeps the schedule
        raw_steps = sorted({1, k})
        w = windows.index[idx][:, : c + k]
        a = windows.actions[idx].to(device)
        zs = latents[w]
        ctx = zs[:, :c]
        if cfg.noise > 0:
            ctx = ctx + cfg.noise * torch.randn_like(ctx)
        z, state = model.warm(ctx, a[:, : c - 1])
        latent = zs.new_zeros(())
        raw = zs.new_zeros(())
        raw_mse = zs.new_zeros(())
        for j in range(1, k + 1):
            if cfg.feed == "teacher" and j > 1:
                z = zs[:, c + j - 2]
            z, state = model.step(z, a[:, c + j - 2], state)
            latent = latent + (z - zs[:, c + j - 1]).pow(2).sum(dim=1).mean()
            frame = None
            if j in raw_steps and cfg.beta > 0:
                o_next = to_float(windows.pool[w[:, c + j - 1]].to(device))
                frame = model.decode(z)
                err = reconstruction_error(frame, o_next).mean()
                raw = raw + err
                raw_mse = raw_mse + err.detach() / o_next[0].numel()
            if cfg.pixel_feedback and cfg.feed == "own" and j < k:
                frame = model.decode(z) if frame is None else frame
                z = model.encode(straight_through_quantize(frame))
        latent = latent / k
        raw = raw / len(raw_steps)
        loss = latent + cfg.beta * raw if cfg.beta > 0 else latent
        return loss, {"latent": latent.detach(), "raw_mse": raw_mse / len(raw_steps)}

    return loss_fn


def phase2_windows(data: Any, cfg: Phase2Config, context: int = 1) -> Windows:
    """The windows phase II trains on: context - 1 warm-up steps plus the longest unroll."""
    return as_windows(data, context - 1 + cfg.longest_unroll)


def train_phase2(
    model: TEM,
    data: Any,
    cfg: Phase2Config,
    *,
    seed: int = 0,
    progress: bool = True,
    desc: str = "phase II (predictor)",
    context: int = 1,
    latents: torch.Tensor | None = None,
    samples_per_epoch: int = 0,
) -> History:
    """Phase II: train the predictor on D_T (Transitions, Trajectories or Windows), eq. 5-7.

    The abstractor is frozen: the latents z of every frame are computed once (or handed in as
    ``latents``, the posterior means of the windows' pool, so several predictors can train on
    one encoding), and L_raw's gradient flows through the frozen decoder to the predictor only.
    An epoch draws ``max(len(windows), samples_per_epoch)`` windows, cycling through small data
    (so a benchmark can give every data size the same number of updates). A pose core
    (``model.dynamics: pose``) trains its own maps instead (:mod:`tem_continual.training.pose`).
    """
    if model.arch.model.dynamics == "pose":
        return train_pose_core(
            model, data, cfg, seed=seed, progress=progress, latents=latents,
            samples_per_epoch=samples_per_epoch,
        )  # fmt: skip
    windows = phase2_windows(data, cfg, context)
    model.eval()
    if latents is None:
        latents = encode_frames(model, windows.pool)
    elif latents.shape[0] != windows.pool.shape[0]:
        raise DatasetError(
            f"phase II: {latents.shape[0]} cached latents for a pool of {windows.pool.shape[0]} "
            "frames"
        )
    elif latents.dim() != 2 or latents.shape[1] != (d := model.arch.model.latent_dim):
        raise DatasetError(
            f"phase II: cached latents must be (N, {d}) for this core, got {tuple(latents.shape)}"
        )
    elif latents.device != model_device(model):
        raise DatasetError(
            f"phase II: cached latents are on {latents.device}, the model on {model_device(model)}"
        )
    n = len(windows)
    # the unroll schedule's length: every update of the run, cycled epochs included
    total = cfg.epochs * math.ceil(max(n, samples_per_epoch) / cfg.batch_size)
    loss_fn, per_epoch = cycled(
        phase2_loss_fn(model, windows, latents, cfg, context, total), n, samples_per_epoch
    )
    return train(
        loss_fn,
        list(model.core.predictor.parameters()),
        per_epoch,
        epochs=cfg.epochs,
        batch_size=cfg.batch_size,
        lr=cfg.lr,
        schedule=cfg.schedule,
        seed=seed,
        model=model,
        desc=desc,
        progress=progress,
    )
