"""The Oh et al. 2015 feed-forward action-conditional model: the baseline TEM is compared with.

    o_t --conv encoder--> fc --> h_t
    h'  = W_dec((W_enc h_t) ⊙ (W_a a_t)) + b        (factored multiplicative action transform)
    o_{t+1} = deconv decoder(fc(h'))

The encoder's convolutions have stride 2 and padding (k - 2) / 2, so each halves the frame
exactly (the original's 8x8, 6x6, 6x6, 4x4 kernels work at 64x64: 64 -> 32 -> 16 -> 8 -> 4); the
decoder mirrors it with transposed convolutions. ReLU throughout, no output nonlinearity, as in
the original; inputs are centred by subtracting 0.5. ``baseline.history`` frames are stacked as
the input (the original stacks 4; the default 1 sees exactly what TEM sees with one frame); when
fewer frames have been observed, the first is repeated.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from tem_continual.errors import ProtocolError
from tem_continual.models.base import EnvironmentModel, Unroll, context_form, quantize
from tem_continual.protocol import BaselineConfig
from tem_continual.typed import JsonObject, from_mapping, to_mapping


@dataclass(frozen=True)
class OhArchitecture:
    """Everything needed to rebuild an :class:`OhModel` (stored as JSON beside its weights)."""

    baseline: BaselineConfig
    n_actions: int
    frame_size: int

    def to_dict(self) -> JsonObject:
        return {"kind": "oh", **to_mapping(self)}

    @classmethod
    def from_dict(cls, data: JsonObject, source: str = "architecture") -> OhArchitecture:
        data = dict(data)
        kind = data.pop("kind", "oh")
        if kind != "oh":
            raise ProtocolError(f"{source}: kind: expected 'oh', got {kind!r}")
        return from_mapping(cls, data, source=source)


class OhModel(EnvironmentModel):
    """Oh et al. 2015 feed-forward encoder / action transform / decoder; one frame in, one out."""

    def __init__(self, arch: OhArchitecture) -> None:
        super().__init__()
        cfg = arch.baseline
        self.arch = arch
        self.n_actions = arch.n_actions
        self.frame_size = arch.frame_size
        self.side = arch.frame_size // 2 ** len(cfg.channels)
        if self.side < 1 or arch.frame_size % 2 ** len(cfg.channels):
            raise ProtocolError(
                f"baseline: frame size {arch.frame_size} cannot be halved {len(cfg.channels)} times"
            )
        self.history = cfg.history
        enc: list[nn.Module] = []
        c_in = 3 * cfg.history
        for c, k in zip(cfg.channels, cfg.kernels, strict=True):
            enc += [nn.Conv2d(c_in, c, k, stride=2, padding=(k - 2) // 2), nn.ReLU()]
            c_in = c
        self.encoder = nn.Sequential(*enc)
        self.last_channels = c_in
        flat = c_in * self.side * self.side
        self.fc_enc = nn.Linear(flat, cfg.hidden)
        self.w_enc = nn.Linear(cfg.hidden, cfg.factors, bias=False)
        self.w_a = nn.Linear(arch.n_actions, cfg.factors, bias=False)
        self.w_dec = nn.Linear(cfg.factors, cfg.hidden)
        self.fc_dec = nn.Linear(cfg.hidden, flat)
        dec: list[nn.Module] = []
        outs = [*reversed(cfg.channels[:-1]), 3]
        for c, k in zip(outs, reversed(cfg.kernels), strict=True):
            dec += [nn.ReLU(), nn.ConvTranspose2d(c_in, c, k, stride=2, padding=(k - 2) // 2)]
            c_in = c
        self.decoder = nn.Sequential(*dec)

    @classmethod
    def build(cls, baseline: BaselineConfig, n_actions: int, frame_size: int) -> OhModel:
        return cls(OhArchitecture(baseline, n_actions, frame_size))

    def stack(self, frames: torch.Tensor) -> torch.Tensor:
        """The input of the last ``history`` frames of (B, C, 3, H, W) -> (B, 3 h, H, W); with
        C < h the first frame is repeated in front."""
        h = self.history
        if frames.shape[1] < h:
            pad = frames[:, :1].expand(-1, h - frames.shape[1], -1, -1, -1)
            frames = torch.cat([pad, frames], dim=1)
        return frames[:, -h:].flatten(1, 2)

    def step(self, x: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """One transition: stacked frames x (B, 3 h, H, W) in [0, 1], action indices (B,) ->
        the next frame (B, 3, H, W).

        The output is not clamped (no output nonlinearity, as in the original); training feeds
        it back as it is, so gradients flow through the model's own predictions.
        """
        h = F.relu(self.fc_enc(self.encoder(x - 0.5).flatten(1)))
        a = F.one_hot(action, self.n_actions).to(h.dtype)
        h = self.w_dec(self.w_enc(h) * self.w_a(a))
        y = F.relu(self.fc_dec(h)).view(x.shape[0], self.last_channels, self.side, self.side)
        return self.decoder(y) + 0.5

    def _shift(self, x: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
        """The stacked input after ``frame``: drop the oldest frame, append the new one."""
        return frame if self.history == 1 else torch.cat([x[:, 3:], frame], dim=1)

    def multistep(self, x: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Differentiable k-step unroll (training) from stacked frames x (B, 3 h, H, W): each
        raw prediction is the next input's newest frame."""
        frames = []
        for k in range(actions.shape[1]):
            frame = self.step(x, actions[:, k])
            frames.append(frame)
            x = self._shift(x, frame)
        return torch.stack(frames, dim=1)

    def rollout(
        self,
        x: torch.Tensor,
        actions: torch.Tensor,
        unroll: Unroll = "pixel",
        past: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """K-step unroll from x (B, 3, H, W) or a context (B, C, 3, H, W) along actions (B, K),
        predictions fed back (``unroll`` is ignored: the baseline works in pixels only).

        Each prediction is clamped to [0, 1] and quantised to uint8 levels before it is fed back,
        as a caller of ``predict`` would feed back the frames it receives.
        """
        ctx, _ = context_form(x, past)
        x = self.stack(ctx)
        frames = []
        for k in range(actions.shape[1]):
            frame = quantize(self.step(x, actions[:, k]))
            frames.append(frame)
            x = self._shift(x, frame)
        if not frames:
            return ctx.new_zeros((ctx.shape[0], 0, *ctx.shape[2:]))
        return torch.stack(frames, dim=1)

    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.parameters())
