"""The project's error types.

Every error raised on bad user input (a protocol file, a name, a CLI option, a stored file)
is a :class:`TemContinualError` whose message names what is wrong and where, so callers and
the CLI can report it without a traceback.
"""

from __future__ import annotations


class TemContinualError(Exception):
    """Base class of every error this library raises on bad input or bad state."""


class ProtocolError(TemContinualError):
    """A protocol YAML (or a config mapping) is invalid; the message names file, key and value."""


class InvalidNameError(TemContinualError):
    """An environment name that cannot become a store key."""


class EnvironmentSpecError(TemContinualError):
    """An environment spec the engine cannot honour (unknown texture, scenario, light)."""


class DatasetError(TemContinualError):
    """A cached dataset file is missing, corrupt or does not match its provenance."""


class StoreError(TemContinualError):
    """Base class of HeadStore errors."""


class NotFoundError(StoreError):
    """An unknown environment or version; the message lists what exists."""


class CoreMismatchError(StoreError):
    """A head that does not fit a core; the message names both ids."""


class IntegrityError(StoreError):
    """A blob whose hash, size or presence is wrong; names environment, version and file."""


class SchemaVersionError(StoreError):
    """A store database written by another schema version; says how to upgrade."""
