"""A new head Θ_Y's starting point (:func:`init_head`) and its restricted parametrisations,
each folding back into a plain ``Head``.

A *colour-mapped head* keeps Θ_X's weights and learns only two 3x3 colour maps: C_in applied
to the input pixels before f_X, and (C_out, b_out) applied to g_X's output before its sigmoid.
Both fold exactly into f_X's first and g_X's last convolution (the input map has no bias, so
zero padding stays zero), so training runs on the folded weights and :meth:`materialize`
returns an ordinary head of the same shapes: the store, ``predict`` and every evaluation see a
plain Θ_Y. Twelve numbers per map instead of a head's ~20k parameters: what a change of
textures' colours and of lighting needs, and little that one image can over-fit.
"""

from __future__ import annotations

import copy

import torch
from torch import nn
from torch.nn import functional as F

from tem_continual.errors import TemContinualError
from tem_continual.models.base import to_float
from tem_continual.models.tem import TEM, Head
from tem_continual.seeds import seed_torch


class _MappedEncoder(nn.Module):
    def __init__(self, base: nn.Module, c_in: nn.Parameter) -> None:
        super().__init__()
        self.base = base
        self.c_in = c_in

    def first_weight(self) -> torch.Tensor:
        w = self.base.net[0].weight  # (C, 3, k, k); o' = C_in o  =>  W' = W C_in
        return torch.einsum("cikl,ij->cjkl", w, self.c_in)

    def forward(self, o: torch.Tensor) -> torch.Tensor:
        first = self.base.net[0]
        # the map acts on the frame as the first convolution sees it (a standardised frame
        # under model.head_input: standardised), so it folds into that convolution exactly
        o = self.base.prepare(o)
        x = F.conv2d(o, self.first_weight(), first.bias, first.stride, first.padding)
        for layer in list(self.base.net)[1:]:
            x = layer(x)
        return x


class _MappedDecoder(nn.Module):
    def __init__(self, base: nn.Module, c_out: nn.Parameter, b_out: nn.Parameter) -> None:
        super().__init__()
        self.base = base
        self.c_out = c_out
        self.b_out = b_out

    def last_weight_bias(self) -> tuple[torch.Tensor, torch.Tensor]:
        last = self.base.net[-1]  # ConvTranspose2d weight (C, 3, k, k)
        w = torch.einsum("cikl,ji->cjkl", last.weight, self.c_out)
        b = self.c_out @ last.bias + self.b_out
        return w, b

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        x = h
        layers = list(self.base.net)
        for layer in layers[:-1]:
            x = layer(x)
        last = layers[-1]
        w, b = self.last_weight_bias()
        x = F.conv_transpose2d(x, w, b, last.stride, last.padding, last.output_padding)
        return torch.sigmoid(x)


class ColourMappedHead(nn.Module):
    """Θ_X (frozen copy) wrapped by trainable colour maps; ``.encoder``/``.decoder`` like a Head."""

    def __init__(self, base: Head) -> None:
        super().__init__()
        frozen = copy.deepcopy(base)
        for p in frozen.parameters():
            p.requires_grad_(False)
        self.c_in = nn.Parameter(torch.eye(3))
        self.c_out = nn.Parameter(torch.eye(3))
        self.b_out = nn.Parameter(torch.zeros(3))
        self.encoder = _MappedEncoder(frozen.encoder, self.c_in)
        self.decoder = _MappedDecoder(frozen.decoder, self.c_out, self.b_out)
        self._base = frozen

    def trainable(self) -> list[nn.Parameter]:
        return [self.c_in, self.c_out, self.b_out]

    @torch.no_grad()
    def materialize(self) -> Head:
        """A plain Head whose predictions equal this one's (colour maps folded in)."""
        head = copy.deepcopy(self._base)
        head.encoder.net[0].weight.copy_(self.encoder.first_weight())
        w, b = self.decoder.last_weight_bias()
        head.decoder.net[-1].weight.copy_(w)
        head.decoder.net[-1].bias.copy_(b)
        for p in head.parameters():
            p.requires_grad_(True)
        return head


def init_head(model: TEM, init: str, seed: int, target: torch.Tensor | None = None) -> Head:
    """Θ_Y's starting point: a copy of Θ_X (``clone``) or a fresh random head (``random``).

    On a family core (one with a look encoder) ``clone`` starts from the head the core makes
    for the look of ``target`` (uint8 frames (n, S, S, 3)), the zero-shot head, instead of Θ_X.
    """
    if init == "clone":
        if target is not None and model.core.looks is not None:
            return model.look_head(to_float(target.to(next(model.parameters()).device)))
        return model.clone_head()
    if init == "random":
        with torch.random.fork_rng():
            seed_torch(seed)
            return model.new_head()
    raise TemContinualError(f"adapt.init: expected 'clone' or 'random', got {init!r}")
