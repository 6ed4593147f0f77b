"""Test-wide isolation: no test reads or writes the user's cache or the repository's store."""

from __future__ import annotations

import os

import pytest


@pytest.fixture(autouse=True, scope="session")
def _isolated_dirs(tmp_path_factory: pytest.TempPathFactory):
    old = {k: os.environ.get(k) for k in ("TEM_CONTINUAL_CACHE", "TEM_CONTINUAL_STORE")}
    os.environ["TEM_CONTINUAL_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    os.environ["TEM_CONTINUAL_STORE"] = str(tmp_path_factory.mktemp("store"))
    yield
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
