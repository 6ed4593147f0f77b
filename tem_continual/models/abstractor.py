"""The abstractor (paper section II-A, Fig. 5): a VAE split into individual and shared parts.

    o --f_X--> h --f_S--> z --g_S--> h' --g_X--> o'

f_X / g_X (the *individual* encoder and decoder) form an environment's head Θ_X: two
convolution layers each, working at 32x32 feature maps, enough to re-map colours, lighting and
texture statistics of a variant. f_S / g_S (the *shared* encoder and decoder) carry the layout
and geometry and belong to the frozen core with the predictor.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


def _act() -> nn.Module:
    return nn.SiLU()


#: what f_X sees of a frame (model.head_input)
HEAD_INPUTS = ("raw", "standardised")

#: floor added to a channel's spread before dividing by it, so a flat channel stays finite
STANDARDISE_FLOOR = 0.05


def standardise(o: torch.Tensor) -> torch.Tensor:
    """Each frame's channels shifted to mean 0 and scaled to spread 1 over its pixels.

    What a look changes most in a whole frame, its tint and its light, is a per-channel shift
    and scale; taking them out before f_X leaves it the frame's layout and texture, which is
    what two looks of one pose share (``model.head_input: standardised``)."""
    mean = o.mean(dim=(2, 3), keepdim=True)
    std = o.std(dim=(2, 3), keepdim=True)
    return (o - mean) / (std + STANDARDISE_FLOOR)


class IndividualEncoder(nn.Module):
    """f_X: pixels (3, S, S) -> individual features h (C_h, S/2, S/2).

    A 4x4 stride-2 convolution then a 3x3 one, both producing S/2 x S/2 maps: no layer works
    at full resolution, where a 3-channel convolution is memory-bound on a CPU (this layout
    trains phase I ~1.8x faster than a full-resolution first layer, at the same widths).
    ``head_input="standardised"`` standardises each frame first (:func:`standardise`).
    """

    def __init__(self, head_channels: int, head_input: str = "raw") -> None:
        super().__init__()
        if head_input not in HEAD_INPUTS:
            raise ValueError(f"IndividualEncoder: head_input must be one of {HEAD_INPUTS}")
        c = head_channels
        self.standardised = head_input == "standardised"
        self.net = nn.Sequential(
            nn.Conv2d(3, c, 4, stride=2, padding=1), _act(), nn.Conv2d(c, c, 3, padding=1), _act()
        )

    def prepare(self, o: torch.Tensor) -> torch.Tensor:
        """The frame as the first convolution sees it."""
        return standardise(o) if self.standardised else o

    def forward(self, o: torch.Tensor) -> torch.Tensor:
        return self.net(self.prepare(o))


class IndividualDecoder(nn.Module):
    """g_X: features h (C_h, S/2, S/2) -> pixels (3, S, S) in [0, 1] (mirror of f_X)."""

    def __init__(self, head_channels: int) -> None:
        super().__init__()
        c = head_channels
        self.net = nn.Sequential(
            nn.Conv2d(c, c, 3, padding=1), _act(), nn.ConvTranspose2d(c, 3, 4, stride=2, padding=1)
        )

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(h))


def _side(frame_size: int, shared_convs: int) -> int:
    """The side of the innermost feature map: the head halves the frame once, every shared conv
    once more; a size that does not halve evenly would decode to frames of another size."""
    halvings = shared_convs + 1
    if frame_size % 2**halvings or frame_size < 2**halvings:
        raise ValueError(
            f"frame size {frame_size} must be a positive multiple of {2**halvings} (the head and "
            f"{shared_convs} shared convs each halve it)"
        )
    return frame_size // 2**halvings


class SharedEncoder(nn.Module):
    """f_S: h -> the Gaussian posterior over z, as (mean, log-variance)."""

    def __init__(self, head_channels: int, channels: list[int], latent_dim: int, frame_size: int):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = head_channels
        for c in channels:
            layers += [nn.Conv2d(c_in, c, 4, stride=2, padding=1), _act()]
            c_in = c
        self.convs = nn.Sequential(*layers)
        self.side = _side(frame_size, len(channels))
        self.fc = nn.Linear(c_in * self.side * self.side, 2 * latent_dim)

    def forward(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        stats = self.fc(self.convs(h).flatten(1))
        mean, logvar = stats.chunk(2, dim=1)
        return mean, logvar.clamp(-12.0, 8.0)


class SharedDecoder(nn.Module):
    """g_S: z -> individual features h' (C_h, S/2, S/2) for the head's decoder."""

    def __init__(self, head_channels: int, channels: list[int], latent_dim: int, frame_size: int):
        super().__init__()
        rev = list(reversed(channels))
        self.side = _side(frame_size, len(channels))
        self.first = rev[0]
        self.fc = nn.Linear(latent_dim, rev[0] * self.side * self.side)
        layers: list[nn.Module] = []
        outs = [*rev[1:], head_channels]
        c_in = rev[0]
        for c in outs:
            layers += [_act(), nn.ConvTranspose2d(c_in, c, 4, stride=2, padding=1)]
            c_in = c
        layers.append(_act())
        self.deconvs = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        x = self.fc(z).view(z.shape[0], self.first, self.side, self.side)
        return self.deconvs(x)


def kl_to_standard_normal(mean: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(N(mean, exp(logvar)) || N(0, I)) per sample, summed over latent dimensions (eq. 4)."""
    return 0.5 * (mean.pow(2) + logvar.exp() - 1.0 - logvar).sum(dim=1)


def reconstruction_error(recon: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """||o' - o||^2 per sample, summed over pixels and channels (eq. 4's first term)."""
    return F.mse_loss(recon, target, reduction="none").flatten(1).sum(dim=1)
