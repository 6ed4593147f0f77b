"""Appearance variants of a bundled scenario: the UDMF TEXTMAP rewrite and the repacked PWAD.

TEXTMAP is plain text, so an appearance (a texture map ``OLD -> NEW`` and a light level) is
applied by rewriting the values of ``texturetop``, ``texturemiddle``, ``texturebottom``,
``texturefloor``, ``textureceiling`` and ``lightlevel`` and repacking the PWAD. Geometry,
things, scripts and nodes are untouched, so every variant of one scenario moves exactly the
same.

Texture names are checked against the bundled ``freedoom2.wad`` (GZDoom draws wall textures and
flats on walls, floors and ceilings alike). ViZDoom itself renders an unknown name as a
checkerboard without complaint, so an unknown name here raises
:class:`~tem_continual.errors.EnvironmentSpecError` with suggestions.

Generated WADs are cached under ``$TEM_CONTINUAL_CACHE/wads`` (default
``~/.cache/tem-continual/wads``), named by a hash of the scenario file and the appearance.
"""

from __future__ import annotations

import difflib
import hashlib
import json
import re
from pathlib import Path

from tem_continual.atomic import write_atomic
from tem_continual.cache import cache_root
from tem_continual.envs.pwad import (
    flat_names,
    null_wall_texture,
    scenario_map,
    scenario_wad,
    wall_texture_names,
)
from tem_continual.errors import EnvironmentSpecError
from tem_continual.protocol import Appearance

__all__ = [
    "appearance_key",
    "appearance_wad",
    "build_wad",
    "check_appearance",
    "normalise",
    "rewrite_textmap",
    "scenario_textures",
    "udmf_blocks",
    "unquote",
]

_TEXTURE_KEYS = ("texturetop", "texturemiddle", "texturebottom", "texturefloor", "textureceiling")
_TEXTURE_RE = re.compile(
    r"(\b(?:" + "|".join(_TEXTURE_KEYS) + r')\s*=\s*")([^"]*)(")', re.IGNORECASE
)
_BLOCK_RE = re.compile(r"\b([A-Za-z_]\w*)\s*(?://[^\n]*\s*|/\*.*?\*/\s*)*\{([^{}]*)\}", re.DOTALL)
_ASSIGN_RE = re.compile(r'\b([A-Za-z_]\w*)\s*=\s*("(?:[^"\\]|\\.)*"|[^;{}]*?)\s*;')
_LIGHT_RE = re.compile(r"(\blightlevel\s*=\s*)([^;]*)(;)", re.IGNORECASE)
# The WAD layout version: bump when the rewrite changes, so cached WADs are regenerated.
_WAD_FORMAT = 1


def unquote(value: str) -> str:
    if len(value) >= 2 and value[0] == '"' and value[-1] == '"':
        return value[1:-1].replace('\\"', '"').replace("\\\\", "\\")
    return value


def udmf_blocks(text: str) -> list[tuple[str, dict[str, str], tuple[int, int]]]:
    """UDMF blocks in order: (kind, {key: raw value}, (start, end) of the block body)."""
    out = []
    for m in _BLOCK_RE.finditer(text):
        body = m.group(2)
        fields = {a.group(1).lower(): a.group(2) for a in _ASSIGN_RE.finditer(body)}
        out.append((m.group(1).lower(), fields, m.span(2)))
    return out


def scenario_textures(scenario: str) -> dict[str, int]:
    """Texture and flat names a scenario's map uses (upper case) -> number of uses."""
    _, _, text = scenario_map(scenario)
    counts: dict[str, int] = {}
    for m in _TEXTURE_RE.finditer(text):
        name = m.group(2).upper()
        if name and name != "-":
            counts[name] = counts.get(name, 0) + 1
    return counts


def _suggest(name: str, pool: frozenset[str] | set[str] | list[str], n: int = 5) -> str:
    close = difflib.get_close_matches(name.upper(), sorted(pool), n=n, cutoff=0.6)
    return f"; close matches: {', '.join(close)}" if close else ""


def normalise(scenario: str, appearance: Appearance) -> tuple[dict[str, str], int | None]:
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
        if value == null_wall_texture() and value not in flat_names():
            raise EnvironmentSpecError(
                f"appearance.textures.{old}: {new!r} is the engine's null texture (the first "
                "of TEXTURE1), drawn as nothing; choose another"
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
    normalise(scenario, appearance)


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
    for kind, fields, (start, end) in udmf_blocks(text):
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
    data, _, _ = scenario_map(scenario)
    textures, light = normalise(scenario, appearance)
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
    _, wad, text = scenario_map(scenario)
    textures, light = normalise(scenario, appearance)
    new_text = rewrite_textmap(text, textures, light)
    return wad.replace("TEXTMAP", new_text.encode("latin-1")).pack()


def appearance_wad(scenario: str, appearance: Appearance, cache: Path | None = None) -> Path:
    """Path of the scenario's WAD with ``appearance`` applied, generated once into the cache.

    The original scenario file is returned for an empty appearance. Files are written
    atomically (temp file, fsync, rename), so concurrent callers never see half a WAD.
    """
    textures, light = normalise(scenario, appearance)
    if not textures and light is None:
        return scenario_wad(scenario)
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
