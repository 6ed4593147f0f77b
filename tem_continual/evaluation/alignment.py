"""Did adaptation map the target into the source's latent space? (beyond the paper)

Every appearance variant of one map shares its dynamics exactly, so a target test trajectory
replayed in the source with the same seed and actions gives frames paired by pose: y_i and x_i
show the same place from the same angle. Over those pairs:

- latent alignment  A = Σ ||F_Y(y_i) - F_X(x_i)||² / Σ ||F_X(x_i)||²  (0 = perfect), with its
  chance level: the same ratio over pairs shuffled by a seeded permutation;
- translation error ||G_X(F_Y(y_i)) - x_i||², MSE per pixel in [0, 1], beside the error of
  taking y_i itself for x_i (how far apart the looks are);
- nearest-latent retrieval: the share of y_i whose nearest source latent (L2) among all x_j is
  its own pair x_i, or a frame identical to x_i (a left then a right turn returns to the same
  pose: identical frames have identical latents, and taking the lowest index of a tie would
  count a perfect encoder's answer as a miss); chance is the mean share of the x_j identical
  to each x_i (1/N when no two frames are the same).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from tem_continual.models.base import quantize, to_float
from tem_continual.models.tem import TEM
from tem_continual.seeds import generator


@torch.no_grad()
def encode_frames(model: TEM, frames: torch.Tensor, batch: int = 256) -> torch.Tensor:
    """Posterior means of uint8 frames (N, S, S, 3), in batches."""
    return torch.cat(
        [model.encode(to_float(frames[i : i + batch])) for i in range(0, len(frames), batch)]
    )


@torch.no_grad()
def _translate(source: TEM, target: TEM, frames: torch.Tensor, batch: int = 256) -> torch.Tensor:
    """T_YX(y) = G_X(F_Y(y)) as float frames (N, 3, S, S)."""
    out = [
        source.decode(target.encode(to_float(frames[i : i + batch])))
        for i in range(0, len(frames), batch)
    ]
    return torch.cat(out)


def _flat(frames: Any) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(frames))
    return t.reshape(-1, *t.shape[-3:])


@torch.no_grad()
def alignment(
    source: TEM, target: TEM, x_frames: Any, y_frames: Any, seed: int = 0
) -> dict[str, float]:
    """Alignment figures over pose-paired uint8 frames x (source) and y (target)."""
    x = _flat(x_frames)
    y = _flat(y_frames)
    if x.shape != y.shape:
        raise ValueError(
            f"alignment: paired frames differ in shape: {tuple(x.shape)} vs {tuple(y.shape)}"
        )
    n = len(x)
    source.eval()  # TEM has no dropout or batch statistics today; scoring never trains
    target.eval()
    zx = encode_frames(source, x)
    zy = encode_frames(target, y)
    translated = quantize(_translate(source, target, y))  # as every scored prediction
    xf = to_float(x)
    translation = float((translated - xf).pow(2).mean())
    identity = float((to_float(y) - xf).pow(2).mean())
    return {
        **pairing(x, zx, zy, seed),
        "translation": translation,
        "translation_identity": identity,
        "pairs": float(n),
    }


def pairing(x: torch.Tensor, zx: torch.Tensor, zy: torch.Tensor, seed: int) -> dict[str, float]:
    """Alignment (with its chance) and retrieval of codes zy against zx of frames x."""
    n = len(x)
    norm = zx.pow(2).sum().clamp_min(1e-12)
    perm = torch.randperm(n, generator=generator(seed))
    ids = torch.unique(x.reshape(n, -1), dim=0, return_inverse=True)[1]
    same = ids[:, None] == ids[None, :]  # (N, N): x_j is the same frame as x_i
    nearest = torch.cdist(zy, zx).argmin(dim=1)
    return {
        "latent": float((zy - zx).pow(2).sum() / norm),
        "latent_chance": float((zy - zx[perm]).pow(2).sum() / norm),
        "retrieval": float(same[torch.arange(n), nearest].float().mean()),
        "retrieval_chance": float(same.float().mean()),
    }


@torch.no_grad()
def key_alignment(model: TEM, x_frames: Any, y_frames: Any, seed: int = 0) -> dict[str, float]:
    """:func:`alignment`'s latent and retrieval figures on a keyed pose core's localiser keys
    (``model.localiser: edges``): what that core localises by, one function for every look."""
    x, y = _flat(x_frames), _flat(y_frames)
    if x.shape != y.shape:
        raise ValueError(
            f"key alignment: paired frames differ in shape: {tuple(x.shape)} vs {tuple(y.shape)}"
        )
    if model.core.localiser is None:
        raise ValueError("key alignment: the core localises by z (model.localiser: latents)")
    model.eval()
    kx, ky = model.localiser_keys(to_float(x)), model.localiser_keys(to_float(y))
    assert kx is not None and ky is not None
    return pairing(x, kx, ky, seed)


@torch.no_grad()
def translation_strip(
    source: TEM, target: TEM, x_frames: Any, y_frames: Any, count: int = 8
) -> np.ndarray:
    """Rows y, G_X(F_Y(y)), x as one uint8 image (3*S, count*S, 3) for the report."""
    x = _flat(x_frames)
    y = _flat(y_frames)
    pick = torch.linspace(0, len(x) - 1, steps=min(count, len(x))).round().long()
    xs, ys = x[pick], y[pick]
    t = _translate(source, target, ys).clamp(0, 1).mul(255).round().to(torch.uint8)
    t = t.movedim(1, -1)
    rows = [torch.cat(list(r), dim=1) for r in (ys, t, xs)]
    return torch.cat(rows, dim=0).numpy()
