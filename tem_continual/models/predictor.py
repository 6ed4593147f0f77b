"""The core's dynamics: the predictor p_ω(z_{t+1} | z_t, a_t) of eq. 1, Markov or recurrent.

Both aggregate the latent and the one-hot action by element-wise product, with learned linear
transforms around it as in Oh et al.'s action-conditional transform: ``f = (W_z z) ⊙ (W_a a)``.

- :class:`Predictor` (``model.dynamics: markov``, the paper's): ``Δz = MLP(W_d f)`` and
  ``ẑ_{t+1} = z_t + Δz``. The residual form makes "nothing changes" the easy default.
- :class:`RecurrentPredictor` (``recurrent``): a deterministic state h_t carries what one frame
  does not show (where the agent is in a maze of look-alike corridors, its momentum):
  ``h_{t+1} = GRU(W_d f, h_t)`` and ``ẑ_{t+1} = z_t + MLP([h_{t+1}, W_d f])``.

A third, :class:`~tem_continual.models.pose.PosePredictor` (``pose``), carries the agent's pose
as its state. All expose ``step(z, a, state) -> (ẑ, state)`` (the Markov state is always
``None``) and ``warm(z (B, C, d), a (B, C - 1))``, which runs the state over C context latents
and returns the last latent with the state reached, so every caller unrolls each the same way.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

#: A predictor's state: None (Markov), a tensor (the GRU's h, a pose), or a pose core's
#: :class:`~tem_continual.models.pose.Hypotheses`.
State = Any


class _Aggregate(nn.Module):
    """f = W_d((W_z z) ⊙ (W_a a)): the action-conditional product of eq. 1's input."""

    def __init__(self, latent_dim: int, n_actions: int, factors: int, hidden: int) -> None:
        super().__init__()
        self.n_actions = n_actions
        self.w_z = nn.Linear(latent_dim, factors)
        self.w_a = nn.Linear(n_actions, factors, bias=False)
        self.w_d = nn.Linear(factors, hidden)

    def forward(self, z: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        a = F.one_hot(action, self.n_actions).to(z.dtype)
        return self.w_d(self.w_z(z) * self.w_a(a))


class Predictor(nn.Module):
    """Markov p_ω: the next latent from this latent and action only (the paper's eq. 1)."""

    def __init__(self, latent_dim: int, n_actions: int, factors: int, hidden: int) -> None:
        super().__init__()
        self.n_actions = n_actions
        self.w_z = nn.Linear(latent_dim, factors)
        self.w_a = nn.Linear(n_actions, factors, bias=False)
        self.w_d = nn.Linear(factors, hidden)
        self.mlp = nn.Sequential(nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU())
        self.out = nn.Linear(hidden, latent_dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, z: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """z (B, d), action indices (B,) -> predicted next latent (B, d)."""
        a = F.one_hot(action, self.n_actions).to(z.dtype)
        f = self.w_z(z) * self.w_a(a)
        return z + self.out(self.mlp(self.w_d(f)))

    def step(
        self, z: torch.Tensor, action: torch.Tensor, state: State
    ) -> tuple[torch.Tensor, State]:
        return self(z, action), None

    def warm(self, z: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, State]:
        """Context latents (B, C, d): a Markov model uses only the last."""
        return z[:, -1].contiguous(), None


class RecurrentPredictor(nn.Module):
    """Recurrent p_ω: a GRU state h_t updated from (z_t, a_t); ẑ_{t+1} predicted from h_{t+1}."""

    def __init__(
        self, latent_dim: int, n_actions: int, factors: int, hidden: int, state_dim: int
    ) -> None:
        super().__init__()
        self.state_dim = state_dim
        self.aggregate = _Aggregate(latent_dim, n_actions, factors, hidden)
        self.cell = nn.GRUCell(hidden, state_dim)
        self.mlp = nn.Sequential(nn.SiLU(), nn.Linear(state_dim + hidden, hidden), nn.SiLU())
        self.out = nn.Linear(hidden, latent_dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def initial_state(self, z: torch.Tensor) -> torch.Tensor:
        return z.new_zeros((z.shape[0], self.state_dim))

    def step(
        self, z: torch.Tensor, action: torch.Tensor, state: State
    ) -> tuple[torch.Tensor, State]:
        """(z_t, a_t, h_t) -> (ẑ_{t+1}, h_{t+1}); a ``None`` state starts from zeros."""
        h = self.initial_state(z) if state is None else state
        f = self.aggregate(z, action)
        h = self.cell(f, h)
        return z + self.out(self.mlp(torch.cat([h, f], dim=1))), h

    def forward(self, z: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """One step from a cold (zero) state: what a single frame allows."""
        return self.step(z, action, None)[0]

    def warm(self, z: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, State]:
        """Run h over context latents z (B, C, d) with their actions (B, C - 1)."""
        h: State = self.initial_state(z[:, 0])
        for t in range(z.shape[1] - 1):
            _, h = self.step(z[:, t], actions[:, t], h)
        return z[:, -1], h


def build_predictor(
    dynamics: str,
    latent_dim: int,
    n_actions: int,
    factors: int,
    hidden: int,
    state_dim: int,
    pose_frequencies: int = 6,
    pose_candidates: int = 64,
    pose_map: int = 5000,
    pose_hypotheses: int = 1,
    key_dim: int = 0,
    pose_offset: bool = False,
    pose_offset_decay: float = 1.0,
) -> nn.Module:
    """The core's predictor for ``model.dynamics`` (``pose``: :mod:`tem_continual.models.pose`;
    ``key_dim`` > 0: one that localises by keys of that size, ``model.localiser: edges``)."""
    if dynamics == "pose":
        from tem_continual.models.pose import PosePredictor

        return PosePredictor(
            latent_dim, n_actions, hidden, pose_frequencies, pose_candidates, pose_map,
            pose_hypotheses, key_dim, pose_offset, pose_offset_decay,
        )  # fmt: skip
    if dynamics == "recurrent":
        return RecurrentPredictor(latent_dim, n_actions, factors, hidden, state_dim)
    return Predictor(latent_dim, n_actions, factors, hidden)
