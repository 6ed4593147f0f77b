"""Phase II for the pose core (``model.dynamics: pose``, ``models/pose.py``).

The abstractor is frozen, as in eq. 5-7; what is trained is the predictor's three maps, with the
pose ViZDoom recorded beside every frame of D_T as supervision (on the source only):

    L = ||r(p_t) - z_t||² + ||(m(p_t, a_t) - p_{t+1}) / s||² + ||(m⁻¹(p_{t+1}, a_t) - p_t) / s||²

over consecutive transitions of one episode, z the frozen encoder's posterior means, s the mean
size of one step per pose dimension (headings compared modulo a full turn). The map the core
localises with is ``model.pose_map`` of D_T's frames (latent and pose), evenly spaced over it.
A keyed core (``model.localiser: edges``) adds ||r_k(p_t) - k_t||², k the frozen localiser's
keys, and keeps the map frames' keys too.
"""

from __future__ import annotations

from typing import Any

import torch

from tem_continual.device import model_device
from tem_continual.errors import DatasetError
from tem_continual.models.base import to_float
from tem_continual.models.pose import PosePredictor, wrap_degrees
from tem_continual.protocol import Phase2Config
from tem_continual.training.loop import History, LossFn, Terms, cycled, train
from tem_continual.training.windows import as_tensor, episode_continues


def pose_change(before: torch.Tensor, after: torch.Tensor) -> torch.Tensor:
    """after - before per pose dimension, the heading's wrapped to (-180, 180]."""
    d = after - before
    return torch.cat([d[:, :2], wrap_degrees(d[:, 2:])], dim=1)


def consecutive(data: Any) -> torch.Tensor:
    """Indices i of D_T whose transition i + 1 continues the same episode."""
    obs, next_obs = as_tensor(data.obs), as_tensor(data.next_obs)
    return torch.nonzero(episode_continues(data, obs, next_obs)).flatten()


def map_indices(n: int, size: int) -> torch.Tensor:
    """``size`` distinct indices evenly spaced over 0 .. n - 1 (the first and last included)."""
    return torch.arange(size, dtype=torch.int64) * (n - 1) // max(size - 1, 1)


def pose_loss_fn(
    predictor: PosePredictor,
    latents: torch.Tensor,
    poses: torch.Tensor,
    actions: torch.Tensor,
    pairs: torch.Tensor,
    keys: torch.Tensor | None = None,
) -> LossFn:
    """The minibatch loss over pairs (t, t + 1) of D_T: render, move and unmove terms, and a
    keyed core's key render term on ``keys``."""
    scale = predictor.step_scale

    def loss_fn(idx: torch.Tensor) -> tuple[torch.Tensor, Terms]:
        t = pairs[idx]
        p, p_next, a = poses[t], poses[t + 1], actions[t]
        render = (predictor.rendered(p) - latents[t]).pow(2).sum(dim=1).mean()
        ahead = (pose_change(p_next, predictor.moved(p, a)) / scale).pow(2).sum(dim=1).mean()
        back = (pose_change(p, predictor.moved(p_next, a, inverse=True)) / scale).pow(2)
        back = back.sum(dim=1).mean()
        terms = {"latent": render.detach(), "move": ahead.detach(), "unmove": back.detach()}
        loss = render + ahead + back
        if keys is not None:
            key = (predictor.rendered_key(p) - keys[t]).pow(2).sum(dim=1).mean()
            terms["key"] = key.detach()
            loss = loss + key
        return loss, terms

    return loss_fn


def train_pose_core(
    model: Any,
    data: Any,
    cfg: Phase2Config,
    *,
    seed: int = 0,
    progress: bool = True,
    desc: str = "phase II (pose core)",
    latents: torch.Tensor | None = None,
    samples_per_epoch: int = 0,
) -> History:
    """Fit the pose core's render, move and unmove maps on D_T and keep its map.

    ``data`` is D_T as Transitions with ``poses``; ``latents``, when given, are the posterior
    means of phase II's pool (D_T's ``obs`` then its ``next_obs``), of which the first
    ``len(data)`` are those of ``obs``.
    """
    from tem_continual.training.phases import encode_frames  # phases dispatches here

    predictor = model.core.predictor
    if not hasattr(data, "next_obs") or getattr(data, "poses", None) is None:
        raise DatasetError(
            f"phase II (pose core): needs D_T as transitions with their poses, got "
            f"{type(data).__name__}"
        )
    n = len(data)
    device = model_device(model)
    poses = as_tensor(data.poses).to(device=device, dtype=torch.float32)
    if poses.shape != (n, 3):
        raise DatasetError(
            f"phase II (pose core): poses must be ({n}, 3), got {tuple(poses.shape)}"
        )
    model.eval()
    if latents is None:
        latents = encode_frames(model, as_tensor(data.obs))
    elif latents.shape[0] not in (n, 2 * n):
        raise DatasetError(
            f"phase II (pose core): {latents.shape[0]} cached latents for {n} transitions"
        )
    z = latents[:n].to(device)
    pairs = consecutive(data).to(device)
    actions = as_tensor(data.actions, torch.int64).to(device)
    size = predictor.map_z.shape[0]
    if size > n:
        raise DatasetError(
            f"phase II (pose core): model.pose_map is {size}, more than D_T's {n} transitions "
            "(set it to at most the source's D_T: data.source_transitions or data.transitions)"
        )
    kept = map_indices(n, size).to(device)
    steps = pose_change(poses[pairs], poses[pairs + 1])
    keys = None
    if predictor.keyed:
        obs = as_tensor(data.obs)
        with torch.no_grad():  # in chunks: D_T as float frames at once would be 4x its bytes
            keys = torch.cat(
                [model.localiser_keys(to_float(obs[i : i + 1024].to(device)))
                 for i in range(0, n, 1024)]
            )  # fmt: skip
    predictor.set_map(
        z[kept], poses[kept], steps, box=poses, keys=None if keys is None else keys[kept]
    )
    loss_fn, per_epoch = cycled(
        pose_loss_fn(predictor, z, poses, actions, pairs, keys), len(pairs), samples_per_epoch
    )
    return train(
        loss_fn,
        list(predictor.parameters()),  # the features hold buffers only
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
