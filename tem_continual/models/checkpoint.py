"""Model checkpoints: one safetensors file per environment model, its architecture inside.

The one format for a whole model (TEM or the Oh baseline) on disk: the state dict as
safetensors, and one metadata key, ``tem-continual``, holding a JSON object with the format
name and the architecture (``kind`` says which model to rebuild). One key, because safetensors
writes several metadata keys in no fixed order and the bytes must be the same for the same
tensors. Files are written atomically; nothing is pickled. The store's blobs use the same
low-level encoding (:func:`encode_tensors` / :func:`decode_tensors`) with their own JSON object.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar, overload

import torch

from tem_continual.atomic import write_atomic
from tem_continual.errors import TemContinualError
from tem_continual.models.oh import OhArchitecture, OhModel
from tem_continual.models.tem import TEM, TEMArchitecture

#: The one safetensors metadata key this project writes (a JSON object).
META_KEY = "tem-continual"
#: The ``format`` of a whole-model checkpoint.
FORMAT = "tem-continual/model"
#: The key the baseline checkpoints of earlier runs used (architecture JSON alone).
_LEGACY_KEY = "architecture"

Model = TEM | OhModel
M = TypeVar("M", TEM, OhModel)


def encode_tensors(tensors: Mapping[str, torch.Tensor], info: Mapping[str, Any]) -> bytes:
    """torch tensors + a JSON object -> safetensors bytes, the same for the same inputs."""
    from safetensors.torch import save

    plain = {k: v.detach().to("cpu").contiguous().clone() for k, v in tensors.items()}
    meta = {META_KEY: json.dumps(dict(info), sort_keys=True, separators=(",", ":"))}
    return save(plain, metadata=meta)


def decode_tensors(data: bytes, source: str) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """safetensors bytes -> (tensors, raw metadata); ``source`` names the file in errors."""
    from safetensors.torch import load

    try:
        tensors = load(data)
        n = int.from_bytes(data[:8], "little")
        meta = json.loads(data[8 : 8 + n].decode("utf-8")).get("__metadata__") or {}
    except Exception as exc:  # safetensors raises its own types on any malformed file
        raise TemContinualError(f"{source}: not a readable safetensors file ({exc})") from None
    if not isinstance(meta, dict):
        raise TemContinualError(f"{source}: safetensors metadata is not a mapping")
    return tensors, meta


def build(architecture: Any, source: str) -> Model:
    """An untrained model of the architecture's ``kind`` ('tem' or 'oh')."""
    if not isinstance(architecture, Mapping):
        raise TemContinualError(f"{source}: architecture: expected a mapping, got {architecture!r}")
    kind = architecture.get("kind")
    if kind not in ("tem", "oh"):
        raise TemContinualError(f"{source}: architecture kind {kind!r} is neither 'tem' nor 'oh'")
    try:
        if kind == "tem":
            return TEM(TEMArchitecture.from_dict(dict(architecture), source=source))
        return OhModel(OhArchitecture.from_dict(dict(architecture), source=source))
    except (ValueError, RuntimeError, OverflowError) as exc:  # sizes that build no model
        raise TemContinualError(
            f"{source}: architecture does not build a model ({type(exc).__name__}: {exc})"
        ) from None


def encode(model: Model) -> bytes:
    """A model -> checkpoint bytes (state dict + architecture JSON)."""
    return encode_tensors(
        model.state_dict(), {"format": FORMAT, "architecture": model.arch.to_dict()}
    )


def decode(data: bytes, source: str = "checkpoint") -> Model:
    """Checkpoint bytes -> the model, in eval mode; anything else raises naming ``source``."""
    tensors, meta = decode_tensors(data, source)
    architecture = _architecture(meta, source)
    model = build(architecture, source)
    want = model.state_dict()
    for name, t in tensors.items():  # load_state_dict would cast float16 to float32 silently
        if name in want and t.dtype != want[name].dtype:
            raise TemContinualError(
                f"{source}: tensor {name!r} is {t.dtype}, the model's is {want[name].dtype}"
            )
    try:
        model.load_state_dict(tensors)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise TemContinualError(
            f"{source}: the tensors do not fit its {architecture['kind']} architecture ({first})"
        ) from None
    return model.eval()


def save(model: Model, path: Path) -> None:
    """Write ``model`` to ``path`` atomically (a reader sees the old file or the new one)."""
    write_atomic(Path(path), encode(model))


@overload
def load(path: Path) -> Model: ...
@overload
def load(path: Path, expect: type[M]) -> M: ...
def load(path: Path, expect: type[Model] | None = None) -> Model:
    """Read a checkpoint written by :func:`save`; ``expect`` refuses another kind of model.

    Errors name the file."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise TemContinualError(f"{path}: cannot read the model checkpoint ({exc})") from None
    model = decode(data, str(path))
    if expect is not None and not isinstance(model, expect):
        raise TemContinualError(
            f"{path}: holds a {model.arch.to_dict()['kind']} model, expected {expect.__name__}"
        )
    return model


def _architecture(meta: Mapping[str, str], source: str) -> Any:
    if META_KEY in meta:
        try:
            info = json.loads(meta[META_KEY])
        except ValueError as exc:
            raise TemContinualError(
                f"{source}: metadata {META_KEY!r} is not JSON ({exc})"
            ) from None
        if not isinstance(info, dict) or info.get("format") != FORMAT:
            got = info.get("format") if isinstance(info, dict) else info
            raise TemContinualError(f"{source}: holds {got!r}, not a model checkpoint ({FORMAT!r})")
        return info.get("architecture")
    if _LEGACY_KEY in meta:  # an Oh baseline written by a run before this module existed
        try:
            return json.loads(meta[_LEGACY_KEY])
        except ValueError as exc:
            raise TemContinualError(
                f"{source}: metadata 'architecture' is not JSON ({exc})"
            ) from None
    raise TemContinualError(
        f"{source}: no architecture in its metadata, not a tem-continual model checkpoint"
    )
