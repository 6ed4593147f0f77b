"""WAD files: PWAD/IWAD reading and writing, and the WADs bundled with the vizdoom wheel.

Every scenario bundled with the ``vizdoom`` wheel is a PWAD holding one UDMF map: the lumps
``MAP01, TEXTMAP, BEHAVIOR, ..., ENDMAP``. :class:`Wad` reads and repacks such a file (an
unchanged repack is byte-identical to the original). The bundled ``freedoom2.wad`` is the game's
IWAD; its directory gives the known wall textures (TEXTURE1/2) and flats (between
``F_START``/``F_END``), against which appearances are checked.
"""

from __future__ import annotations

import difflib
import functools
import struct
from dataclasses import dataclass
from pathlib import Path

from tem_continual.errors import EnvironmentSpecError

__all__ = [
    "Wad",
    "available_scenarios",
    "flat_names",
    "flats",
    "freedoom_directory",
    "freedoom_path",
    "scenario_cfg",
    "scenario_map",
    "scenario_wad",
    "wall_texture_names",
    "wall_textures",
]

HEADER = struct.Struct("<4sii")
ENTRY = struct.Struct("<ii8s")


@dataclass
class Wad:
    """A WAD's lumps in directory order; ``pack()`` writes them back header, data, directory."""

    ident: bytes
    lumps: list[tuple[str, bytes]]

    @classmethod
    def read(cls, data: bytes, source: str = "WAD") -> Wad:
        if len(data) < HEADER.size:
            raise EnvironmentSpecError(f"{source}: not a WAD ({len(data)} bytes)")
        ident, count, offset = HEADER.unpack_from(data, 0)
        if ident not in (b"PWAD", b"IWAD"):
            raise EnvironmentSpecError(f"{source}: not a WAD (magic {ident!r})")
        if count < 0 or offset < 0 or offset + count * ENTRY.size > len(data):
            raise EnvironmentSpecError(f"{source}: WAD directory lies outside the file")
        lumps = []
        for i in range(count):
            pos, size, raw = ENTRY.unpack_from(data, offset + i * ENTRY.size)
            if pos < 0 or size < 0 or pos + size > len(data):
                raise EnvironmentSpecError(f"{source}: lump {i} lies outside the file")
            name = raw.split(b"\0", 1)[0].decode("latin-1")
            lumps.append((name, data[pos : pos + size]))
        return cls(ident, lumps)

    def pack(self) -> bytes:
        out = bytearray(HEADER.size)
        entries = []
        for name, data in self.lumps:
            entries.append(ENTRY.pack(len(out), len(data), name.encode("latin-1")))
            out += data
        HEADER.pack_into(out, 0, self.ident, len(self.lumps), len(out))
        for e in entries:
            out += e
        return bytes(out)

    def lump(self, name: str) -> bytes:
        for n, data in self.lumps:
            if n == name:
                return data
        raise KeyError(name)

    def replace(self, name: str, data: bytes) -> Wad:
        """This WAD with the FIRST lump called ``name`` replaced (a WAD of several maps has a
        TEXTMAP per map: only the first map's, the one read and rewritten, is changed)."""
        names = [n for n, _ in self.lumps]
        if name not in names:
            raise KeyError(name)
        i = names.index(name)
        return Wad(self.ident, [*self.lumps[:i], (name, data), *self.lumps[i + 1 :]])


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


def scenario_wad(scenario: str) -> Path:
    """Path of a bundled scenario's WAD; an unknown name lists the bundled ones."""
    import vizdoom

    known = available_scenarios()
    if scenario not in known:
        close = difflib.get_close_matches(str(scenario), known, n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise EnvironmentSpecError(
            f"unknown scenario {scenario!r}{hint} (bundled UDMF scenarios: {', '.join(known)})"
        )
    return Path(vizdoom.scenarios_path) / f"{scenario}.wad"


def scenario_cfg(scenario: str) -> Path:
    """Path of a bundled scenario's .cfg (buttons, timeout and rewards of the original task)."""
    return scenario_wad(scenario).with_suffix(".cfg")


@functools.lru_cache(maxsize=8)
def scenario_map(scenario: str) -> tuple[bytes, Wad, str]:
    """A bundled scenario's file bytes, its WAD and its TEXTMAP text (read once, cached)."""
    path = scenario_wad(scenario)
    data = path.read_bytes()
    wad = Wad.read(data, str(path))
    text = wad.lump("TEXTMAP").decode("latin-1")
    return data, wad, text


@functools.lru_cache(maxsize=2)
def freedoom_directory(path: str) -> tuple[list[tuple[str, int, int]], dict[str, bytes]]:
    """The IWAD's directory and the few small lumps we read (TEXTUREx, PNAMES, PLAYPAL)."""
    with open(path, "rb") as f:
        _, count, offset = HEADER.unpack(f.read(HEADER.size))
        f.seek(offset)
        raw = f.read(count * ENTRY.size)
        entries = []
        for i in range(count):
            pos, size, name = ENTRY.unpack_from(raw, i * ENTRY.size)
            entries.append((name.split(b"\0", 1)[0].decode("latin-1").upper(), pos, size))
        small = {}
        for name, pos, size in entries:
            if name in ("TEXTURE1", "TEXTURE2", "PNAMES", "PLAYPAL"):
                f.seek(pos)
                small[name] = f.read(size)
    return entries, small


@functools.lru_cache(maxsize=2)
def wall_textures(path: str) -> dict[str, list[tuple[int, int, int]]]:
    """Wall texture name -> its patches (x offset, y offset, patch number); also gives size."""
    _, small = freedoom_directory(path)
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
def flats(path: str) -> dict[str, tuple[int, int]]:
    entries, _ = freedoom_directory(path)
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
    return frozenset(wall_textures(str(freedoom_path())))


def null_wall_texture() -> str:
    """The first TEXTURE1 entry of freedoom2.wad (AASHITTY): the engine's "no texture",
    drawn as nothing (a wall of it renders black), so no look may use it."""
    return next(iter(wall_textures(str(freedoom_path()))))


def flat_names() -> frozenset[str]:
    """Flat names of the bundled freedoom2.wad (between F_START and F_END), upper case."""
    return frozenset(flats(str(freedoom_path())))
