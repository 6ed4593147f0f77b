"""The pose core (``model.dynamics: pose``): the predictor's state is where the agent stands.

Why: a network handed the TRUE pose of every frame renders 0.68 of the mean image's error
through the same abstractor, 0.42 with 50,000 transitions (``benchmarks/pose_oracle.py``),
while the Markov and recurrent cores stay at 0.95 because they lose the pose in a maze of
look-alike corridors (docs/results.md section 9). ViZDoom reports the pose (x, y, heading) with
every frame of D_T, so on the source this core learns, with that pose as supervision:

- ``render``: r(p) -> z, the latent of the frame seen from pose p;
- ``move``: m(p, a) -> p', and its inverse ``unmove``: m⁻¹(p', a) -> p (walls included);
- a map: the latents and poses of D_T's frames, kept as buffers with the core.

Prediction never sees a pose. The context latents localise the agent (``localise``: candidate
poses from each context frame's nearest map latents, carried over the whole context by m and
m⁻¹ along the context's actions, kept by how well r explains every context latent), then m
carries the pose along the actions and r gives each ẑ. Like the other predictors it exposes
``step(z, a, state)`` (the state is the pose) and ``warm(z (B, C, d), a (B, C - 1))``, so the
heads, the store and zero forgetting are unchanged.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from tem_continual.errors import TemContinualError

#: Units of a pose's heading: degrees, as ViZDoom's ANGLE gives them.
FULL_TURN = 360.0


def wrap_degrees(d: torch.Tensor) -> torch.Tensor:
    """A heading difference in (-180, 180]."""
    return (d + 180.0) % FULL_TURN - 180.0


class PoseFeatures(nn.Module):
    """(x, y, heading) -> Fourier features of x, y scaled to the map's box, and the heading's
    sine and cosine: smooth in the pose, fine enough to tell corridors apart."""

    def __init__(self, frequencies: int) -> None:
        super().__init__()
        self.register_buffer("low", torch.zeros(2))
        self.register_buffer("span", torch.ones(2))
        self.register_buffer("scales", 2.0 ** torch.arange(frequencies) * math.pi)

    @property
    def size(self) -> int:
        return 2 + 4 * len(self.scales)

    def set_box(self, poses: torch.Tensor) -> None:
        """Scale x, y so that the poses of D_T span [-1, 1]."""
        low, high = poses[:, :2].min(dim=0).values, poses[:, :2].max(dim=0).values
        self.low.copy_(low)
        self.span.copy_((high - low).clamp(min=1e-6))

    def forward(self, pose: torch.Tensor) -> torch.Tensor:
        xy = (pose[:, :2] - self.low) / self.span * 2 - 1
        arg = xy[:, :, None] * self.scales
        heading = torch.deg2rad(pose[:, 2:3])
        return torch.cat(
            [heading.sin(), heading.cos(), arg.sin().flatten(1), arg.cos().flatten(1)], dim=1
        )


def _mlp(inputs: int, width: int, outputs: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(inputs, width),
        nn.SiLU(),
        nn.Linear(width, width),
        nn.SiLU(),
        nn.Linear(width, width),
        nn.SiLU(),
        nn.Linear(width, outputs),
    )


class PosePredictor(nn.Module):
    """p_ω with a pose state: localise from the context, move along the actions, render."""

    def __init__(
        self,
        latent_dim: int,
        n_actions: int,
        hidden: int,
        frequencies: int,
        candidates: int,
        map_size: int,
    ) -> None:
        super().__init__()
        self.n_actions = n_actions
        self.candidates = candidates
        self.features = PoseFeatures(frequencies)
        self.render = _mlp(self.features.size, hidden, latent_dim)
        self.move = _mlp(self.features.size + n_actions, hidden, 3)
        self.unmove = _mlp(self.features.size + n_actions, hidden, 3)
        # the size of one step per pose dimension (set from D_T): the moves predict in its units
        self.register_buffer("step_scale", torch.ones(3))
        # the map (model.pose_map entries, so the architecture fixes every shape) and whether
        # phase II has filled it
        self.register_buffer("map_z", torch.zeros(map_size, latent_dim))
        self.register_buffer("map_pose", torch.zeros(map_size, 3))
        self.register_buffer("mapped", torch.zeros(()))

    # What D_T sets ---------------------------------------------------------------------
    @torch.no_grad()
    def set_map(self, latents: torch.Tensor, poses: torch.Tensor, steps: torch.Tensor) -> None:
        """Keep ``model.pose_map`` frame latents (N, d) with their poses (N, 3) of D_T, and set
        the pose box from them; ``steps`` (M, 3) are the pose changes of its transitions, whose
        mean size sets the moves' units."""
        if latents.shape != self.map_z.shape or poses.shape != self.map_pose.shape:
            raise TemContinualError(
                f"pose core: the map holds {tuple(self.map_z.shape)} latents and "
                f"{tuple(self.map_pose.shape)} poses, got {tuple(latents.shape)} and "
                f"{tuple(poses.shape)}"
            )
        self.features.set_box(poses)
        self.step_scale.copy_(steps.abs().mean(dim=0).clamp(min=1e-3))
        self.map_z.copy_(latents)
        self.map_pose.copy_(poses)
        self.mapped.fill_(1.0)

    # The three maps ---------------------------------------------------------------------
    def moved(
        self, pose: torch.Tensor, action: torch.Tensor, inverse: bool = False
    ) -> torch.Tensor:
        """m(p, a) (or m⁻¹ with ``inverse``): the pose one action later (earlier)."""
        a = F.one_hot(action, self.n_actions).to(pose.dtype)
        net = self.unmove if inverse else self.move
        new = pose + net(torch.cat([self.features(pose), a], dim=1)) * self.step_scale
        return torch.cat([new[:, :2], new[:, 2:] % FULL_TURN], dim=1)

    def rendered(self, pose: torch.Tensor) -> torch.Tensor:
        """r(p): the latent of the frame seen from pose p."""
        return self.render(self.features(pose))

    # The predictor interface -----------------------------------------------------------------
    def step(
        self, z: torch.Tensor, action: torch.Tensor, state: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(z_t, a_t, pose_t) -> (r(m(pose_t, a_t)), m(pose_t, a_t)); with no state the pose is
        localised from z_t alone."""
        if state is None:
            state = self.localise(z[:, None], action.new_zeros((len(z), 0)))
        pose = self.moved(state, action)
        return self.rendered(pose), pose

    def forward(self, z: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.step(z, action, None)[0]

    def warm(self, z: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Context latents (B, C, d) and their C - 1 actions -> (last latent, its pose)."""
        return z[:, -1], self.localise(z, actions)

    @torch.no_grad()
    def localise(self, z: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The pose at the last of C context latents (B, C, d) given the C - 1 actions (B, C - 1).

        Every context frame proposes the poses of its ``candidates`` nearest map latents; each
        proposal is carried to every other context step (m forward, m⁻¹ backward), and the
        path whose rendered latents are nearest the context latents, summed over the context,
        gives the pose.
        """
        if not bool(self.mapped):
            raise TemContinualError(
                "pose core: no map of D_T's latents and poses (train phase II on the source)"
            )
        b, c, _ = z.shape
        m = min(self.candidates, self.map_z.shape[0])
        near = torch.cdist(z.flatten(0, 1), self.map_z).topk(m, largest=False).indices
        proposals = self.map_pose[near].view(b, c, m, 3)
        out = []
        for i in range(b):
            origin = torch.arange(c, device=z.device).repeat_interleave(m)
            path = z.new_zeros((c * m, c, 3))
            path[torch.arange(c * m), origin] = proposals[i].reshape(c * m, 3)
            for t in range(1, c):  # forward from each proposal's frame
                later = origin < t
                path[later, t] = self.moved(path[later, t - 1], actions[i, t - 1].expand(
                    int(later.sum())))  # fmt: skip
            for t in range(c - 2, -1, -1):  # and back to the first frame
                earlier = origin > t
                path[earlier, t] = self.moved(path[earlier, t + 1], actions[i, t].expand(
                    int(earlier.sum())), inverse=True)  # fmt: skip
            r = self.rendered(path.flatten(0, 1)).view(c * m, c, -1)
            score = (r - z[i][None]).pow(2).sum(dim=-1).sum(dim=1)
            out.append(path[score.argmin(), c - 1])
        return torch.stack(out)
