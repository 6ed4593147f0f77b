"""Zero-interaction adaptation with image discriminators (CycleGAN, Zhu et al. 2017).

The paper's L_transfer (eq. 11) asks only that a target image survive the round trip
T_XY(T_YX(y)); nothing asks T_YX(y) to look like a source image, so a new head can encode the
target anywhere in the latent space (docs/results.md: the alignment stays at chance). This
method adds CycleGAN's adversarial terms, with least-squares GAN losses (Mao et al. 2017):

    D_X judges source-style images: real x ∈ D^X_O, fake T_YX(y) = G_X(F_Y(y))
    D_Y judges target-style images: real y (shifted and flipped crops), fake T_XY(x) = G_Y(F_X(x))
    L_G = L_transfer + w [ (D_X(T_YX(y)) - 1)² + (D_Y(T_XY(x)) - 1)² ]     (w = adversarial_weight)

Both discriminators are small PatchGANs (Isola et al. 2017): each output judges one patch, so
a single target observation gives many real samples. They train in alternation with Θ_Y and are
thrown away afterwards; the core and every stored head stay frozen. Zero transitions.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from tem_continual.models.base import to_float
from tem_continual.models.tem import TEM
from tem_continual.protocol import AdaptConfig
from tem_continual.seeds import generator as seeded_generator
from tem_continual.seeds import seed_for, seed_torch
from tem_continual.training.heads import ColourMappedHead, init_head
from tem_continual.training.loop import Terms, adam


class PatchDiscriminator(nn.Module):
    """Three stride-2/stride-1 convolutions: a 64x64 image -> a 16x16 map of patch scores."""

    def __init__(self, width: int = 32) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(3, width, 4, 2, 1),
            nn.LeakyReLU(0.2),
            nn.Conv2d(width, 2 * width, 4, 2, 1),
            nn.InstanceNorm2d(2 * width),
            nn.LeakyReLU(0.2),
            nn.Conv2d(2 * width, 1, 3, 1, 1),
        )

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.net(images * 2 - 1)


def augment(y: torch.Tensor, n: int, generator: torch.Generator, shift: int = 4) -> torch.Tensor:
    """``n`` random variants of the target observations: horizontal flips and shifts of up to
    ``shift`` pixels (edge padding). They keep the look (what D_Y learns) and vary the layout."""
    idx = torch.randint(len(y), (n,), generator=generator)
    batch = y[idx]
    flip = torch.rand(n, generator=generator) < 0.5
    batch = torch.where(flip[:, None, None, None], batch.flip(-1), batch)
    padded = F.pad(batch, (shift,) * 4, mode="replicate")
    dx, dy = torch.randint(0, 2 * shift + 1, (2, n), generator=generator)
    size = y.shape[-1]
    return torch.stack([padded[i, :, dy[i] : dy[i] + size, dx[i] : dx[i] + size] for i in range(n)])


def _lsgan(scores: torch.Tensor, target: float) -> torch.Tensor:
    return (scores - target).pow(2).mean()


def adversarial_loss_fn(
    model: TEM,
    head_y: nn.Module,
    x_frames: torch.Tensor,
    y: torch.Tensor,
    cfg: AdaptConfig,
    transfer: Any,
    seed: int,
) -> Any:
    """L_G on a batch of source indices; each call first takes one step of both discriminators.

    ``transfer`` is eq. 11's loss function (``adapt._transfer_loss_fn``), so the generator loss is
    L_transfer plus the adversarial terms.
    """
    with torch.random.fork_rng():
        seed_torch(seed_for("adversarial_init", seed))
        d_x, d_y = PatchDiscriminator(), PatchDiscriminator()
    d_params = [*d_x.parameters(), *d_y.parameters()]
    d_opt = adam(d_params, 2e-4, betas=(0.5, 0.999))
    generator = seeded_generator(seed_for("adversarial_batches", seed))

    def loss_fn(idx: torch.Tensor) -> tuple[torch.Tensor, Terms]:
        # Images are float (n, 3, S, S) in [0, 1] throughout.
        x = to_float(x_frames[idx])
        y_aug = augment(y, len(idx), generator)
        t_yx = model.decode(model.encode(y_aug, head_y))
        t_xy = model.decode(model.encode(x), head_y)
        # Discriminator step on detached fakes.
        for p in d_params:
            p.requires_grad_(True)
        d_opt.zero_grad(set_to_none=True)
        l_d = 0.5 * (
            _lsgan(d_x(x), 1.0)
            + _lsgan(d_x(t_yx.detach()), 0.0)
            + _lsgan(d_y(y_aug), 1.0)
            + _lsgan(d_y(t_xy.detach()), 0.0)
        )
        l_d.backward()
        d_opt.step()
        for p in d_params:
            p.requires_grad_(False)
        # Generator (Θ_Y) loss: eq. 11 plus fooling both discriminators.
        l_transfer, terms = transfer(idx)
        l_adv = _lsgan(d_x(t_yx), 1.0) + _lsgan(d_y(t_xy), 1.0)
        loss = l_transfer + cfg.adversarial_weight * l_adv
        return loss, {**terms, "adv": l_adv.detach(), "disc": l_d.detach()}

    return loss_fn


def adversarial_head(
    model: TEM, cfg: AdaptConfig, seed: int, target: torch.Tensor | None = None
) -> nn.Module:
    """Θ_Y for this method: colour maps around Θ_X (``head: colour``) or a whole head (on a
    family core both start from the look head of ``target``)."""
    if cfg.head == "colour":
        return ColourMappedHead(init_head(model, "clone", seed, target))
    head = init_head(model, cfg.init, seed, target)
    head.train()
    return head
