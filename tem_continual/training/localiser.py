"""Training a keyed pose core's edge localiser (``model.localiser: edges``, models/localiser.py).

After the family pass, the localiser starts as a copy of the core's look conditioner and f_S
and learns only the cosine InfoNCE between the keys of two looks of one pose (``align:
cosine``'s term), over the family's pose-paired frames:

    L = InfoNCE(k(o_m,p), k(o_m',p))   with the batch's other poses as negatives

at a constant rate for ``training.phase1.localiser_steps`` steps. Nothing else of the core
moves: the heads draw from z as before; phase II then fits r_k to the keys of D_T.
"""

from __future__ import annotations

import math

import torch

from tem_continual.device import model_device
from tem_continual.errors import DatasetError, TemContinualError
from tem_continual.models import TEM
from tem_continual.models.base import to_float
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
) -> History:
    """Train ``model.core.localiser`` on pose-paired frames (M, N, S, S, 3) uint8, look 0 the
    source's, from the core's conditioner and f_S as they are now."""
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
    localiser.start_from(model.core.looks, model.core.encoder)
    m_looks, n = looks.shape[:2]
    device = model_device(model)
    pairs = m_looks * n

    def loss_fn(idx: torch.Tensor) -> tuple[torch.Tensor, Terms]:
        # a batch of (look, pose) pairs drawn anew, so every look is drawn whatever the steps
        drawn = torch.randint(0, pairs, (idx.shape[0],))
        pose, look = drawn % n, drawn // n
        other = (look + torch.randint(1, m_looks, (idx.shape[0],))) % m_looks
        keys = localiser(to_float(looks[look, pose].to(device)))
        partners = localiser(to_float(looks[other, pose].to(device)))
        loss = cosine_alignment(keys, partners)
        return loss, {"infonce": loss.detach()}

    # equal epochs of at most STEPS_PER_EPOCH steps (the last rounds the count up by < epochs)
    epochs = math.ceil(cfg.localiser_steps / STEPS_PER_EPOCH)
    per_epoch = math.ceil(cfg.localiser_steps / epochs) * cfg.localiser_batch
    model.train()
    return train(
        loss_fn,
        list(localiser.parameters()),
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
