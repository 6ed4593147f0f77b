"""The predictor p_ω(z_{t+1} | z_t, a_t) (paper eq. 1).

The latent and the one-hot action are aggregated by element-wise product, with learned linear
transforms around it as in Oh et al.'s action-conditional transform:
``f = (W_z z) ⊙ (W_a a)``, then ``Δz = MLP(W_d f)`` and ``ẑ_{t+1} = z_t + Δz``. The residual form
makes "nothing changes" the easy default, which is what most single steps look like.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


class Predictor(nn.Module):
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
