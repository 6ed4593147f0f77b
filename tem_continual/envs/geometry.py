"""The 2-D layout of a scenario's UDMF map, for the explorer's coverage and the map drawings."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tem_continual.envs.pwad import scenario_map
from tem_continual.envs.textmap import normalise, rewrite_textmap, udmf_blocks, unquote
from tem_continual.protocol import Appearance

__all__ = ["MapGeometry", "geometry_from_textmap", "map_geometry"]


@dataclass(frozen=True)
class MapGeometry:
    """The 2-D layout of a UDMF map.

    ``lines`` is (L, 4) float64 ``x1, y1, x2, y2``; ``blocking[l]`` is True for walls the
    player cannot cross (one-sided or flagged blocking); ``front_sector``/``back_sector`` give
    each line's sectors (-1 for none); ``line_textures[l]`` is the line's most visible wall
    texture (middle, else top, else bottom; "" if none), ``sector_floors`` each sector's floor
    flat, ``sector_lights`` its light level, ``things`` (T, 3) the things' ``x, y, type``.
    """

    lines: np.ndarray
    blocking: np.ndarray
    front_sector: np.ndarray
    back_sector: np.ndarray
    line_textures: tuple[str, ...]
    sector_floors: tuple[str, ...]
    sector_lights: tuple[int, ...]
    things: np.ndarray

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        xs = self.lines[:, [0, 2]]
        ys = self.lines[:, [1, 3]]
        return float(xs.min()), float(ys.min()), float(xs.max()), float(ys.max())

    def sector_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Index of the sector containing each point (even-odd rule per sector), -1 outside."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        out = np.full(x.shape, -1, dtype=np.int64)
        n_sectors = len(self.sector_floors)
        x1, y1, x2, y2 = self.lines.T
        # a horizontal ray to +x crosses segment l if y is between its end points
        crosses = ((y1[None, :] > y.reshape(-1, 1)) != (y2[None, :] > y.reshape(-1, 1))) & (
            x.reshape(-1, 1)
            < x1[None, :]
            + (y.reshape(-1, 1) - y1[None, :])
            * (x2 - x1)[None, :]
            / np.where(y2 == y1, 1.0, y2 - y1)[None, :]
        )
        for s in range(n_sectors):
            mine = (self.front_sector == s) ^ (self.back_sector == s)
            inside = (crosses[:, mine].sum(axis=1) % 2) == 1
            out.reshape(-1)[inside & (out.reshape(-1) < 0)] = s
        return out

    def wall_distance(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Distance from each point to the nearest blocking line."""
        px = np.asarray(x, dtype=np.float64).reshape(-1, 1)
        py = np.asarray(y, dtype=np.float64).reshape(-1, 1)
        x1, y1, x2, y2 = (c[None, :] for c in self.lines[self.blocking].T)
        dx, dy = x2 - x1, y2 - y1
        length2 = np.maximum(dx * dx + dy * dy, 1e-12)
        t = np.clip(((px - x1) * dx + (py - y1) * dy) / length2, 0.0, 1.0)
        d = np.hypot(px - (x1 + t * dx), py - (y1 + t * dy))
        return d.min(axis=1).reshape(np.shape(x))


def _int(value: str | None, default: int) -> int:
    try:
        return int(float(value)) if value is not None else default
    except ValueError:
        return default


def _truthy(value: str | None) -> bool:
    return value is not None and value.strip().lower() == "true"


def geometry_from_textmap(text: str) -> MapGeometry:
    """Parse vertices, linedefs, sidedefs, sectors and things of a UDMF TEXTMAP."""
    verts: list[tuple[float, float]] = []
    lines_raw: list[dict[str, str]] = []
    sides: list[dict[str, str]] = []
    sectors: list[dict[str, str]] = []
    things: list[tuple[float, float, float]] = []
    for kind, fields, _ in udmf_blocks(text):
        if kind == "vertex":
            verts.append((float(fields.get("x", 0)), float(fields.get("y", 0))))
        elif kind == "linedef":
            lines_raw.append(fields)
        elif kind == "sidedef":
            sides.append(fields)
        elif kind == "sector":
            sectors.append(fields)
        elif kind == "thing":
            things.append(
                (
                    float(fields.get("x", 0)),
                    float(fields.get("y", 0)),
                    float(_int(fields.get("type"), 0)),
                )
            )
    coords, blocking, front, back, textures = [], [], [], [], []
    for f in lines_raw:
        v1, v2 = _int(f.get("v1"), 0), _int(f.get("v2"), 0)
        coords.append((*verts[v1], *verts[v2]))
        sf, sb = _int(f.get("sidefront"), -1), _int(f.get("sideback"), -1)
        front.append(_int(sides[sf].get("sector"), -1) if 0 <= sf < len(sides) else -1)
        back.append(_int(sides[sb].get("sector"), -1) if 0 <= sb < len(sides) else -1)
        blocking.append(sb < 0 or _truthy(f.get("blocking")) or _truthy(f.get("blockplayers")))
        tex = ""
        if 0 <= sf < len(sides):
            for key in ("texturemiddle", "texturetop", "texturebottom"):
                name = unquote(sides[sf].get(key, '"-"')).upper()
                if name and name != "-":
                    tex = name
                    break
        textures.append(tex)
    return MapGeometry(
        lines=np.asarray(coords, dtype=np.float64).reshape(-1, 4),
        blocking=np.asarray(blocking, dtype=bool),
        front_sector=np.asarray(front, dtype=np.int64),
        back_sector=np.asarray(back, dtype=np.int64),
        line_textures=tuple(textures),
        sector_floors=tuple(unquote(s.get("texturefloor", '"-"')).upper() for s in sectors),
        sector_lights=tuple(_int(s.get("lightlevel"), 160) for s in sectors),
        things=np.asarray(things, dtype=np.float64).reshape(-1, 3),
    )


def map_geometry(scenario: str, appearance: Appearance | None = None) -> MapGeometry:
    """The layout of a scenario's map, with the appearance's textures and light if given."""
    _, _, text = scenario_map(scenario)
    if appearance is not None:
        textures, light = normalise(scenario, appearance)
        text = rewrite_textmap(text, textures, light)
    return geometry_from_textmap(text)
