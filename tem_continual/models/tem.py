"""TEM = one environment's head Θ_X (f_X, g_X) + the shared core (f_S, g_S, predictor ω).

Prediction (eq. 2 / eq. 12): z_t = F_X(o_t) = f_S(f_X(o_t)) (the posterior mean), then
ẑ_{t+1} = p_ω(z_t, a_t), then ô_{t+1} = G_X(ẑ_{t+1}) = g_X(g_S(ẑ_{t+1})).

The head and the core are separate modules so that the store can keep one core and many heads,
and adaptation can train a new head while the core stays frozen.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from tem_continual.models.abstractor import (
    IndividualDecoder,
    IndividualEncoder,
    SharedDecoder,
    SharedEncoder,
)
from tem_continual.models.base import EnvironmentModel, quantize
from tem_continual.models.predictor import Predictor
from tem_continual.protocol import ModelConfig
from tem_continual.typed import JsonObject, from_mapping, to_mapping

Unroll = Literal["pixel", "latent"]


@dataclass(frozen=True)
class TEMArchitecture:
    """Everything needed to rebuild TEM's modules (stored as JSON with every core and head)."""

    model: ModelConfig
    n_actions: int
    frame_size: int

    def to_dict(self) -> JsonObject:
        return {"kind": "tem", **to_mapping(self)}

    @classmethod
    def from_dict(cls, data: JsonObject, source: str = "architecture") -> TEMArchitecture:
        data = dict(data)
        kind = data.pop("kind", "tem")
        if kind != "tem":
            from tem_continual.errors import ProtocolError

            raise ProtocolError(f"{source}: kind: expected 'tem', got {kind!r}")
        return from_mapping(_ArchFile, data, source=source).build()


@dataclass(frozen=True)
class _ArchFile:
    model: ModelConfig
    n_actions: int
    frame_size: int

    def build(self) -> TEMArchitecture:
        return TEMArchitecture(self.model, self.n_actions, self.frame_size)


class Head(nn.Module):
    """Θ_X: an environment's individual encoder f_X and decoder g_X."""

    def __init__(self, arch: TEMArchitecture) -> None:
        super().__init__()
        self.encoder = IndividualEncoder(arch.model.head_channels)
        self.decoder = IndividualDecoder(arch.model.head_channels)


class Core(nn.Module):
    """The shared parts: f_S, g_S and the predictor p_ω, frozen after source training."""

    def __init__(self, arch: TEMArchitecture) -> None:
        super().__init__()
        m = arch.model
        self.encoder = SharedEncoder(
            m.head_channels, m.core_channels, m.latent_dim, arch.frame_size
        )
        self.decoder = SharedDecoder(
            m.head_channels, m.core_channels, m.latent_dim, arch.frame_size
        )
        self.predictor = Predictor(
            m.latent_dim, arch.n_actions, m.predictor_factors, m.predictor_hidden
        )


class TEM(EnvironmentModel):
    """The Transferable Environment Model for one environment: ``head`` + ``core``."""

    def __init__(
        self, arch: TEMArchitecture, head: Head | None = None, core: Core | None = None
    ) -> None:
        super().__init__()
        self.arch = arch
        self.n_actions = arch.n_actions
        self.frame_size = arch.frame_size
        self.head = head if head is not None else Head(arch)
        self.core = core if core is not None else Core(arch)
        self.unroll: Unroll = "pixel"

    @classmethod
    def build(cls, model: ModelConfig, n_actions: int, frame_size: int) -> TEM:
        return cls(TEMArchitecture(model, n_actions, frame_size))

    # The four maps of Fig. 5 ------------------------------------------------------------
    def posterior(
        self, o: torch.Tensor, head: Head | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """F_X(o) as (mean, logvar): f_S(f_X(o)); ``head`` picks another individual encoder."""
        return self.core.encoder((head or self.head).encoder(o))

    def encode(self, o: torch.Tensor, head: Head | None = None) -> torch.Tensor:
        """The latent used for prediction: the posterior mean."""
        return self.posterior(o, head)[0]

    def decode(self, z: torch.Tensor, head: Head | None = None) -> torch.Tensor:
        """G_X(z) = g_X(g_S(z))."""
        return (head or self.head).decoder(self.core.decoder(z))

    def step_latent(self, z: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.core.predictor(z, action)

    # Unrolling -----------------------------------------------------------------------
    def rollout(
        self, x: torch.Tensor, actions: torch.Tensor, unroll: Unroll | None = None
    ) -> torch.Tensor:
        """K-step unroll from frames x (B, 3, H, W) along actions (B, K).

        ``pixel`` (the paper's): decode each prediction, quantise it to uint8 levels and encode
        it again as the next input. ``latent``: stay in latent space, decoding only to report.
        """
        mode = unroll or self.unroll
        z = self.encode(x)
        frames = []
        for k in range(actions.shape[1]):
            z = self.step_latent(z, actions[:, k])
            frame = self.decode(z)
            frames.append(frame)
            if mode == "pixel" and k + 1 < actions.shape[1]:
                z = self.encode(quantize(frame))
        if not frames:
            return x.new_zeros((x.shape[0], 0, *x.shape[1:]))
        return torch.stack(frames, dim=1)

    # Parts for the store and for adaptation ----------------------------------------------
    def with_head(self, head: Head) -> TEM:
        """A TEM sharing this core (same module objects) with another head."""
        model = TEM(self.arch, head=head, core=self.core)
        model.unroll = self.unroll
        return model

    def clone_head(self) -> Head:
        return copy.deepcopy(self.head)

    def new_head(self) -> Head:
        return Head(self.arch)

    def parameter_split(self) -> dict[str, int]:
        head = sum(p.numel() for p in self.head.parameters())
        core = sum(p.numel() for p in self.core.parameters())
        return {"head": head, "core": core, "total": head + core}
