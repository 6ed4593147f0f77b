"""The edge localiser (``model.localiser: edges``): where a frame stands, read from its edges.

A pose core localises a context by its frames' nearest map entries (models/pose.py). Through
the latent z that works on the source and fails on a look nobody trained on: however the
family core is trained, an unseen look's latents sit at chance against the source's (0.85-0.95
of chance, 2-4 % retrieval of the pose-paired frame; docs/results.md section 12). The encoder
trained for that alone on the frames' Sobel edges, where colour and light are gone, aligns
unseen looks as well as trained ones (``benchmarks/align_probe.py --input edges``: 0.26 of
chance, 46 % retrieval on held-out poses). So a keyed pose core splits the two jobs: this
module's *key* of a frame is what localises (map, proposals and path scores), and z, drawn by
the look's head, is what the core renders and decodes.

The key is the posterior mean, scaled to unit length, of a look-conditioned encoder (the
family core's look conditioner and f_S, copied and trained on). A frame conditions it with
its own look vector, so a key is a function of one frame and needs nothing stored with a
look's head.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from tem_continual.models.abstractor import SharedEncoder
from tem_continual.models.looks import LookConditioner

__all__ = ["DEPTH_SIZE", "EdgeLocaliser", "depth_reader", "depth_target", "edges"]

#: a frame whose largest edge magnitude is below this is flat: its edges stay near 0
EDGE_FLOOR = 0.05

#: a depth target is the depth buffer pooled to DEPTH_SIZE**2, log(1 + d) / log(1 + DEPTH_FAR)
DEPTH_SIZE = 16
DEPTH_FAR = 64.0

_SOBEL_X = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]])


def edges(frames: torch.Tensor) -> torch.Tensor:
    """Float frames (B, 3, S, S) in [0, 1] -> their edges (B, 3, S, S) in [0, 1]: the grey
    image's absolute horizontal and vertical Sobel responses and their magnitude, each frame
    scaled by its own largest magnitude. What is left is where surfaces and their patterns
    change, not their colour or the light level."""
    kernels = torch.stack([_SOBEL_X, _SOBEL_X.T])[:, None].to(frames)  # (2, 1, 3, 3)
    grey = frames.mean(dim=1, keepdim=True)
    g = F.conv2d(F.pad(grey, (1, 1, 1, 1), mode="replicate"), kernels).abs()
    out = torch.cat([g, g.pow(2).sum(dim=1, keepdim=True).sqrt()], dim=1)
    top = out[:, 2:].amax(dim=(1, 2, 3), keepdim=True).clamp_min(EDGE_FLOOR)
    return (out / top).clamp(0.0, 1.0)


def depth_target(depth: torch.Tensor) -> torch.Tensor:
    """The engine's uint8 depth buffers (N, S, S) -> (N, DEPTH_SIZE**2) in [0, 1]: pooled,
    then a log scale (the buffer's units are nearly all below 20 in these mazes; far walls
    would rule a linear squared error). A pose fixes its depth in every look, so this is a
    dense target every look of a pose shares (``training.phase1.localiser_depth``)."""
    pooled = F.adaptive_avg_pool2d(depth.float()[:, None], DEPTH_SIZE).flatten(1)
    return (pooled.log1p() / math.log1p(DEPTH_FAR)).clamp(0.0, 1.0)


def depth_reader(latent_dim: int, width: int = 256) -> nn.Module:
    """Key or latent -> depth map (DEPTH_SIZE**2): two linear layers that read the geometry a
    key holds. It exists only while the key trains: nothing stored needs it."""
    return nn.Sequential(nn.Linear(latent_dim, width), nn.ReLU(), nn.Linear(width, DEPTH_SIZE**2))


class EdgeLocaliser(nn.Module):
    """A frame (B, 3, S, S) in [0, 1] -> its key (B, d): f_S(f_T(edges, s)) with s the look
    vector of the frame's own edges (the template decoder the copied conditioner carries is
    not used)."""

    def __init__(
        self, head_channels: int, channels: list[int], latent_dim: int, frame_size: int,
        look_dim: int, look_film: str = "head", head_input: str = "raw",
    ) -> None:  # fmt: skip
        super().__init__()
        # shaped as the core's own conditioner, so training can start from it
        self.looks = LookConditioner(head_channels, look_dim, look_film, head_input)
        self.encoder = SharedEncoder(head_channels, channels, latent_dim, frame_size)

    @torch.no_grad()
    def start_from(self, looks: LookConditioner, encoder: SharedEncoder) -> None:
        """Copy a trained family core's conditioner and f_S: training starts from a latent
        that already tells poses apart on the source."""
        self.looks.load_state_dict(looks.state_dict())
        self.encoder.load_state_dict(encoder.state_dict())

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """Unit keys: the InfoNCE trains their cosines, so the Euclidean distances the pose core
        localises by rank as the cosines do (a raw key's norm is free and misleads them)."""
        e = edges(frames)
        return F.normalize(self.encoder(self.looks.encode(e, self.looks.look(e)))[0], dim=1)
