"""What every environment model shares: the one ``predict`` call users, evaluators and the CLI use.

A model maps frames as float tensors (B, 3, H, W) in [0, 1] and actions (B, K) to K predicted
frames by unrolling, each predicted frame fed back as the next input. ``predict`` wraps that in
the user-facing layout: uint8 H x W x 3 frames in, uint8 frames out, single or batched.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from tem_continual.errors import TemContinualError


def to_float(frames: torch.Tensor) -> torch.Tensor:
    """uint8 (..., H, W, 3) -> float32 (..., 3, H, W) in [0, 1]."""
    x = frames.to(torch.float32).div_(255.0)
    return x.movedim(-1, -3).contiguous()


def to_uint8(x: torch.Tensor) -> torch.Tensor:
    """float (..., 3, H, W) in [0, 1] -> uint8 (..., H, W, 3), rounded to nearest."""
    return x.clamp(0.0, 1.0).mul(255.0).round_().to(torch.uint8).movedim(-3, -1).contiguous()


def quantize(x: torch.Tensor) -> torch.Tensor:
    """Round a float frame to the 256 levels a uint8 frame holds (what a caller would feed back)."""
    return x.clamp(0.0, 1.0).mul(255.0).round_().div_(255.0)


class EnvironmentModel(nn.Module):
    """Base of TEM and the Oh baseline: subclasses implement :meth:`rollout`."""

    n_actions: int
    frame_size: int

    def rollout(self, x: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Unroll from frames x (B, 3, H, W) along actions (B, K) -> (B, K, 3, H, W)."""
        raise NotImplementedError

    @torch.no_grad()
    def predict(self, obs: Any, actions: Any) -> np.ndarray:
        """Predict frames from one observation (H, W, 3) or a batch (B, H, W, 3), uint8.

        ``actions`` is a sequence of K action indices (or (B, K) for a batch). Returns uint8
        frames (K, H, W, 3), or (B, K, H, W, 3) for a batch: the model's o_1 .. o_K.
        """
        o = torch.as_tensor(np.asarray(obs))
        a = torch.as_tensor(np.asarray(actions), dtype=torch.int64)
        single = o.dim() == 3
        if single:
            o = o.unsqueeze(0)
            if a.dim() == 1:
                a = a.unsqueeze(0)
        s = self.frame_size
        if o.dtype != torch.uint8 or o.dim() != 4 or tuple(o.shape[1:]) != (s, s, 3):
            raise TemContinualError(
                f"predict: observations must be uint8 ({s}, {s}, 3) or (B, {s}, {s}, 3), "
                f"got {o.dtype} {tuple(o.shape)}"
            )
        if a.dim() != 2 or a.shape[0] != o.shape[0]:
            raise TemContinualError(
                f"predict: actions must be (K,) or (B, K) matching {o.shape[0]} observations, "
                f"got {tuple(a.shape)}"
            )
        if a.numel() and (int(a.min()) < 0 or int(a.max()) >= self.n_actions):
            raise TemContinualError(
                f"predict: action indices must be in [0, {self.n_actions}), got {a.tolist()}"
            )
        was_training = self.training
        self.eval()
        try:
            out = to_uint8(self.rollout(to_float(o), a))
        finally:
            self.train(was_training)
        result = out.numpy()
        return result[0] if single else result
