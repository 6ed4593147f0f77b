"""A look-conditioned head (a family core's part): one frame of a look -> that look's head Θ.

A core trained over a family of looks (``model.look_dim: L > 0``) holds three more things:
a *look encoder* E (a frame -> an L-vector; pooled over the image, so it says how a look is
coloured and lit rather than where the agent stands), a *template head* (f_T, g_T, shaped like
any head), and a linear map from the look vector s to a per-channel scale and shift (FiLM) of
each of the template's four convolutions:

    conv_l(x) -> (1 + Γ_l s) ⊙ conv_l(x) + B_l s

A scale and shift of a convolution's output channels fold exactly into its weights and bias,
so for a fixed s the conditioned head *is* a plain :class:`~tem_continual.models.tem.Head`
(:meth:`LookConditioner.head_for`): the store, ``predict`` and every evaluation see ordinary
heads, and adapting from one image needs no gradient step (``adapt.method: zero-shot``).
Training runs the per-sample form (:meth:`encode` / :meth:`decode`), where every sample of a
batch carries its own look.

``film="decoder"`` (``model.look_film``) conditions g's two convolutions only: every look then
shares one encoder f_T, the domain-randomisation form, where a pose's latent can differ between
looks only as far as the shared encoder lets it; ``"head"`` (the default) conditions all four.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from tem_continual.models.abstractor import IndividualDecoder, IndividualEncoder

__all__ = ["LookConditioner", "LookEncoder"]


class LookEncoder(nn.Module):
    """E: a frame (B, 3, S, S) -> its look vector s (B, L): three stride-2 convolutions, then
    the mean over the whole image and over its top and bottom halves (ceiling and floor)."""

    def __init__(self, look_dim: int, width: int = 32) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(3, width, 4, stride=2, padding=1),
            nn.SiLU(),
            nn.Conv2d(width, width, 4, stride=2, padding=1),
            nn.SiLU(),
            nn.Conv2d(width, width, 4, stride=2, padding=1),
            nn.SiLU(),
        )
        self.fc = nn.Linear(3 * width, look_dim)

    def forward(self, o: torch.Tensor) -> torch.Tensor:
        h = self.net(o)
        top, bottom = h.chunk(2, dim=2)
        pooled = torch.cat([h.mean(dim=(2, 3)), top.mean(dim=(2, 3)), bottom.mean(dim=(2, 3))], 1)
        return self.fc(pooled)


#: the head convolutions a look may condition (model.look_film)
FILMS = ("head", "decoder")


def _film(x: torch.Tensor, gamma: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    if gamma.shape[1] == 0:  # a convolution the look does not condition
        return x
    return x * (1.0 + gamma)[:, :, None, None] + beta[:, :, None, None]


class LookConditioner(nn.Module):
    """E, the template head and the FiLM maps; ``head_for(s)`` gives the plain head of look s."""

    def __init__(
        self, head_channels: int, look_dim: int, film: str = "head", head_input: str = "raw"
    ) -> None:
        super().__init__()
        if film not in FILMS:
            raise ValueError(f"LookConditioner: film must be one of {FILMS}, got {film!r}")
        c = head_channels
        self.look_dim = look_dim
        self.look_encoder = LookEncoder(look_dim)
        self.template_encoder = IndividualEncoder(c, head_input)
        self.template_decoder = IndividualDecoder(c)
        # output widths of f's two convs, g's conv and g's transposed conv; 0: not conditioned
        self.widths = (c, c, c, 3) if film == "head" else (0, 0, c, 3)
        self.film = nn.Linear(look_dim, 2 * sum(self.widths))
        nn.init.zeros_(self.film.weight)  # every look starts as the template
        nn.init.zeros_(self.film.bias)

    def look(self, o: torch.Tensor) -> torch.Tensor:
        """Look vectors of frames (B, 3, S, S) in [0, 1] (raw: the look is in their colours)."""
        return self.look_encoder(o)

    def _params(self, s: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        gammas_betas = self.film(s)
        gamma, beta = gammas_betas.chunk(2, dim=1)
        out, at = [], 0
        for w in self.widths:
            out.append((gamma[:, at : at + w], beta[:, at : at + w]))
            at += w
        return out

    def encode(self, o: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """f for each sample's own look: o (B, 3, S, S), s (B, L) -> features h."""
        (g0, b0), (g1, b1), _, _ = self._params(s)
        net = self.template_encoder.net
        x = F.silu(_film(net[0](self.template_encoder.prepare(o)), g0, b0))
        return F.silu(_film(net[2](x), g1, b1))

    def decode(self, h: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """g for each sample's own look: features h, s (B, L) -> pixels in [0, 1]."""
        _, _, (g2, b2), (g3, b3) = self._params(s)
        net = self.template_decoder.net
        x = F.silu(_film(net[0](h), g2, b2))
        return torch.sigmoid(_film(net[2](x), g3, b3))

    @torch.no_grad()
    def head_for(self, s: torch.Tensor, head: nn.Module) -> nn.Module:
        """``head`` (a Head, overwritten in place and returned) made the plain head of look
        vector s (L,): each FiLM scale and shift folded into its convolution."""
        params = self._params(s.reshape(1, -1))
        convs = [
            (self.template_encoder.net[0], head.encoder.net[0], False),
            (self.template_encoder.net[2], head.encoder.net[2], False),
            (self.template_decoder.net[0], head.decoder.net[0], False),
            (self.template_decoder.net[2], head.decoder.net[2], True),
        ]
        for (src, dst, transposed), (gamma, beta) in zip(convs, params, strict=True):
            if gamma.shape[1] == 0:  # not conditioned: the template's convolution as it is
                dst.weight.copy_(src.weight)
                dst.bias.copy_(src.bias)
                continue
            scale = 1.0 + gamma[0]
            shape = (1, -1, 1, 1) if transposed else (-1, 1, 1, 1)  # output-channel axis
            w = src.weight * scale.view(shape)
            dst.weight.copy_(w)
            dst.bias.copy_(src.bias * scale + beta[0])
        return head
