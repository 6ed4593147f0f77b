"""tem-continual: Transferable Environment Models across a sequence of visual environments.

Public names: ``load_protocol``, ``make_env``, ``HeadStore``, ``ContinualRunner``.
They are imported lazily so that ``import tem_continual`` (and the CLI's --help) stays fast.
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

_PUBLIC = {
    "load_protocol": ("tem_continual.protocol", "load_protocol"),
    "make_env": ("tem_continual.envs", "make_env"),
    "HeadStore": ("tem_continual.store", "HeadStore"),
    "ContinualRunner": ("tem_continual.runner", "ContinualRunner"),
    "TemContinualError": ("tem_continual.errors", "TemContinualError"),
}

__all__ = sorted(_PUBLIC)


def __getattr__(name: str) -> Any:
    if name in _PUBLIC:
        import importlib

        module, attr = _PUBLIC[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'tem_continual' has no attribute {name!r}")
