"""Row digests: every catalogue row carries the sha256 of its own content.

A bit flipped in ``store.db`` (a text, a number, a flag) changes what a row holds but not its
digest, so ``verify`` finds it and ``load`` refuses the row instead of returning silently
changed data. The digest is the sha256 of ``"tem-continual row v1\n"`` and the JSON list
``[table, [column, value], ...]`` over the columns below, in this order (compact separators,
ASCII escapes), with values as the database returns them (text, integers, booleans, null).

``heads`` has two: ``row_digest`` over what is fixed when the version is saved (it is written
into the head's blob too, linking the file to its row) and ``state_digest`` over
``row_digest`` and what changes later (metrics, the soft-delete flag).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from typing import Any

PREFIX = b"tem-continual row v1\n"

COLUMNS: dict[str, tuple[str, ...]] = {
    "cores": ("id", "architecture", "blob_sha256", "blob_size", "n_params", "created_at", "tags"),
    "core_keys": ("key", "core_id", "created_at"),
    "environments": ("name", "next_version", "created_at"),
    "heads": (
        "env",
        "version",
        "core_id",
        "architecture",
        "created_at",
        "protocol_name",
        "protocol",
        "provenance",
        "parent_env",
        "parent_version",
        "n_params",
    ),
    "heads_state": ("row_digest", "metrics", "deleted", "deleted_at"),
}


def digest(table: str, values: Mapping[str, Any]) -> str:
    """The digest of ``values`` (a row's mapping, or the values about to be inserted)."""
    items = [table] + [[c, values[c]] for c in COLUMNS[table]]
    text = json.dumps(items, separators=(",", ":"), ensure_ascii=True, default=repr)
    return hashlib.sha256(PREFIX + text.encode("ascii")).hexdigest()


def state_digest(values: Mapping[str, Any]) -> str:
    """A head's ``state_digest``; ``deleted`` enters as a boolean."""
    return digest("heads_state", {**values, "deleted": bool(values["deleted"])})
