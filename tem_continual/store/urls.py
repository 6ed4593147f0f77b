"""Store locations as they may be shown: every secret in a URL masked, parsed or not.

Database URLs carry passwords in the user part (``postgresql://u:PASSWORD@host/db``) and in
query parameters (``?password=...``, ``?sslpassword=...``). Every message, log line, report and
JSON output of the store shows a location through :func:`mask_secrets`, which works on any
text, including URLs SQLAlchemy's parser rejects, so a typo in a port never prints a password.
"""

from __future__ import annotations

import re

MASK = "***"

# scheme://user:PASSWORD@... : from the first ':' after the user up to the last '@' of the token
_USERINFO = re.compile(r"(?i)([a-z][a-z0-9+.\-]*://[^\s:/?#@]*:)[^\s]*@")
# ?password=... &sslpassword=... ;token=... (any parameter whose name suggests a secret)
_QUERY = re.compile(
    r"(?i)((?:^|[?&;\s])[a-z_]*(?:password|passwd|pwd|pass|secret|token|key|auth|credential)"
    r"[a-z_]*=)[^&;\s#'\"]*"
)
# key=value pairs of a libpq connection string: password=... inside options
_DSN = re.compile(r"(?i)(\bpassword\s*=\s*)('[^']*'|[^\s&;]+)")


def mask_secrets(text: str) -> str:
    """``text`` with every password, token or key in a URL or DSN replaced by ``***``."""
    text = _USERINFO.sub(lambda m: f"{m.group(1)}{MASK}@", text)
    text = _QUERY.sub(lambda m: f"{m.group(1)}{MASK}", text)
    return _DSN.sub(lambda m: f"{m.group(1)}{MASK}", text)
