"""Training a keyed pose core's edge localiser (``model.localiser: edges``, models/localiser.py).

After the family pass, the localiser starts as a copy of the core's look conditioner and f_S
and learns only the cosine InfoNCE between the keys of two looks of one pose (``align:
cosine``'s term), over the family's pose-paired frames:

    L = InfoNCE(k(o_m,p), k(o_m',p))   with the batch's other poses as negatives

at a constant rate for ``training.phase1.localiser_steps`` steps. With
``localiser_depth`` W > 0 a reader R (two linear layers, dropped afterwards) also regresses the
pose's depth map d_p (the engine's depth buffer, the same in every look) from both keys:

    L += W * (||R(k(o_m,p)) - d_p||² + ||R(k(o_m',p)) - d_p||²) / 2

a dense target every look of a pose shares, where the InfoNCE sees one comparison per negative.
Nothing else of the core moves: the heads draw from z as before; phase II then fits r_k to the
keys of D_T.
"""

from __future__ import annotations

import math

import torch

from tem_continual.device import model_device
from tem_continual.errors import DatasetError, TemContinualError
from tem_continual.models import TEM
from tem_continual.models.base import to_float
from tem_continual.models.localiser import depth_reader
from tem_continual.protocol import Phase1Config
from tem_continual.training.family import cosine_alignment
from tem_continual.training.loop import History, Terms, train

#: steps between the localiser's resume points (one "epoch" of its training loop)
STEPS_PER_EPOCH = 1000


def train_localiser(
    model: TEM,
    looks: torch.Tensor,
    cfg: Phase1Config,
    *,
    seed: int = 0,
    progress: bool = True,
    desc: str = "phase I (edge localiser over the family)",
    depth: torch.Tensor | None = None,
) -> History:
    """Train ``model.core.localiser`` on pose-paired frames (M, N, S, S, 3) uint8, look 0 the
    source's, from the core's conditioner and f_S as they are now; with
    ``cfg.localiser_depth`` > 0, ``depth`` (N, DEPTH_SIZE**2) is every pose's depth target
    (models.localiser.depth_target)."""
    localiser = model.core.localiser
    if localiser is None or model.core.looks is None:
        raise TemContinualError(
            "the edge localiser: this core has none (model.localiser: edges on a family core)"
        )
    if looks.ndim != 5 or looks.shape[0] < 2 or looks.shape[1] < 1:
        raise DatasetError(
            "the edge localiser trains on pose pairs of at least two looks: expected frames "
            f"(M >= 2, N, S, S, 3), got {tuple(looks.shape)}"
        )
    m_looks, n = looks.shape[:2]
    weight = cfg.localiser_depth
    if weight > 0 and (depth is None or depth.ndim != 2 or len(depth) != n):
        raise DatasetError(
            f"the edge localiser's depth term (localiser_depth {weight}) needs a depth target "
            f"per pose: expected ({n}, D), got "
            + ("none" if depth is None else str(tuple(depth.shape)))
        )
    localiser.start_from(model.core.looks, model.core.encoder)
    device = model_device(model)
    pairs = m_looks * n
    params = list(localiser.parameters())
    reader = None
    if weight > 0 and depth is not None:
        torch.manual_seed(seed)  # the reader's start, from the localiser's own seed
        reader = depth_reader(localiser.encoder.fc.out_features // 2).to(device)
        params += list(reader.parameters())
        depth = depth.to(device)

    def loss_fn(idx: torch.Tensor) -> tuple[torch.Tensor, Terms]:
        # a batch of (look, pose) pairs drawn anew, so every look is drawn whatever the steps
        drawn = torch.randint(0, pairs, (idx.shape[0],))
        pose, look = drawn % n, drawn // n
        other = (look + torch.randint(1, m_looks, (idx.shape[0],))) % m_looks
        keys = localiser(to_float(looks[look, pose].to(device)))
        partners = localiser(to_float(looks[other, pose].to(device)))
        loss = cosine_alignment(keys, partners)
        terms: Terms = {"infonce": loss.detach()}
        if reader is not None and depth is not None:
            truth = depth[pose.to(device)]
            geometry = 0.5 * (
                (reader(keys) - truth).pow(2).mean() + (reader(partners) - truth).pow(2).mean()
            )
            terms["depth"] = geometry.detach()
            loss = loss + weight * geometry
        return loss, terms

    # equal epochs of at most STEPS_PER_EPOCH steps (the last rounds the count up by < epochs)
    epochs = math.ceil(cfg.localiser_steps / STEPS_PER_EPOCH)
    per_epoch = math.ceil(cfg.localiser_steps / epochs) * cfg.localiser_batch
    model.train()
    return train(
        loss_fn,
        params,
        per_epoch,
        epochs=epochs,
        batch_size=cfg.localiser_batch,
        lr=cfg.localiser_lr,
        schedule="constant",
        seed=seed,
        model=model,
        desc=desc,
        progress=progress,
    )
