"""The project-wide cache folder (generated WADs, collected datasets)."""

from __future__ import annotations

import os
from pathlib import Path


def cache_root() -> Path:
    """The project's cache folder: ``$TEM_CONTINUAL_CACHE``, else ``~/.cache/tem-continual``."""
    env = os.environ.get("TEM_CONTINUAL_CACHE")
    root = Path(env).expanduser() if env else Path.home() / ".cache" / "tem-continual"
    return root.absolute()
