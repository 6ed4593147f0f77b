"""The head store: one frozen core, versioned heads per environment (SQLAlchemy + safetensors).

``HeadStore.load("target2")`` returns a ready-to-predict TEM from the default store; see
``head_store.py`` for the API and ``store/README.md`` at the repository's top for the on-disk
format.
"""

from tem_continual.store.head_store import (
    CoreInfo,
    EnvironmentInfo,
    HeadInfo,
    HeadStore,
    Problem,
    Provenance,
)
from tem_continual.store.schema import SCHEMA_VERSION

__all__ = [
    "SCHEMA_VERSION",
    "CoreInfo",
    "EnvironmentInfo",
    "HeadInfo",
    "HeadStore",
    "Problem",
    "Provenance",
]
