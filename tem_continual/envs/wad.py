"""Appearance variants of a bundled ViZDoom scenario: UDMF TEXTMAP rewrite and PWAD repack.

Every scenario bundled with the ``vizdoom`` wheel is a PWAD holding one UDMF map: the lumps
``MAP01, TEXTMAP, BEHAVIOR, ..., ENDMAP``. TEXTMAP is plain text, so an appearance (a texture
map ``OLD -> NEW`` and a light level) is applied by rewriting the values of ``texturetop``,
``texturemiddle``, ``texturebottom``, ``texturefloor``, ``textureceiling`` and ``lightlevel``
and repacking the PWAD. Geometry, things, scripts and nodes are untouched, so every variant of
one scenario moves exactly the same. An unchanged repack is byte-identical to the original.

Texture names are checked against the bundled ``freedoom2.wad`` (wall textures of TEXTURE1/2
and flats between ``F_START``/``F_END``; GZDoom draws either kind on walls, floors and
ceilings). ViZDoom itself renders an unknown name as a checkerboard without complaint, so an
unknown name here raises :class:`~tem_continual.errors.EnvironmentSpecError` with suggestions.

Generated WADs are cached under ``$TEM_CONTINUAL_CACHE/wads`` (default
``~/.cache/tem-continual/wads``), named by a hash of the scenario file and the appearance.
"""

from __future__ import annotations

import difflib
import functools
import hashlib
import json
import os
import re
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tem_continual.atomic import write_atomic
from tem_continual.errors import EnvironmentSpecError
from tem_continual.protocol import Appearance

__all__ = [
    "MapGeometry",
    "Wad",
    "appearance_wad",
    "available_scenarios",
    "cache_root",
    "check_appearance",
    "flat_names",
    "freedoom_path",
    "map_geometry",
    "rewrite_textmap",
    "scenario_cfg",
    "scenario_textures",
    "scenario_wad",
    "texture_colours",
    "wall_texture_names",
]

_HEADER = struct.Struct("<4sii")
_ENTRY = struct.Struct("<ii8s")
_TEXTURE_KEYS = ("texturetop", "texturemiddle", "texturebottom", "texturefloor", "textureceiling")
_TEXTURE_RE = re.compile(
    r"(\b(?:" + "|".join(_TEXTURE_KEYS) + r')\s*=\s*")([^"]*)(")', re.IGNORECASE
)
_BLOCK_RE = re.compile(r"\b([A-Za-z_]\w*)\s*(?://[^\n]*\s*|/\*.*?\*/\s*)*\{([^{}]*)\}", re.DOTALL)
_ASSIGN_RE = re.compile(r'\b([A-Za-z_]\w*)\s*=\s*("(?:[^"\\]|\\.)*"|[^;{}]*?)\s*;')
_LIGHT_RE = re.compile(r"(\blightlevel\s*=\s*)([^;]*)(;)", re.IGNORECASE)
# The WAD layout version: bump when the rewrite changes, so cached WADs are regenerated.
_WAD_FORMAT = 1


def cache_root() -> Path:
    """The project's cache folder: ``$TEM_CONTINUAL_CACHE``, else ``~/.cache/tem-continual``."""
    env = os.environ.get("TEM_CONTINUAL_CACHE")
    root = Path(env).expanduser() if env else Path.home() / ".cache" / "tem-continual"
    return root.absolute()


# --------------------------------------------------------------------------------------------
# PWAD reading and writing


@dataclass
class Wad:
    """A WAD's lumps in directory order; ``pack()`` writes them back header, data, directory."""

    ident: bytes
    lumps: list[tuple[str, bytes]]

    @classmethod
    def read(cls, data: bytes, source: str = "WAD") -> Wad:
        if len(data) < _HEADER.size:
            raise EnvironmentSpecError(f"{source}: not a WAD ({len(data)} bytes)")
        ident, count, offset = _HEADER.unpack_from(data, 0)
        if ident not in (b"PWAD", b"IWAD"):
            raise EnvironmentSpecError(f"{source}: not a WAD (magic {ident!r})")
        if count < 0 or offset < 0 or offset + count * _ENTRY.size > len(data):
            raise EnvironmentSpecError(f"{source}: WAD directory lies outside the file")
        lumps = []
        for i in range(count):
            pos, size, raw = _ENTRY.unpack_from(data, offset + i * _ENTRY.size)
            if pos < 0 or size < 0 or pos + size > len(data):
                raise EnvironmentSpecError(f"{source}: lump {i} lies outside the file")
            name = raw.split(b"\0", 1)[0].decode("latin-1")
            lumps.append((name, data[pos : pos + size]))
        return cls(ident, lumps)

    def pack(self) -> bytes:
        out = bytearray(_HEADER.size)
        entries = []
        for name, data in self.lumps:
            entries.append(_ENTRY.pack(len(out), len(data), name.encode("latin-1")))
            out += data
        _HEADER.pack_into(out, 0, self.ident, len(self.lumps), len(out))
        for e in entries:
            out += e
        return bytes(out)

    def lump(self, name: str) -> bytes:
        for n, data in self.lumps:
            if n == name:
                return data
        raise KeyError(name)

    def replace(self, name: str, data: bytes) -> Wad:
        if name not in (n for n, _ in self.lumps):
            raise KeyError(name)
        return Wad(self.ident, [(n, data if n == name else d) for n, d in self.lumps])


# --------------------------------------------------------------------------------------------
# Bundled files


def _vizdoom_dir() -> Path:
    import vizdoom

    return Path(vizdoom.__file__).parent


def freedoom_path() -> Path:
    """The ``freedoom2.wad`` bundled with the vizdoom wheel (the game's IWAD)."""
    return _vizdoom_dir() / "freedoom2.wad"


@functools.lru_cache(maxsize=1)
def available_scenarios() -> tuple[str, ...]:
    """Names of the bundled scenarios whose WAD holds a UDMF map (TEXTMAP) and has a .cfg."""
    import vizdoom

    folder = Path(vizdoom.scenarios_path)
    names = []
    for wad in sorted(folder.glob("*.wad")):
        if not (folder / f"{wad.stem}.cfg").is_file():
            continue
        try:
            if any(n == "TEXTMAP" for n, _ in Wad.read(wad.read_bytes(), str(wad)).lumps):
                names.append(wad.stem)
        except EnvironmentSpecError:
            continue
    return tuple(names)


def _check_scenario(scenario: str) -> Path:
    import vizdoom

    known = available_scenarios()
    if scenario not in known:
        close = difflib.get_close_matches(str(scenario), known, n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise EnvironmentSpecError(
            f"unknown scenario {scenario!r}{hint} (bundled UDMF scenarios: {', '.join(known)})"
        )
    return Path(vizdoom.scenarios_path) / f"{scenario}.wad"


def scenario_wad(scenario: str) -> Path:
    """Path of a bundled scenario's WAD; an unknown name lists the bundled ones."""
    return _check_scenario(scenario)


def scenario_cfg(scenario: str) -> Path:
    """Path of a bundled scenario's .cfg (buttons, timeout and rewards of the original task)."""
    return _check_scenario(scenario).with_suffix(".cfg")


@functools.lru_cache(maxsize=8)
def _scenario(scenario: str) -> tuple[bytes, Wad, str]:
    path = _check_scenario(scenario)
    data = path.read_bytes()
    wad = Wad.read(data, str(path))
    text = wad.lump("TEXTMAP").decode("latin-1")
    return data, wad, text


@functools.lru_cache(maxsize=2)
def _freedoom_directory(path: str) -> tuple[list[tuple[str, int, int]], dict[str, bytes]]:
    """The IWAD's directory and the few small lumps we read (TEXTUREx, PNAMES, PLAYPAL)."""
    with open(path, "rb") as f:
        _, count, offset = _HEADER.unpack(f.read(_HEADER.size))
        f.seek(offset)
        raw = f.read(count * _ENTRY.size)
        entries = []
        for i in range(count):
            pos, size, name = _ENTRY.unpack_from(raw, i * _ENTRY.size)
            entries.append((name.split(b"\0", 1)[0].decode("latin-1").upper(), pos, size))
        small = {}
        for name, pos, size in entries:
            if name in ("TEXTURE1", "TEXTURE2", "PNAMES", "PLAYPAL"):
                f.seek(pos)
                small[name] = f.read(size)
    return entries, small


@functools.lru_cache(maxsize=2)
def _wall_textures(path: str) -> dict[str, list[tuple[int, int, int]]]:
    """Wall texture name -> its patches (x offset, y offset, patch number); also gives size."""
    _, small = _freedoom_directory(path)
    out: dict[str, list[tuple[int, int, int]]] = {}
    for lump in ("TEXTURE1", "TEXTURE2"):
        data = small.get(lump)
        if not data:
            continue
        (n,) = struct.unpack_from("<i", data, 0)
        offsets = struct.unpack_from(f"<{n}i", data, 4)
        for off in offsets:
            name = data[off : off + 8].split(b"\0", 1)[0].decode("latin-1").upper()
            width, height = struct.unpack_from("<hh", data, off + 12)
            (npatch,) = struct.unpack_from("<h", data, off + 20)
            patches = [(width, height, -1)]
            for j in range(npatch):
                x, y, p = struct.unpack_from("<hhh", data, off + 22 + 10 * j)
                patches.append((x, y, p))
            out.setdefault(name, patches)
    return out


@functools.lru_cache(maxsize=2)
def _flats(path: str) -> dict[str, tuple[int, int]]:
    entries, _ = _freedoom_directory(path)
    names = [e[0] for e in entries]
    out: dict[str, tuple[int, int]] = {}
    for start, end in (("F_START", "F_END"), ("FF_START", "FF_END")):
        if start in names and end in names:
            for name, pos, size in entries[names.index(start) + 1 : names.index(end)]:
                if size > 0:
                    out.setdefault(name, (pos, size))
    return out


def wall_texture_names() -> frozenset[str]:
    """Wall texture names of the bundled freedoom2.wad (TEXTURE1/TEXTURE2), upper case."""
    return frozenset(_wall_textures(str(freedoom_path())))


def flat_names() -> frozenset[str]:
    """Flat names of the bundled freedoom2.wad (between F_START and F_END), upper case."""
    return frozenset(_flats(str(freedoom_path())))


# --------------------------------------------------------------------------------------------
# TEXTMAP


def _unquote(value: str) -> str:
    if len(value) >= 2 and value[0] == '"' and value[-1] == '"':
        return value[1:-1].replace('\\"', '"').replace("\\\\", "\\")
    return value


def _blocks(text: str) -> list[tuple[str, dict[str, str], tuple[int, int]]]:
    """UDMF blocks in order: (kind, {key: raw value}, (start, end) of the block body)."""
    out = []
    for m in _BLOCK_RE.finditer(text):
        body = m.group(2)
        fields = {a.group(1).lower(): a.group(2) for a in _ASSIGN_RE.finditer(body)}
        out.append((m.group(1).lower(), fields, m.span(2)))
    return out


def scenario_textures(scenario: str) -> dict[str, int]:
    """Texture and flat names a scenario's map uses (upper case) -> number of uses."""
    _, _, text = _scenario(scenario)
    counts: dict[str, int] = {}
    for m in _TEXTURE_RE.finditer(text):
        name = m.group(2).upper()
        if name and name != "-":
            counts[name] = counts.get(name, 0) + 1
    return counts


def _suggest(name: str, pool: frozenset[str] | set[str] | list[str], n: int = 5) -> str:
    close = difflib.get_close_matches(name.upper(), sorted(pool), n=n, cutoff=0.6)
    return f"; close matches: {', '.join(close)}" if close else ""


def _normalise(scenario: str, appearance: Appearance) -> tuple[dict[str, str], int | None]:
    """Validate an appearance for a scenario; return the upper-cased texture map and light."""
    textures = appearance.textures
    if not isinstance(textures, dict):
        raise EnvironmentSpecError(
            f"appearance.textures: expected a mapping OLD -> NEW, got {textures!r}"
        )
    used = scenario_textures(scenario)
    known = wall_texture_names() | flat_names()
    out: dict[str, str] = {}
    for old, new in textures.items():
        if not isinstance(old, str) or not isinstance(new, str):
            raise EnvironmentSpecError(
                f"appearance.textures: expected texture names (strings), got {old!r}: {new!r}"
            )
        key = old.upper()
        if key not in used:
            raise EnvironmentSpecError(
                f"appearance.textures: {old!r} is not a texture of scenario {scenario!r}"
                f"{_suggest(old, set(used), 3)} (it uses: {', '.join(sorted(used))})"
            )
        value = new.upper()
        if value not in known:
            raise EnvironmentSpecError(
                f"appearance.textures.{old}: unknown texture {new!r} (not a wall texture or "
                f"flat of freedoom2.wad){_suggest(new, known)}"
            )
        if key in out and out[key] != value:
            raise EnvironmentSpecError(
                f"appearance.textures: {old!r} is mapped twice ({out[key]} and {value})"
            )
        out[key] = value
    light = appearance.light
    if light is not None and (
        isinstance(light, bool) or not isinstance(light, int) or not 0 <= light <= 255
    ):
        raise EnvironmentSpecError(
            f"appearance.light: expected an integer 0..255 or null, got {light!r}"
        )
    return out, light


def check_appearance(scenario: str, appearance: Appearance) -> None:
    """Raise EnvironmentSpecError if the appearance cannot be applied to the scenario."""
    _normalise(scenario, appearance)


def rewrite_textmap(text: str, textures: dict[str, str], light: int | None = None) -> str:
    """Rename textures (keys compared case-insensitively) and set every sector's lightlevel.

    Everything else in ``text`` is kept byte for byte; with an empty map and ``light=None`` the
    result equals ``text``.
    """
    upper = {k.upper(): v for k, v in textures.items()}

    def rename(m: re.Match[str]) -> str:
        new = upper.get(m.group(2).upper())
        return m.group(0) if new is None else f"{m.group(1)}{new}{m.group(3)}"

    if light is None:
        return _TEXTURE_RE.sub(rename, text) if upper else text
    out = []
    pos = 0
    for kind, fields, (start, end) in _blocks(text):
        if kind != "sector":
            continue
        body = text[start:end]
        if "lightlevel" in fields:
            body = _LIGHT_RE.sub(lambda m: f"{m.group(1)}{light}{m.group(3)}", body)
        else:
            body = body.rstrip("\n") + f"\nlightlevel = {light};\n"
        out.append(text[pos:start])
        out.append(body)
        pos = end
    out.append(text[pos:])
    rewritten = "".join(out)
    return _TEXTURE_RE.sub(rename, rewritten) if upper else rewritten


def appearance_key(scenario: str, appearance: Appearance) -> str:
    """sha256 naming the generated WAD: scenario file, normalised appearance, format version."""
    data, _, _ = _scenario(scenario)
    textures, light = _normalise(scenario, appearance)
    blob = json.dumps(
        {
            "format": _WAD_FORMAT,
            "scenario": scenario,
            "scenario_sha256": hashlib.sha256(data).hexdigest(),
            "textures": dict(sorted(textures.items())),
            "light": light,
        },
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()


def build_wad(scenario: str, appearance: Appearance) -> bytes:
    """The PWAD bytes of a scenario with an appearance applied (validated first)."""
    _, wad, text = _scenario(scenario)
    textures, light = _normalise(scenario, appearance)
    new_text = rewrite_textmap(text, textures, light)
    return wad.replace("TEXTMAP", new_text.encode("latin-1")).pack()


def appearance_wad(scenario: str, appearance: Appearance, cache: Path | None = None) -> Path:
    """Path of the scenario's WAD with ``appearance`` applied, generated once into the cache.

    The original scenario file is returned for an empty appearance. Files are written
    atomically (temp file, fsync, rename), so concurrent callers never see half a WAD.
    """
    textures, light = _normalise(scenario, appearance)
    if not textures and light is None:
        return _check_scenario(scenario)
    folder = (cache or cache_root()) / "wads"
    path = folder / f"{scenario}-{appearance_key(scenario, appearance)[:20]}.wad"
    data = build_wad(scenario, appearance)
    try:
        if path.is_file() and path.stat().st_size == len(data) and path.read_bytes() == data:
            return path
        write_atomic(path, data)
    except OSError as exc:
        raise EnvironmentSpecError(
            f"cannot write the generated WAD {path} ({exc.strerror or exc}); "
            "set TEM_CONTINUAL_CACHE to a folder you can write"
        ) from None
    return path


# --------------------------------------------------------------------------------------------
# Map geometry (for coverage and the map drawings)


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
    for kind, fields, _ in _blocks(text):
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
                name = _unquote(sides[sf].get(key, '"-"')).upper()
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
        sector_floors=tuple(_unquote(s.get("texturefloor", '"-"')).upper() for s in sectors),
        sector_lights=tuple(_int(s.get("lightlevel"), 160) for s in sectors),
        things=np.asarray(things, dtype=np.float64).reshape(-1, 3),
    )


def map_geometry(scenario: str, appearance: Appearance | None = None) -> MapGeometry:
    """The layout of a scenario's map, with the appearance's textures and light if given."""
    _, _, text = _scenario(scenario)
    if appearance is not None:
        textures, light = _normalise(scenario, appearance)
        text = rewrite_textmap(text, textures, light)
    return geometry_from_textmap(text)


# --------------------------------------------------------------------------------------------
# Texture colours (for the map drawings)


def _palette(path: str) -> np.ndarray:
    _, small = _freedoom_directory(path)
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
    entries, small = _freedoom_directory(path)
    pal = _palette(path).astype(np.float64) / 255.0
    flats = _flats(path)
    with open(path, "rb") as f:
        if name in flats:
            pos, size = flats[name]
            f.seek(pos)
            idx = np.frombuffer(f.read(size), dtype=np.uint8)
            return tuple(pal[idx].mean(axis=0))  # type: ignore[return-value]
        walls = _wall_textures(path)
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
