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
_USERINFO = re.compile(r"(?i)((?:[a-z][a-z0-9+.\-]*)?://[^\s:/?#@]*:)[^\s]*@")
# ?password=... &sslpassword=... ;token=... (any parameter whose name suggests a secret)
_QUERY = re.compile(
    r"(?i)((?:^|[?&;\s])[a-z_]*(?:password|passwd|pwd|pass|secret|token|key|auth|credential)"
    r"[a-z_]*=)[^&;\s#'\"]*"
)
# key=value pairs of a libpq connection string: password=... inside options
_DSN = re.compile(r"(?i)(\bpassword\s*=\s*)('[^']*'|[^\s&;]+)")


def secrets_in(url: str) -> list[str]:
    """The secret parts of a location as typed (password, secret query values), longest first.

    A driver's error may quote a piece of a URL it misparsed (``u:p@ss@h`` is the password
    ``p`` at host ``ss@h``), so each ``@``-separated piece of the user part counts too.
    """
    found: set[str] = set()
    for m in re.finditer(r"(?i)(?:[a-z][a-z0-9+.\-]*)?://[^\s:/?#@]*:([^\s]*)@", url):
        found.add(m.group(1))
        found.update(m.group(1).split("@"))
    for m in _QUERY.finditer(url):
        value = url[m.end() :].split("&")[0].split(";")[0].split("#")[0]
        found.add(value)
    return sorted((f for f in found if len(f) >= 3), key=len, reverse=True)


def mask_secrets(text: str, secrets: list[str] | tuple[str, ...] = ()) -> str:
    """``text`` with every password, token or key in a URL or DSN replaced by ``***``, and
    every string in ``secrets`` (from :func:`secrets_in`) too."""
    for secret in secrets:
        text = text.replace(secret, MASK)
    text = _USERINFO.sub(lambda m: f"{m.group(1)}{MASK}@", text)
    text = _QUERY.sub(lambda m: f"{m.group(1)}{MASK}", text)
    return _DSN.sub(lambda m: f"{m.group(1)}{MASK}", text)
