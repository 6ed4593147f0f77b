"""The environment family of a protocol, as the runner sees it: cached datasets per environment.

Seeds are fixed by the protocol so that a run (or a resumed run) always sees the same data:
environment i's D_T is explored from ``seed_for("explore", seed, env=i)`` (seeds.py); every
environment's test trajectories use the same engine seeds (``seed + t``; training episodes
draw theirs from a disjoint range, see :func:`tem_continual.data.train_seed`), so every
environment's test trajectory t starts at the same spot. ``paired_source`` replays a target's
test trajectories in the source to make those pairs explicitly.
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path

import torch

from tem_continual.data import (
    Trajectories,
    Transitions,
    load_or_collect_trajectories,
    load_or_collect_transitions,
    observations,
    replay,
)
from tem_continual.protocol import EnvSpec, Protocol
from tem_continual.seeds import seed_for


class EnvironmentFamily:
    """Datasets of every environment of ``protocol``, collected once and cached on disk."""

    def __init__(self, protocol: Protocol, cache_dir: Path | None = None, progress: bool = True):
        self.protocol = protocol
        self.cache_dir = cache_dir
        self.progress = progress
        self._transitions: dict[str, Transitions] = {}
        self._tests: dict[str, Trajectories] = {}
        self._paired: dict[str, Trajectories] = {}

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.protocol.sequence]

    def spec(self, name: str) -> EnvSpec:
        return self.protocol.env(name)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def transitions(self, name: str, count: int | None = None) -> Transitions:
        """D_T of ``name`` (``data.transitions`` of them, or ``count``)."""
        n = count or self.protocol.data.transitions
        key = f"{name}:{n}"
        if key not in self._transitions:
            self._transitions[key] = load_or_collect_transitions(
                self.spec(name),
                n,
                seed_for("explore", self.protocol.seed, env=self.index(name)),
                self.protocol.data.explore,
                cache_dir=self.cache_dir,
                progress=self.progress,
            )
        return self._transitions[key]

    def observations(self, name: str) -> torch.Tensor:
        """D_O of ``name``: observations of its D_T (``data.observations`` of them)."""
        return observations(self.transitions(name), self.protocol.data.observations)

    def test(self, name: str) -> Trajectories:
        """Test trajectories of ``name``: its horizon (K = horizon or target_horizon) after
        ``evaluation.context`` observed frames, so horizon + context - 1 steps."""
        if name not in self._tests:
            self._tests[name] = load_or_collect_trajectories(
                self.spec(name),
                self.protocol.data.test_trajectories,
                self.protocol.test_steps(name),
                self.protocol.seed,
                self.protocol.data.explore,
                cache_dir=self.cache_dir,
                progress=self.progress,
            )
        return self._tests[name]

    def paired_source(self, name: str) -> Trajectories:
        """``name``'s test trajectories replayed in the source: frames paired by pose."""
        if name not in self._paired:
            t = self.test(name)
            self._paired[name] = replay(self.protocol.source, list(t.seeds), t.actions)
        return self._paired[name]

    @cached_property
    def dataset_hashes(self) -> dict[str, str]:
        return {n: self.transitions(n).meta.get("sha256", "") for n in self.names}
