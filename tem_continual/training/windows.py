"""Windows of k consecutive steps, cut from D_T (collected in episodes) or from trajectories.

Multi-step objectives (the Oh curriculum, TEM's latent unroll in phase II) need o_t, a_t, ...,
a_{t+k-1}, o_{t+k} along one episode. A :class:`Windows` keeps the frames once, in a ``pool``,
and each window as indices into it, so overlapping windows cost no copies.

Transitions i and i+1 are consecutive when they lie in one episode: by the episode index in
``meta["episode"]`` when the dataset has one, otherwise when ``next_obs[i]`` equals
``obs[i + 1]`` bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from tem_continual.errors import DatasetError
from tem_continual.models.base import to_float


def as_tensor(array: Any, dtype: torch.dtype | None = None) -> torch.Tensor:
    """A torch view of a numpy array or tensor (no copy when the dtype already matches)."""
    t = array if isinstance(array, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(array))
    return t if dtype is None else t.to(dtype)


@dataclass(frozen=True)
class Windows:
    """``index`` (N, k+1) into ``pool`` (M, S, S, 3) uint8 frames; ``actions`` (N, k) int64."""

    pool: torch.Tensor
    index: torch.Tensor
    actions: torch.Tensor

    def __len__(self) -> int:
        return int(self.index.shape[0])

    @property
    def steps(self) -> int:
        return int(self.actions.shape[1])

    def frames(self, rows: torch.Tensor, steps: slice | int = slice(None)) -> torch.Tensor:
        """Float frames (B, [k,] 3, S, S) in [0, 1] of windows ``rows`` at ``steps``."""
        return to_float(self.pool[self.index[rows][:, steps]])


def episode_continues(transitions: Any, obs: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """cont (N-1,) bool: transition i+1 continues the episode of transition i."""
    meta = getattr(transitions, "meta", None) or {}
    episode = meta.get("episode") if isinstance(meta, dict) else None
    if episode is not None:
        ep = as_tensor(episode, torch.int64)
        if ep.shape != (obs.shape[0],):
            raise DatasetError(
                f"meta['episode'] has shape {tuple(ep.shape)}, expected {obs.shape[:1]}"
            )
        return ep[1:] == ep[:-1]
    if obs.shape[0] < 2:
        return torch.zeros(0, dtype=torch.bool)
    return (next_obs[:-1] == obs[1:]).flatten(1).all(dim=1)


def windows_from_transitions(transitions: Any, k: int) -> Windows:
    """Every window of ``k`` consecutive transitions of D_T (overlapping, stride 1).

    ``transitions`` has ``obs`` (N, S, S, 3) uint8, ``actions`` (N,), ``next_obs`` (N, S, S, 3)
    and optionally ``meta["episode"]``. Raises DatasetError when no window of length k exists.
    """
    obs = as_tensor(transitions.obs)
    next_obs = as_tensor(transitions.next_obs)
    actions = as_tensor(transitions.actions, torch.int64)
    n = obs.shape[0]
    if k < 1:
        raise DatasetError(f"window length must be at least 1, got {k}")
    cont = episode_continues(transitions, obs, next_obs)
    # window starting at i is valid when cont[i .. i+k-2] all hold and i + k <= n
    breaks = torch.cat([torch.zeros(1, dtype=torch.int64), (~cont).to(torch.int64).cumsum(0)])
    starts = torch.arange(0, max(n - k + 1, 0))
    if k > 1:
        starts = starts[breaks[starts + k - 1] == breaks[starts]]
    if len(starts) == 0:
        raise DatasetError(f"no run of {k} consecutive transitions among {n}")
    pool = torch.cat([obs, next_obs])
    offsets = torch.arange(k)
    index = torch.cat([starts[:, None], n + starts[:, None] + offsets[None, :]], dim=1)
    return Windows(pool=pool, index=index, actions=actions[starts[:, None] + offsets[None, :]])


def windows_from_trajectories(frames: Any, actions: Any, k: int) -> Windows:
    """Every window of ``k`` steps of trajectories: frames (N, K+1, S, S, 3), actions (N, K)."""
    f = as_tensor(frames)
    a = as_tensor(actions, torch.int64)
    n, horizon = a.shape
    if k < 1 or k > horizon:
        raise DatasetError(f"window length must be in [1, {horizon}], got {k}")
    pool = f.reshape(-1, *f.shape[2:])
    traj = torch.arange(n).repeat_interleave(horizon - k + 1)
    start = torch.arange(horizon - k + 1).repeat(n)
    offsets = torch.arange(k + 1)
    index = traj[:, None] * (horizon + 1) + start[:, None] + offsets[None, :]
    acts = a[traj[:, None], start[:, None] + offsets[None, :k]]
    return Windows(pool=pool, index=index, actions=acts)


def as_windows(data: Any, k: int) -> Windows:
    """Windows of k steps from Transitions (``obs``/``next_obs``), Trajectories (``frames``) or
    ready Windows (which must already have k steps)."""
    if isinstance(data, Windows):
        if data.steps != k:
            raise DatasetError(f"windows have {data.steps} steps, expected {k}")
        return data
    if hasattr(data, "next_obs"):
        return windows_from_transitions(data, k)
    if hasattr(data, "frames"):
        return windows_from_trajectories(data.frames, data.actions, k)
    raise DatasetError(f"expected Transitions, Trajectories or Windows, got {type(data).__name__}")
