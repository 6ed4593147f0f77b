"""Mean colours of freedoom2.wad's wall textures and flats, decoded from the palette (for maps).

Flats are raw 64 x 64 palette indices; wall textures are built from patches in Doom's picture
format (column posts), listed in TEXTURE1/2 and named through PNAMES; PLAYPAL's first palette
turns indices into RGB.
"""

from __future__ import annotations

import functools
import struct

import numpy as np

from tem_continual.envs.pwad import flats, freedoom_directory, freedoom_path, wall_textures

__all__ = ["texture_colours"]


def _palette(path: str) -> np.ndarray:
    _, small = freedoom_directory(path)
    return np.frombuffer(small["PLAYPAL"][: 256 * 3], dtype=np.uint8).reshape(256, 3)


def _patch_pixels(data: bytes) -> list[int]:
    """Palette indices of a Doom picture (column posts), opaque pixels only."""
    if len(data) < 8:
        return []
    width, _height = struct.unpack_from("<hh", data, 0)
    if width <= 0 or 8 + 4 * width > len(data):
        return []
    cols = struct.unpack_from(f"<{width}I", data, 8)
    out: list[int] = []
    for off in cols:
        while 0 <= off < len(data) and data[off] != 0xFF:
            if off + 3 > len(data):
                break
            length = data[off + 1]
            out.extend(data[off + 3 : off + 3 + length])
            off += length + 4
    return out


@functools.lru_cache(maxsize=512)
def _colour(path: str, name: str) -> tuple[float, float, float]:
    entries, small = freedoom_directory(path)
    pal = _palette(path).astype(np.float64) / 255.0
    flat_lumps = flats(path)
    with open(path, "rb") as f:
        if name in flat_lumps:
            pos, size = flat_lumps[name]
            f.seek(pos)
            idx = np.frombuffer(f.read(size), dtype=np.uint8)
            return tuple(pal[idx].mean(axis=0))  # type: ignore[return-value]
        walls = wall_textures(path)
        if name not in walls:
            return (0.5, 0.5, 0.5)
        pnames = small["PNAMES"]
        (n,) = struct.unpack_from("<i", pnames, 0)
        index = {e[0]: (e[1], e[2]) for e in entries}
        pixels: list[int] = []
        for _x, _y, p in walls[name][1:]:
            if not 0 <= p < n:
                continue
            pname = pnames[4 + 8 * p : 12 + 8 * p].split(b"\0", 1)[0].decode("latin-1").upper()
            if pname not in index:
                continue
            pos, size = index[pname]
            f.seek(pos)
            pixels.extend(_patch_pixels(f.read(size)))
    if not pixels:
        return (0.5, 0.5, 0.5)
    return tuple(pal[np.asarray(pixels, dtype=np.int64)].mean(axis=0))  # type: ignore[return-value]


def texture_colours(names: list[str] | tuple[str, ...]) -> dict[str, tuple[float, float, float]]:
    """Mean RGB colour in [0, 1] of each wall texture or flat (grey for unknown names)."""
    path = str(freedoom_path())
    return {n: _colour(path, n.upper()) for n in names}
