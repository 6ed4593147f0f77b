"""TEM = one environment's head Θ_X (f_X, g_X) + the shared core (f_S, g_S, predictor ω).

Prediction (eq. 2 / eq. 12): z_t = F_X(o_t) = f_S(f_X(o_t)) (the posterior mean), then
ẑ_{t+1} = p_ω(z_t, a_t), then ô_{t+1} = G_X(ẑ_{t+1}) = g_X(g_S(ẑ_{t+1})).

The head and the core are separate modules so that the store can keep one core and many heads,
and adaptation can train a new head while the core stays frozen.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from tem_continual.device import model_device
from tem_continual.errors import TemContinualError
from tem_continual.models.abstractor import (
    IndividualDecoder,
    IndividualEncoder,
    SharedDecoder,
    SharedEncoder,
)
from tem_continual.models.base import (
    EnvironmentModel,
    Unroll,
    context_form,
    quantize,
    to_float,
    to_uint8,
)
from tem_continual.models.localiser import EdgeLocaliser
from tem_continual.models.looks import LookConditioner
from tem_continual.models.pose import Hypotheses
from tem_continual.models.predictor import State, build_predictor
from tem_continual.protocol import ModelConfig
from tem_continual.typed import JsonObject, from_mapping, to_mapping

__all__ = ["TEM", "Core", "Head", "TEMArchitecture", "Unroll"]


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
        self.encoder = IndividualEncoder(arch.model.head_channels, arch.model.head_input)
        self.decoder = IndividualDecoder(arch.model.head_channels)


class Core(nn.Module):
    """The shared parts: f_S, g_S and the predictor p_ω (Markov, recurrent or pose,
    as ``model.dynamics`` says), frozen after source training and shared by every head."""

    def __init__(self, arch: TEMArchitecture) -> None:
        super().__init__()
        m = arch.model
        keyed = m.dynamics == "pose" and m.localiser == "edges"
        self.encoder = SharedEncoder(
            m.head_channels, m.core_channels, m.latent_dim, arch.frame_size
        )
        self.decoder = SharedDecoder(
            m.head_channels, m.core_channels, m.latent_dim, arch.frame_size
        )
        self.predictor = build_predictor(
            m.dynamics,
            m.latent_dim,
            arch.n_actions,
            m.predictor_factors,
            m.predictor_hidden,
            m.state_dim,
            m.pose_frequencies,
            m.pose_candidates,
            m.pose_map,
            m.pose_hypotheses,
            m.latent_dim if keyed else 0,
            m.pose_offset,
            m.pose_offset_decay,
        )
        # A family core (model.look_dim > 0) also makes a look's head from one of its frames.
        self.looks = (
            LookConditioner(m.head_channels, m.look_dim, m.look_film, m.head_input)
            if m.look_dim
            else None
        )
        # A keyed pose core (model.localiser: edges) localises by a key of each frame's edges.
        self.localiser = None
        if keyed:
            self.localiser = EdgeLocaliser(
                m.head_channels, m.core_channels, m.latent_dim, arch.frame_size, m.look_dim,
                m.look_film, m.head_input,
            )  # fmt: skip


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

    def decode_prediction(self, z: torch.Tensor, state: State) -> torch.Tensor:
        """The frame of a predicted ẑ: G_X(ẑ), or, for a pose core's :class:`Hypotheses` (ẑ of
        shape (B, H, d)), the weighted mean of the H decoded frames."""
        if not isinstance(state, Hypotheses):
            return self.decode(z)
        b, h = state.weights.shape
        frames = self.decode(z.flatten(0, 1))
        return torch.einsum("bh,bh...->b...", state.weights, frames.view(b, h, *frames.shape[1:]))

    def step_latent(
        self, z: torch.Tensor, action: torch.Tensor, keys: torch.Tensor | None = None
    ) -> torch.Tensor:
        """p_ω(z, a) from one latent (a recurrent core starts from its zero state); a keyed
        pose core localises that frame by its key (``keys`` (B, k), :meth:`localiser_keys`)."""
        if keys is None:
            return self.core.predictor(z, action)
        pred = self.core.predictor
        pose = pred.localise(z[:, None], action.new_zeros((len(z), 0)), keys[:, None])
        return pred.step(z, action, pose)[0]

    def step(
        self, z: torch.Tensor, action: torch.Tensor, state: State
    ) -> tuple[torch.Tensor, State]:
        """(z_t, a_t, state) -> (ẑ_{t+1}, next state); the Markov state is always None."""
        return self.core.predictor.step(z, action, state)

    def warm(
        self, z: torch.Tensor, past: torch.Tensor, keys: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, State]:
        """Context latents (B, C, d) and the C - 1 actions between them -> (z_0, state); a
        keyed pose core localises by the context frames' ``keys`` (B, C, k)."""
        if keys is None:
            return self.core.predictor.warm(z, past)
        return self.core.predictor.warm(z, past, keys)

    def localiser_keys(self, o: torch.Tensor) -> torch.Tensor | None:
        """The keys a keyed pose core localises frames o (B, 3, S, S) by (their edges' code,
        look-independent by training); None for a core that localises by z."""
        if self.core.localiser is None:
            return None
        return torch.cat([self.core.localiser(o[i : i + 256]) for i in range(0, len(o), 256)])

    # Unrolling -----------------------------------------------------------------------
    def rollout(
        self,
        x: torch.Tensor,
        actions: torch.Tensor,
        unroll: Unroll = "pixel",
        past: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """K-step unroll from frames x (B, 3, H, W), or context (B, C, 3, H, W) with ``past``
        actions (B, C - 1), along actions (B, K).

        The state is warmed on the context latents (Markov: the last one is used). ``pixel``
        (the paper's): decode each prediction, quantise it to uint8 levels and encode it again
        as the next input. ``latent``: stay in latent space, decoding only to report.
        """
        if unroll not in ("pixel", "latent"):
            raise ValueError(f"unroll must be 'pixel' or 'latent', got {unroll!r}")
        ctx, past = context_form(x, past)
        b, c = ctx.shape[:2]
        flat = ctx.flatten(0, 1)
        keys = self.localiser_keys(flat)
        z, state = self.warm(
            self.encode(flat).view(b, c, -1), past, None if keys is None else keys.view(b, c, -1)
        )
        frames = []
        for k in range(actions.shape[1]):
            z, state = self.step(z, actions[:, k], state)
            frame = self.decode_prediction(z, state)
            frames.append(frame)
            if unroll == "pixel" and k + 1 < actions.shape[1]:
                z = self.encode(quantize(frame))
        if not frames:
            return ctx.new_zeros((b, 0, *ctx.shape[2:]))
        return torch.stack(frames, dim=1)

    @property
    def slides_context(self) -> bool:
        """Whether this core's warm-up shares work between the overlapping context windows of
        one trajectory (the pose core's localisation), so that :meth:`one_step_windows` is the
        cheap way to score every transition after C frames."""
        return hasattr(self.core.predictor, "warm_windows")

    @torch.no_grad()
    def one_step_windows(
        self, frames: Any, actions: Any, context: int, trajectories: int = 2
    ) -> np.ndarray:
        """ô_{t+1} after the C = ``context`` frames o_{t-C+1} .. o_t, for every t >= C - 1 of
        trajectories frames (N, T + 1, S, S, 3) uint8 with actions (N, T): uint8 (N (T - C +
        1), S, S, 3), trajectory-major like ``trajectory_contexts``. Every frame is encoded
        once and the core warms on all windows of a trajectory together; the predictions are
        those of ``predict`` on each window (one step: pixel and latent unrolls agree)."""
        if not self.slides_context:
            raise TemContinualError(
                f"one_step_windows: the {self.arch.model.dynamics} core warms on each window "
                "alone; score its windows with predict"
            )
        f = torch.as_tensor(np.asarray(frames))
        a = torch.as_tensor(np.asarray(actions), dtype=torch.int64)
        s = self.frame_size
        if f.dtype != torch.uint8 or f.dim() != 5 or tuple(f.shape[2:]) != (s, s, 3):
            raise TemContinualError(
                f"one_step_windows: frames must be uint8 (N, T + 1, {s}, {s}, 3), got "
                f"{f.dtype} {tuple(f.shape)}"
            )
        n, steps = f.shape[0], f.shape[1] - 1
        if tuple(a.shape) != (n, steps) or not 1 <= context <= steps:
            raise TemContinualError(
                f"one_step_windows: {n} trajectories of {steps} steps need actions ({n}, "
                f"{steps}) and 1 <= context <= {steps}, got {tuple(a.shape)} and {context}"
            )
        device = model_device(self)
        was_training = self.training
        self.eval()
        try:
            out = []
            for i in range(0, n, trajectories):
                x = to_float(f[i : i + trajectories, :steps].to(device))
                acts = a[i : i + trajectories].to(device)
                b = len(x)
                z = torch.cat([self.encode(x.flatten(0, 1)[j : j + 256])
                               for j in range(0, b * steps, 256)]).view(b, steps, -1)  # fmt: skip
                keys = self.localiser_keys(x.flatten(0, 1))
                if keys is not None:
                    keys = keys.view(b, steps, -1)
                last, state = self.core.predictor.warm_windows(
                    z, acts[:, : steps - 1], context, keys
                )
                w = last.shape[1]
                flat = state.flat() if isinstance(state, Hypotheses) else state.flatten(0, 1)
                nxt, flat = self.step(last.flatten(0, 1), acts[:, context - 1 :].flatten(), flat)
                out.append(to_uint8(self.decode_prediction(nxt, flat)).view(b * w, s, s, 3))
        finally:
            self.train(was_training)
        return torch.cat(out).cpu().numpy()

    # Parts for the store and for adaptation ----------------------------------------------
    @torch.no_grad()
    def look_head(self, frames: torch.Tensor) -> Head:
        """The head a family core makes for the look of ``frames`` (N, 3, S, S) in [0, 1]:
        the template conditioned on their mean look vector (no gradient step)."""
        if self.core.looks is None:
            from tem_continual.errors import TemContinualError

            raise TemContinualError(
                "this core has no look encoder (model.look_dim is 0): train it over a family "
                "of looks with model.look_dim > 0 to make heads from one frame"
            )
        s = self.core.looks.look(frames).mean(dim=0)
        head = Head(self.arch).to(frames.device)
        return self.core.looks.head_for(s, head)

    def with_head(self, head: Head) -> TEM:
        """A TEM sharing this core (same module objects) with another head."""
        return TEM(self.arch, head=head, core=self.core)

    def clone_head(self) -> Head:
        return copy.deepcopy(self.head)

    def new_head(self) -> Head:
        return Head(self.arch)

    def parameter_split(self) -> dict[str, int]:
        head = sum(p.numel() for p in self.head.parameters())
        core = sum(p.numel() for p in self.core.parameters())
        return {"head": head, "core": core, "total": head + core}
