"""Environment names: they become store keys and file-name parts, so they are checked once here."""

from __future__ import annotations

import re

from tem_continual.errors import InvalidNameError

NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


def check_name(name: object, where: str = "environment name", kind: str = "environment") -> str:
    """Return ``name`` if it matches ``^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$``, else raise.

    The pattern admits no path separator and no leading dot, so no name can reach outside the
    store's directory.
    """
    if not isinstance(name, str):
        raise InvalidNameError(f"{where}: expected a string, got {type(name).__name__} {name!r}")
    if NAME_PATTERN.fullmatch(name) is None:
        raise InvalidNameError(
            f"{where}: {name!r} is not a valid {kind} name; names match "
            f"^[A-Za-z0-9][A-Za-z0-9_.-]{{0,63}}$ (letters, digits, '_', '.', '-'; "
            "first a letter or digit; at most 64 characters)"
        )
    return name
