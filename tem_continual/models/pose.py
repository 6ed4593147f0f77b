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

Where the context fits several poses about equally (look-alike rooms, a corridor seen from
either end), one pose is a gamble a squared error punishes hard. With ``hypotheses`` H > 1
the state keeps the H best-scoring paths whose poses at the last context frame lie apart
(:class:`Hypotheses`), and the predicted frame is the mean of their decoded frames: the
squared-error answer when each is as likely as the others.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

from tem_continual.errors import TemContinualError

#: Units of a pose's heading: degrees, as ViZDoom's ANGLE gives them.
FULL_TURN = 360.0
#: Two localisations are the same hypothesis unless their positions lie more than this many
#: mean position steps apart or their headings more than SAME_HEADING degrees.
SAME_POSITION_STEPS = 2.0
SAME_HEADING = 20.0


class Hypotheses(NamedTuple):
    """A pose core's state when it keeps H localisations (or offsets its renders): poses
    (..., H, 3) and their weights (..., H), summing to 1 over H; a prediction is the weighted
    mean of their decoded frames. ``offsets`` (..., H, d), with ``model.pose_offset``, is what
    each hypothesis adds to its renders: the look's displacement of z read from the context."""

    poses: torch.Tensor
    weights: torch.Tensor
    offsets: torch.Tensor | None = None

    def flat(self) -> Hypotheses:
        """The first two batch dimensions merged (windows of trajectories -> one batch)."""
        offsets = None if self.offsets is None else self.offsets.flatten(0, 1)
        return Hypotheses(self.poses.flatten(0, 1), self.weights.flatten(0, 1), offsets)


def wrap_degrees(d: torch.Tensor) -> torch.Tensor:
    """A heading difference in [-180, 180)."""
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
        pose = pose.to(self.low.dtype)  # D_T records float64 poses
        xy = (pose[:, :2] - self.low) / self.span * 2 - 1
        arg = xy[:, :, None] * self.scales
        heading = torch.deg2rad(pose[:, 2:3])
        return torch.cat(
            [heading.sin(), heading.cos(), arg.sin().flatten(1), arg.cos().flatten(1)], dim=1
        )


def pose_mlp(inputs: int, width: int, outputs: int) -> nn.Sequential:
    """Three SiLU layers of ``width``: the shape of the render and the moves (and the oracle's)."""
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
        hypotheses: int = 1,
        key_dim: int = 0,
        offset: bool = False,
        offset_decay: float = 1.0,
    ) -> None:
        super().__init__()
        self.n_actions = n_actions
        self.candidates = candidates
        self.hypotheses = hypotheses
        # model.pose_offset: add the context's mean z - r(p) to every render (how a trained core
        # is used, not what it learnt: nothing here is a parameter)
        self.offset = offset
        # model.pose_offset_decay: the context frame k steps before the last weighs decay^k
        self.offset_decay = offset_decay
        self.features = PoseFeatures(frequencies)
        self.render = pose_mlp(self.features.size, hidden, latent_dim)
        self.move = pose_mlp(self.features.size + n_actions, hidden, 3)
        self.unmove = pose_mlp(self.features.size + n_actions, hidden, 3)
        # the size of one step per pose dimension (set from D_T): the moves predict in its units
        self.register_buffer("step_scale", torch.ones(3))
        # the map (model.pose_map entries, so the architecture fixes every shape) and whether
        # phase II has filled it
        self.register_buffer("map_z", torch.zeros(map_size, latent_dim))
        self.register_buffer("map_pose", torch.zeros(map_size, 3))
        self.register_buffer("mapped", torch.zeros(()))
        # a keyed core (model.localiser: edges) localises by keys of the frames, not by z: the
        # map's keys and r_k(p) -> the key seen from pose p, trained beside r
        self.key_dim = key_dim
        if key_dim:
            self.render_key = pose_mlp(self.features.size, hidden, key_dim)
            self.register_buffer("map_key", torch.zeros(map_size, key_dim))

    @property
    def keyed(self) -> bool:
        """Whether this core localises by keys (``model.localiser: edges``) rather than z."""
        return self.key_dim > 0

    # What D_T sets ---------------------------------------------------------------------
    @torch.no_grad()
    def set_map(
        self,
        latents: torch.Tensor,
        poses: torch.Tensor,
        steps: torch.Tensor,
        box: torch.Tensor | None = None,
        keys: torch.Tensor | None = None,
    ) -> None:
        """Keep ``model.pose_map`` frame latents (N, d) with their poses (N, 3) of D_T (and,
        keyed, their keys (N, k)). The pose box is that of ``box`` (all of D_T's poses;
        default: the map's); ``steps`` (M, 3) are the pose changes of its transitions, whose
        mean size sets the moves' units."""
        if latents.shape != self.map_z.shape or poses.shape != self.map_pose.shape:
            raise TemContinualError(
                f"pose core: the map holds {tuple(self.map_z.shape)} latents and "
                f"{tuple(self.map_pose.shape)} poses, got {tuple(latents.shape)} and "
                f"{tuple(poses.shape)}"
            )
        if self.keyed and (keys is None or keys.shape != self.map_key.shape):
            got = None if keys is None else tuple(keys.shape)
            raise TemContinualError(
                f"pose core: a keyed core's map holds {tuple(self.map_key.shape)} keys, got {got}"
            )
        self.features.set_box(poses if box is None else box)
        self.step_scale.copy_(steps.abs().mean(dim=0).clamp(min=1e-3))
        self.map_z.copy_(latents)
        self.map_pose.copy_(poses)
        if self.keyed:
            self.map_key.copy_(keys)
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

    def rendered_key(self, pose: torch.Tensor) -> torch.Tensor:
        """r_k(p): the key of the frame seen from pose p (a keyed core's)."""
        return self.render_key(self.features(pose))

    def _space(
        self, z: torch.Tensor, keys: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, Callable[[torch.Tensor], torch.Tensor]]:
        """What localises: the queries (z, or a keyed core's keys of the same frames), the map
        entries they are matched to, and the render into their space (r or r_k)."""
        if not self.keyed:
            return z, self.map_z, self.rendered
        if keys is None or keys.shape[:-1] != z.shape[:-1] or keys.shape[-1] != self.key_dim:
            got = None if keys is None else tuple(keys.shape)
            raise TemContinualError(
                f"pose core: a keyed core (model.localiser: edges) localises by the frames' "
                f"keys, one of {self.key_dim} per latent of {tuple(z.shape)}; got {got}"
            )
        return keys, self.map_key, self.rendered_key

    # The predictor interface -----------------------------------------------------------------
    def step(
        self, z: torch.Tensor, action: torch.Tensor, state: torch.Tensor | Hypotheses | None
    ) -> tuple[torch.Tensor, torch.Tensor | Hypotheses]:
        """(z_t, a_t, pose_t) -> (r(m(pose_t, a_t)), m(pose_t, a_t)); with no state the pose is
        localised from z_t alone (one hypothesis). From :class:`Hypotheses` each pose moves and
        renders: ẑ is (B, H, d)."""
        if isinstance(state, Hypotheses):
            b, h = state.weights.shape
            pose = self.moved(state.poses.flatten(0, 1), action.repeat_interleave(h))
            z_next = self.rendered(pose).view(b, h, -1)
            if state.offsets is not None:
                z_next = z_next + state.offsets
            return z_next, Hypotheses(pose.view(b, h, 3), state.weights, state.offsets)
        if state is None:  # a keyed core needs the frame's key: warm from the context instead
            state = self.localise(z[:, None], action.new_zeros((len(z), 0)))
        pose = self.moved(state, action)
        return self.rendered(pose), pose

    def forward(self, z: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.step(z, action, None)[0]

    def warm(
        self, z: torch.Tensor, actions: torch.Tensor, keys: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor | Hypotheses]:
        """Context latents (B, C, d) and their C - 1 actions -> (last latent, its pose), or its
        :class:`Hypotheses` when the core keeps more than one or offsets its renders; a keyed
        core localises by the context frames' ``keys`` (B, C, k)."""
        if self.hypotheses == 1 and not self.offset:
            return z[:, -1], self.localise(z, actions, keys)
        found = self.localise_hypotheses(z, actions, keys)
        if self.offset:
            found = found._replace(offsets=self.context_offsets(z, actions, found.poses))
        return z[:, -1], found

    @torch.no_grad()
    def context_offsets(
        self, z: torch.Tensor, actions: torch.Tensor, poses: torch.Tensor
    ) -> torch.Tensor:
        """``model.pose_offset``: for each hypothesis pose (B, H, 3) at the last of C context
        latents z (B, C, d), the mean over the context of z_t - r(p_t), p_t carried back from
        it by m⁻¹ along the C - 1 actions (B, C - 1): (B, H, d). With ``offset_decay`` λ < 1
        the frame k steps before the last weighs λ^k.

        r renders the source's latent of a pose. A look nobody trained on puts its frames of
        that pose elsewhere in z (at chance against the source's, docs/results.md section 12),
        and the context measures where: adding the offset renders the pose in the look's own
        part of z, which its head draws. How far a look's latents lie from the source's changes
        with the pose, so the frames whose poses are nearest the coming ones say most about it
        (λ). On the source the offset is the render's residual."""
        b, h, _ = poses.shape
        c = z.shape[1]
        pose = poses.flatten(0, 1)
        total = z[:, -1].repeat_interleave(h, dim=0) - self.rendered(pose)
        weight = norm = 1.0  # the last frame's, and the sum of the weights so far
        for t in range(c - 2, -1, -1):
            weight *= self.offset_decay
            pose = self.moved(pose, actions[:, t].repeat_interleave(h), inverse=True)
            total = total + weight * (z[:, t].repeat_interleave(h, dim=0) - self.rendered(pose))
            norm += weight
        return (total / norm).view(b, h, -1)

    @torch.no_grad()
    def localise(
        self, z: torch.Tensor, actions: torch.Tensor, keys: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The pose at the last of C context latents (B, C, d) given the C - 1 actions (B, C - 1)
        between them (see :meth:`localise_path`)."""
        return self.localise_path(z, actions, keys)[:, -1]

    @torch.no_grad()
    def localise_path(
        self, z: torch.Tensor, actions: torch.Tensor, keys: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The poses (B, C, 3) at the C context latents (B, C, d), ``actions[:, t]`` taken
        between context frames t and t + 1.

        Every context frame proposes the poses of its ``candidates`` nearest map latents; each
        proposal is carried to every other context step (m forward, m⁻¹ backward), and the
        path whose rendered latents are nearest the context latents, summed over the context,
        is the answer. A keyed core does all of it with the frames' keys (B, C, k), the map's
        keys and r_k in place of the latents, the map's latents and r.
        """

        def best(path: torch.Tensor, score: torch.Tensor) -> torch.Tensor:
            return path[torch.arange(len(path), device=path.device), score.argmin(dim=1)]

        return self._over_chunks(z, actions, best, keys)

    @torch.no_grad()
    def localise_hypotheses(
        self, z: torch.Tensor, actions: torch.Tensor, keys: torch.Tensor | None = None
    ) -> Hypotheses:
        """The ``hypotheses`` best paths of :meth:`localise_path`'s search whose poses at the
        last context frame are apart (:meth:`distinct`), as poses there (B, H, 3) with equal
        weights; fewer than H apart leave the rest at weight 0."""
        h = self.hypotheses

        def keep(path: torch.Tensor, score: torch.Tensor) -> torch.Tensor:
            poses, weights, _ = self.distinct(path[:, :, -1], score)
            return torch.cat([poses.flatten(1), weights], dim=1)

        found = self._over_chunks(z, actions, keep, keys)
        return Hypotheses(found[:, : 3 * h].view(len(z), h, 3), found[:, 3 * h :])

    def _over_chunks(
        self,
        z: torch.Tensor,
        actions: torch.Tensor,
        keep: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        keys: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Propose, carry and score every context path (:meth:`_scored_paths`), in chunks of
        samples; ``keep(paths (b, P, C, 3), scores (b, P))`` says what of them to return."""
        self._check_mapped()
        q, bank, render = self._space(z, keys)
        b, c, _ = z.shape
        m = min(self.candidates, self.map_z.shape[0])
        proposals = self._proposals(q.flatten(0, 1), m, bank).view(b, c * m, 3)  # frame j // m
        origin = torch.arange(c, device=z.device).repeat_interleave(m)
        per_chunk = max(1, 65_536 // (c * m * c))  # samples whose paths are rendered at once
        out = []
        for i in range(0, b, per_chunk):
            chunk = slice(i, i + per_chunk)
            paths = self._scored_paths(q[chunk], actions[chunk], proposals[chunk], origin, render)
            out.append(keep(*paths))
        return torch.cat(out)

    @torch.no_grad()
    def distinct(self, ends: torch.Tensor, score: torch.Tensor) -> Hypotheses:
        """Of candidate poses ``ends`` (B, P, 3) scored ``score`` (B, P) (lower is better), the
        ``hypotheses`` best that lie apart: greedily by score, a pose joins unless a kept one
        is within SAME_POSITION_STEPS mean position steps and SAME_HEADING degrees of it.
        Weights are equal over the kept (B, H); slots left empty hold the best pose at weight 0."""
        b, p, _ = ends.shape
        h = self.hypotheses
        order = score.argsort(dim=1, stable=True)
        ranked = ends.gather(1, order[..., None].expand(b, p, 3))
        kept = ranked[:, :1].repeat(1, h, 1)
        count = torch.ones(b, dtype=torch.long, device=ends.device)
        slot = torch.arange(h, device=ends.device)
        radius = SAME_POSITION_STEPS * self.step_scale[:2].mean()
        rows = torch.arange(b, device=ends.device)
        for j in range(1, p):
            if h == 1 or bool((count == h).all()):
                break
            pose = ranked[:, j]
            near = ((kept[..., :2] - pose[:, None, :2]).norm(dim=-1) <= radius) & (
                wrap_degrees(kept[..., 2] - pose[:, None, 2]).abs() <= SAME_HEADING
            )
            new = ~(near & (slot < count[:, None])).any(dim=1) & (count < h)
            kept[rows[new], count[new]] = pose[new]
            count = count + new.long()
        weights = (slot < count[:, None]).to(ends.dtype) / count[:, None].to(ends.dtype)
        return Hypotheses(kept, weights)

    @torch.no_grad()
    def warm_windows(
        self, z: torch.Tensor, actions: torch.Tensor, c: int, keys: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor | Hypotheses]:
        """:meth:`warm` on every window of ``c`` consecutive latents of trajectories z (N, L, d)
        with the L - 1 actions between them: (last latents, poses), each (N, L - c + 1, ...),
        window w holding frames w .. w + c - 1.

        The same rule as :meth:`localise_path` per window, with the work the windows share done
        once: a frame's proposals and their carries m, m⁻¹ along the trajectory do not depend
        on the window they are scored in, so each frame's proposals are carried c - 1 steps
        each way and rendered once, and a window's score of a proposal sums the render errors
        at the window's positions. One-step scoring after c frames costs about c / 2 times
        less than localising every window alone. With ``hypotheses`` > 1 the poses are the
        windows' :class:`Hypotheses` (N, L - c + 1, H, ...). A keyed core localises by the
        frames' ``keys`` (N, L, k).
        """
        self._check_mapped()
        n, length, _ = z.shape
        if not 1 <= c <= length or actions.shape != (n, length - 1):
            raise TemContinualError(
                f"pose core: windows of {c} frames need trajectories of at least {c} latents "
                f"and one action between consecutive ones, got latents {tuple(z.shape)} and "
                f"actions {tuple(actions.shape)}"
            )
        q, bank, render = self._space(z, keys)
        m = min(self.candidates, self.map_z.shape[0])
        start = self._proposals(q.flatten(0, 1), m, bank).view(n, length, m, 3)
        # carried[..., c - 1 + k]: the proposal of frame j carried to frame j + k, k in -(c-1)..c-1
        carried = start.new_zeros((n, length, m, 2 * c - 1, 3))
        carried[:, :, :, c - 1] = start
        padded = torch.cat([actions, actions.new_zeros((n, c))], dim=1)  # past the end: unused
        for k in range(1, c):
            ahead = padded[:, k - 1 : k - 1 + length]  # a_{j + k - 1}, taken into frame j + k
            carried[:, :, :, c - 1 + k] = self.moved(
                carried[:, :, :, c - 2 + k].reshape(-1, 3),
                ahead[:, :, None].expand(n, length, m).reshape(-1),
            ).view(n, length, m, 3)
            behind = torch.cat([actions.new_zeros((n, k)), actions], dim=1)[:, :length]
            carried[:, :, :, c - 1 - k] = self.moved(  # a_{j - k}, taken out of frame j - k
                carried[:, :, :, c - k].reshape(-1, 3),
                behind[:, :, None].expand(n, length, m).reshape(-1),
                inverse=True,
            ).view(n, length, m, 3)
        # the render error of every carried pose against the frame it stands at
        offsets = torch.arange(-(c - 1), c, device=z.device)
        at = torch.arange(length, device=z.device)[:, None] + offsets
        target = q[:, at.clamp(0, length - 1)]  # (N, L, 2c - 1, d); off-trajectory: unused
        flat = carried.reshape(-1, 3)
        rendered = torch.cat(
            [render(flat[i : i + 16_384]) for i in range(0, len(flat), 16_384)]
        ).view(n, length, m, 2 * c - 1, -1)
        error = (rendered - target[:, :, None]).pow(2).sum(dim=-1)  # (N, L, m, 2c - 1)
        windows = length - c + 1
        # the proposal of frame w + i in window w covers offsets -i .. c - 1 - i
        score = torch.stack(
            [error[:, i : i + windows, :, c - 1 - i : 2 * c - 1 - i].sum(dim=-1) for i in range(c)],
            dim=2,
        ).view(n, windows, c * m)  # ordered as localise_path's proposals: frame-major
        w = torch.arange(windows, device=z.device)
        if self.hypotheses > 1 or self.offset:  # every proposal's pose at w + c - 1, the distinct
            j = torch.arange(c * m, device=z.device)
            frame, cand = j // m, j % m
            ends = carried[torch.arange(n, device=z.device)[:, None, None],
                           (w[:, None] + frame[None])[None], cand, 2 * c - 2 - frame]  # fmt: skip
            found = self.distinct(ends.flatten(0, 1), score.flatten(0, 1))
            h = self.hypotheses
            look_offsets = None
            if self.offset:  # each window's own context: frames w .. w + c - 1
                frames = w[:, None] + torch.arange(c, device=z.device)  # (W, c)
                steps = frames[:, :-1]  # a_{w + i}, taken between frames w + i and w + i + 1
                look_offsets = self.context_offsets(
                    z[:, frames].flatten(0, 1), actions[:, steps].flatten(0, 1), found.poses
                ).view(n, windows, h, -1)
            return z[:, c - 1 :], Hypotheses(
                found.poses.view(n, windows, h, 3), found.weights.view(n, windows, h), look_offsets
            )
        best = score.argmin(dim=2)
        frame, cand = best // m, best % m
        rows = torch.arange(n, device=z.device)[:, None]
        poses = carried[rows, w[None] + frame, cand, 2 * c - 2 - frame]  # at frame w + c - 1
        return z[:, c - 1 :], poses

    def _check_mapped(self) -> None:
        if not bool(self.mapped):
            raise TemContinualError(
                "pose core: no map of D_T's latents and poses (train phase II on the source)"
            )

    def _proposals(self, flat: torch.Tensor, m: int, bank: torch.Tensor) -> torch.Tensor:
        """The poses (L, m, 3) of the ``m`` map entries ``bank`` (the map's latents or keys)
        nearest each query of ``flat`` (L, d)."""
        near = torch.cat(  # in chunks: one distance row per query over the whole map
            [
                torch.cdist(flat[i : i + 256], bank).topk(m, largest=False).indices
                for i in range(0, len(flat), 256)
            ]
        )
        return self.map_pose[near]

    def _scored_paths(
        self,
        z: torch.Tensor,
        actions: torch.Tensor,
        proposals: torch.Tensor,
        origin: torch.Tensor,
        render: Callable[[torch.Tensor], torch.Tensor],
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Carry proposals (B, P, 3) from their frames ``origin`` (P,) over the context: every
        path (B, P, C, 3) and how far its renders (``render``: r, or a keyed core's r_k) lie
        from the queries z (B, C, d) (latents or keys), summed over the context (B, P)."""
        b, c, _ = z.shape
        p = len(origin)
        path = z.new_zeros((b, p, c, 3))
        path[:, torch.arange(p, device=z.device), origin] = proposals
        for t in range(1, c):  # forward from each proposal's frame
            later = origin < t
            n = int(later.sum())
            moved = self.moved(path[:, later, t - 1].reshape(-1, 3),
                               actions[:, t - 1].repeat_interleave(n))  # fmt: skip
            path[:, later, t] = moved.view(b, n, 3)
        for t in range(c - 2, -1, -1):  # and back to the first frame
            earlier = origin > t
            n = int(earlier.sum())
            moved = self.moved(path[:, earlier, t + 1].reshape(-1, 3),
                               actions[:, t].repeat_interleave(n), inverse=True)  # fmt: skip
            path[:, earlier, t] = moved.view(b, n, 3)
        r = render(path.reshape(-1, 3)).view(b, p, c, -1)
        return path, (r - z[:, None]).pow(2).sum(dim=-1).sum(dim=-1)
