"""Random look families: M appearances of one scenario, drawn reproducibly (domain randomisation).

A look replaces every texture slot of the map with a freedoom2 name of the same kind (a wall
texture for a slot drawn on walls, a flat for a slot drawn on floors or ceilings) and sets every
sector's light to a level drawn from a range. Geometry is untouched, so every look moves exactly
like the scenario (the premise of a core shared across looks). Names come from the sorted
catalogue of the bundled freedoom2.wad, so a (scenario, seed) pair draws the same family on
every machine; sky textures are left out (they render as the sky, not as a wall).
"""

from __future__ import annotations

import numpy as np

from tem_continual.envs.pwad import (
    flat_names,
    null_wall_texture,
    scenario_map,
    wall_texture_names,
)
from tem_continual.envs.textmap import _TEXTURE_RE
from tem_continual.errors import EnvironmentSpecError
from tem_continual.protocol import Appearance
from tem_continual.seeds import seed_for

__all__ = ["FAMILY_STREAM", "UNSEEN_STREAM", "draw_look", "draw_looks", "texture_slots"]

_FLAT_KEYS = ("texturefloor", "textureceiling")


def texture_slots(scenario: str) -> dict[str, str]:
    """Texture names the scenario's map uses -> ``"flat"`` (drawn on a floor or ceiling) or
    ``"wall"``, in the map's order of first use."""
    _, _, text = scenario_map(scenario)
    slots: dict[str, str] = {}
    for m in _TEXTURE_RE.finditer(text):
        name = m.group(2).upper()
        if not name or name == "-":
            continue
        key = m.group(1).split("=")[0].strip().lower()
        kind = "flat" if key in _FLAT_KEYS else "wall"
        if slots.get(name) != "flat":  # a name on a floor anywhere is drawn as a flat
            slots[name] = kind
    return slots


def _pool(kind: str) -> list[str]:
    names = flat_names() if kind == "flat" else wall_texture_names()
    return sorted(n for n in names if not n.startswith(("SKY", "F_SKY")))


def draw_look(
    scenario: str, rng: np.random.Generator, light: tuple[int, int] = (120, 255)
) -> Appearance:
    """One random look of ``scenario``: every slot a random name of its kind, light in
    ``light`` (inclusive)."""
    lo, hi = light
    if not 0 <= lo <= hi <= 255:
        raise EnvironmentSpecError(
            f"family.light: expected 0 <= low <= high <= 255, got [{lo}, {hi}]"
        )
    pools = {kind: _pool(kind) for kind in ("wall", "flat")}
    null = null_wall_texture()

    def pick(kind: str) -> str:
        pool = pools[kind]
        i = int(rng.integers(len(pool)))
        # the null texture renders as nothing: take the next name instead, without a further
        # draw, so every look that never drew it stays what it was
        return pool[(i + 1) % len(pool)] if pool[i] == null else pool[i]

    textures = {slot: pick(kind) for slot, kind in texture_slots(scenario).items()}
    return Appearance(textures=textures, light=int(rng.integers(lo, hi + 1)))


#: Named seed streams (seeds.py): a family's looks and the unseen looks never share a draw.
FAMILY_STREAM, UNSEEN_STREAM = "family_look", "unseen_look"


def draw_looks(
    scenario: str,
    count: int,
    seed: int,
    light: tuple[int, int] = (120, 255),
    stream: str = FAMILY_STREAM,
) -> list[Appearance]:
    """``count`` looks, look i drawn from ``seed_for(stream, seed, look=i)`` (so a family of
    M looks is the first M looks of a larger one with the same seed)."""
    return [
        draw_look(scenario, np.random.default_rng(seed_for(stream, seed, look=i)), light)
        for i in range(count)
    ]
