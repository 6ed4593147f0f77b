"""Content-addressed safetensors files: named by sha256, written atomically, re-hashed on read.

A blob lives at ``<blob_dir>/<sha[:2]>/<sha>.safetensors`` where ``sha`` is the sha256 of the
file's bytes. A write goes to a temporary name in the same directory, is fsynced, renamed onto
its final name and the directory is fsynced, so a crash leaves either the whole file or a
``.tmp`` leftover that nothing refers to. Nothing here uses pickle: tensors travel as
safetensors only, and this module reads safetensors headers itself (8-byte length + JSON) so
that hashing and checking a file needs no torch.
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import json
import os
import secrets
import struct
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tem_continual.typed import JsonObject

if TYPE_CHECKING:
    import torch

from tem_continual.errors import IntegrityError

SUFFIX = ".safetensors"
TMP_SUFFIX = ".tmp"
_SHA_CHARS = frozenset("0123456789abcdef")

# Bytes per element of every safetensors dtype.
DTYPE_SIZES = {
    "BOOL": 1,
    "U8": 1,
    "I8": 1,
    "F8_E5M2": 1,
    "F8_E4M3": 1,
    "I16": 2,
    "U16": 2,
    "F16": 2,
    "BF16": 2,
    "I32": 4,
    "U32": 4,
    "F32": 4,
    "I64": 8,
    "U64": 8,
    "F64": 8,
}
_MAX_HEADER = 100_000_000


class BadFile(ValueError):
    """A file that is not a well-formed safetensors file (the caller adds env/version/file)."""


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def is_sha256(text: object) -> bool:
    return isinstance(text, str) and len(text) == 64 and set(text) <= _SHA_CHARS


def parse_header(data: bytes) -> tuple[dict[str, JsonObject], dict[str, str], int]:
    """Check a safetensors file's framing; return (tensor entries, metadata, data start).

    Every entry is checked: a known dtype, a shape of non-negative integers, offsets inside the
    data section whose length matches dtype x shape, and no two tensors overlapping.
    """
    if len(data) < 8:
        raise BadFile(f"{len(data)} bytes, shorter than the 8-byte header length")
    (n,) = struct.unpack("<Q", data[:8])
    if n > _MAX_HEADER or 8 + n > len(data):
        raise BadFile(f"header length {n} does not fit in a file of {len(data)} bytes")
    try:
        header = json.loads(data[8 : 8 + n].decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise BadFile(f"header is not JSON ({type(exc).__name__}: {exc})") from None
    if not isinstance(header, dict):
        raise BadFile("header is not a JSON object")
    meta = header.pop("__metadata__", None) or {}
    if not isinstance(meta, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in meta.items()
    ):
        raise BadFile("__metadata__ is not a mapping of strings to strings")
    start = 8 + n
    size = len(data) - start
    spans = []
    for name, entry in header.items():
        if not isinstance(entry, dict) or set(entry) != {"dtype", "shape", "data_offsets"}:
            raise BadFile(f"tensor {name!r}: malformed entry")
        dtype, shape, offsets = entry["dtype"], entry["shape"], entry["data_offsets"]
        if not isinstance(dtype, str) or dtype not in DTYPE_SIZES:
            raise BadFile(f"tensor {name!r}: unknown dtype {dtype!r}")
        if not isinstance(shape, list) or not all(
            isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape
        ):
            raise BadFile(f"tensor {name!r}: malformed shape {shape!r}")
        if (
            not isinstance(offsets, list)
            or len(offsets) != 2
            or not all(isinstance(o, int) and not isinstance(o, bool) for o in offsets)
            or not 0 <= offsets[0] <= offsets[1] <= size
        ):
            raise BadFile(f"tensor {name!r}: offsets {offsets!r} outside the data section")
        count = 1
        for d in shape:
            count *= d
        if offsets[1] - offsets[0] != count * DTYPE_SIZES[dtype]:
            raise BadFile(f"tensor {name!r}: {offsets[1] - offsets[0]} bytes for {dtype} {shape}")
        spans.append((offsets[0], offsets[1], name))
    spans.sort()
    for (_, end, a), (begin, _, b) in itertools.pairwise(spans):
        if begin < end:
            raise BadFile(f"tensors {a!r} and {b!r} overlap")
    return header, meta, start


def tensor_digest(data: bytes, architecture_json: str) -> str:
    """The content address of a set of tensors: sha256 over the architecture and the tensors.

    Canonical order: the architecture JSON, then for each tensor sorted by name its name, dtype,
    shape, byte length and raw little-endian bytes. The safetensors metadata and the order of
    tensors in the file do not enter, so the id depends on the weights, not on the encoder.
    """
    header, _, start = parse_header(data)
    h = hashlib.sha256()
    h.update(b"tem-continual tensors v1\n")
    h.update(architecture_json.encode("utf-8") + b"\n")
    for name in sorted(header):
        e = header[name]
        b, end = e["data_offsets"]
        h.update(json.dumps([name, e["dtype"], e["shape"], end - b]).encode("utf-8") + b"\n")
        h.update(data[start + b : start + end])
    return h.hexdigest()


#: The one safetensors metadata key the store writes: a JSON object (format, core_id,
#: architecture; for heads also env, version and row_digest, the digest of the catalogue row
#: the file belongs to). One key, because safetensors writes several metadata keys in no fixed
#: order, and a blob's name must be the same for the same tensors. The same key and encoding as
#: :mod:`tem_continual.models.checkpoint` (kept here so checks need no torch).
META_KEY = "tem-continual"


def head_info(
    core_id: str, architecture: Any, env: str, version: int, row_digest: str
) -> JsonObject:
    """The metadata of a head's file: the format and the row (env, version, digest) it is for."""
    return {
        "format": "tem-continual/head",
        "core_id": core_id,
        "architecture": architecture,
        "env": env,
        "version": version,
        "row_digest": row_digest,
    }


def owner_problem(info: Mapping[str, Any], env: str, version: int, row_digest: str) -> str | None:
    """Why a head file's metadata does not name the row (env, version, digest), or None.

    Files written before schema 3 name their environment and core but no version or digest;
    what they do name must match.
    """
    if info.get("env") != env:
        return f"file belongs to environment {info.get('env')!r}, not to {env!r}"
    if "version" in info and info["version"] != version:
        return f"file belongs to version {info['version']!r} of {env!r}, not to {version}"
    if "row_digest" in info and info["row_digest"] != row_digest:
        return "file names another row (its row_digest differs from the version's)"
    return None


def encode(tensors: Mapping[str, Any], info: Mapping[str, Any]) -> bytes:
    """torch tensors -> safetensors bytes, deterministic for the same tensors and ``info``."""
    from tem_continual.models.checkpoint import encode_tensors  # the one encoding; needs torch

    return encode_tensors(tensors, info)


def file_info(meta: Mapping[str, str]) -> JsonObject:
    """The store's JSON object in a file's metadata ({} when absent or malformed)."""
    try:
        info = json.loads(meta.get(META_KEY, "{}"))
    except (ValueError, RecursionError):
        return {}
    return info if isinstance(info, dict) else {}


def decode(data: bytes) -> dict[str, torch.Tensor]:
    """safetensors bytes (already checked with :func:`parse_header`) -> torch tensors."""
    from tem_continual.models.checkpoint import decode_tensors

    return decode_tensors(data, "blob")[0]


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class BlobDir:
    """The directory of blobs; every method takes the blob's sha256 and expected size."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)

    def path(self, sha: str) -> Path:
        if not is_sha256(sha):
            raise IntegrityError(f"{sha!r} is not a sha256 hex digest")
        return self.root / sha[:2] / f"{sha}{SUFFIX}"

    def put(self, data: bytes) -> tuple[str, int]:
        """Store ``data`` under its sha256 (once); return (sha256, size)."""
        sha = sha256_hex(data)
        final = self.path(sha)
        if final.exists():
            with contextlib.suppress(OSError):
                if final.stat().st_size == len(data) and sha256_hex(final.read_bytes()) == sha:
                    # young again: `verify --clean` spares files younger than its age guard,
                    # and this one is about to be named by a row (an orphan until then)
                    os.utime(final)
                    return sha, len(data)
        shard = final.parent
        if not shard.is_dir():
            self.root.mkdir(parents=True, exist_ok=True)
            shard.mkdir(exist_ok=True)
            _fsync_dir(self.root)
        tmp = shard / f".{sha}.{os.getpid()}.{secrets.token_hex(4)}{TMP_SUFFIX}"
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]
            os.fsync(fd)
        except BaseException:
            os.close(fd)
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise
        os.close(fd)
        os.replace(tmp, final)
        _fsync_dir(shard)
        return sha, len(data)

    def fetch(self, sha: str, size: int) -> tuple[bytes, str | None]:
        """(bytes, None) for an intact blob, else (b"", what is wrong): the one blob check."""
        if not is_sha256(sha):
            return b"", f"recorded sha256 {str(sha)[:80]!r} is malformed"
        path = self.path(sha)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            return b"", "missing"
        except OSError as exc:
            return b"", f"cannot be read ({exc})"
        problem = check_bytes(data, sha, size)
        return (b"", problem) if problem else (data, None)

    def read(self, sha: str, size: int, what: str) -> bytes:
        """The verified bytes of a blob; ``what`` names its owner in errors (env and version)."""
        data, problem = self.fetch(sha, size)
        if problem:
            shown = self.path(sha) if is_sha256(sha) else "(none)"
            raise IntegrityError(f"{what}: file {shown}: {problem}")
        return data

    def problem(self, sha: str, size: int) -> str | None:
        """What is wrong with a stored blob, or None when it is present and intact."""
        return self.fetch(sha, size)[1]

    def temporaries(self) -> Iterator[Path]:
        """Leftover temporary files of interrupted writes (harmless; ``clean`` removes them)."""
        if not self.root.is_dir():
            return
        for shard in sorted(self.root.iterdir()):
            if shard.is_dir():
                yield from sorted(shard.glob(f".*{TMP_SUFFIX}"))

    def files(self) -> Iterator[Path]:
        """Every finished blob file (temporary leftovers of interrupted writes excluded)."""
        if not self.root.is_dir():
            return
        for shard in sorted(self.root.iterdir()):
            if shard.is_dir():
                yield from sorted(shard.glob(f"*{SUFFIX}"))


def check_bytes(data: bytes, sha: str, size: int) -> str | None:
    if len(data) < size:
        return f"truncated: {len(data)} of {size} bytes"
    if len(data) != size:
        return f"wrong size: {len(data)} bytes, expected {size}"
    got = sha256_hex(data)
    if got != sha:
        return f"sha256 mismatch: expected {sha}, got {got}"
    return None
