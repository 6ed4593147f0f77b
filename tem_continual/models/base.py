"""What every environment model shares: the one ``predict`` call users, evaluators and the CLI use.

A model maps frames as float tensors (B, 3, H, W) in [0, 1] and actions (B, K) to K predicted
frames by unrolling, each predicted frame fed back as the next input. ``predict`` wraps that in
the user-facing layout: uint8 H x W x 3 frames in, uint8 frames out, single or batched.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from tem_continual.device import model_device
from tem_continual.errors import TemContinualError


def to_float(frames: torch.Tensor) -> torch.Tensor:
    """uint8 (..., H, W, 3) -> float32 (..., 3, H, W) in [0, 1]."""
    x = frames.to(torch.float32, copy=True).div_(255.0)  # never the caller's tensor, in place
    return x.movedim(-1, -3).contiguous()


def to_uint8(x: torch.Tensor) -> torch.Tensor:
    """float (..., 3, H, W) in [0, 1] -> uint8 (..., H, W, 3), rounded to nearest."""
    return x.clamp(0.0, 1.0).mul(255.0).round_().to(torch.uint8).movedim(-3, -1).contiguous()


def quantize(x: torch.Tensor) -> torch.Tensor:
    """Round a float frame to the 256 levels a uint8 frame holds (what a caller would feed back)."""
    return x.clamp(0.0, 1.0).mul(255.0).round_().div_(255.0)


Unroll = Literal["pixel", "latent"]


def context_form(x: torch.Tensor, past: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Frames x (B, 3, H, W) or context (B, C, 3, H, W) and the C - 1 actions between the context
    frames (B, C - 1) -> (context (B, C, 3, H, W), past actions (B, C - 1))."""
    ctx = x.unsqueeze(1) if x.dim() == 4 else x
    if past is None and ctx.shape[1] > 1:
        raise TemContinualError(
            f"rollout: {ctx.shape[1]} context frames need the {ctx.shape[1] - 1} actions taken "
            "between them (past), got none"
        )
    if past is None:
        past = torch.zeros((ctx.shape[0], ctx.shape[1] - 1), dtype=torch.int64, device=x.device)
    if past.shape != (ctx.shape[0], ctx.shape[1] - 1):
        raise TemContinualError(
            f"rollout: {ctx.shape[1]} context frames need {ctx.shape[1] - 1} actions between "
            f"them per sample, got {tuple(past.shape)}"
        )
    return ctx, past


class EnvironmentModel(nn.Module):
    """Base of TEM and the Oh baseline: subclasses implement :meth:`rollout`."""

    n_actions: int
    frame_size: int

    def rollout(
        self,
        x: torch.Tensor,
        actions: torch.Tensor,
        unroll: Unroll = "pixel",
        past: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Unroll from frames x (B, 3, H, W), or C context frames (B, C, 3, H, W) with the
        C - 1 actions ``past`` (B, C - 1) between them, along actions (B, K) ->
        (B, K, 3, H, W). ``unroll`` is TEM's choice (pixel or latent); others have one way."""
        raise NotImplementedError

    @torch.no_grad()
    def predict(
        self,
        obs: Any,
        actions: Any,
        *,
        unroll: Unroll = "pixel",
        context_actions: Any = None,
    ) -> np.ndarray:
        """Predict frames from one observation (H, W, 3) or a batch (B, H, W, 3), uint8.

        ``actions`` is a sequence of K action indices (or (B, K) for a batch). Returns uint8
        frames (K, H, W, 3), or (B, K, H, W, 3) for a batch: the model's o_1 .. o_K.

        Context form: with ``context_actions`` (the C - 1 actions taken between C observed
        frames, (C - 1,) or (B, C - 1)), ``obs`` holds the frames so far, (C, H, W, 3) or
        (B, C, H, W, 3), the last one being o_0; the model warms on them before predicting.
        """
        o = torch.as_tensor(np.asarray(obs))
        a = torch.as_tensor(np.asarray(actions), dtype=torch.int64)
        s = self.frame_size
        with_context = context_actions is not None
        frame_dims = 4 if with_context else 3
        single = o.dim() == frame_dims
        past = None
        if with_context:
            past = torch.as_tensor(np.asarray(context_actions), dtype=torch.int64)
            if single:
                past = past.unsqueeze(0)
        if single:
            o = o.unsqueeze(0)
            if a.dim() == 1:
                a = a.unsqueeze(0)
        shape_ok = o.dim() == frame_dims + 1 and tuple(o.shape[-3:]) == (s, s, 3)
        if o.dtype != torch.uint8 or not shape_ok or (with_context and o.shape[1] < 1):
            want = (
                "(C, S, S, 3) or (B, C, S, S, 3)" if with_context else "(S, S, 3) or (B, S, S, 3)"
            )
            raise TemContinualError(
                f"predict: observations must be uint8 {want.replace('S', str(s))}, "
                f"got {o.dtype} {tuple(o.shape)}"
            )
        if a.dim() != 2 or a.shape[0] != o.shape[0]:
            raise TemContinualError(
                f"predict: actions must be (K,) or (B, K) matching {o.shape[0]} observations, "
                f"got {tuple(a.shape)}"
            )
        if past is not None and (
            past.dim() != 2 or tuple(past.shape) != (o.shape[0], o.shape[1] - 1)
        ):
            raise TemContinualError(
                f"predict: context_actions must be ({o.shape[1] - 1},) per sample for "
                f"{o.shape[1]} context frames, got {tuple(past.shape)}"
            )
        every = torch.cat([a.flatten(), past.flatten()]) if past is not None else a
        if every.numel() and (int(every.min()) < 0 or int(every.max()) >= self.n_actions):
            raise TemContinualError(
                f"predict: action indices must be in [0, {self.n_actions}), got {every.tolist()}"
            )
        if unroll not in ("pixel", "latent"):
            raise TemContinualError(f"predict: unroll must be 'pixel' or 'latent', got {unroll!r}")
        device = model_device(self)
        was_training = self.training
        self.eval()
        try:
            x = to_float(o.to(device))
            moved = past.to(device) if past is not None else None
            y = self.rollout(x, a.to(device), unroll=unroll, past=moved)
            if not bool(torch.isfinite(y).all()):  # a NaN would become a black frame, and scored
                raise TemContinualError(
                    f"predict: {type(self).__name__}'s rollout gave non-finite values (NaN or "
                    "inf): its weights or inputs have diverged"
                )
            out = to_uint8(y)
        finally:
            self.train(was_training)
        result = out.cpu().numpy()
        return result[0] if single else result
