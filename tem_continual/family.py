"""The environment family of a protocol, as the runner sees it: cached datasets per environment.

Seeds are fixed by the protocol so that a run (or a resumed run) always sees the same data:
environment i's D_T is explored from ``seed_for("explore", seed, env=i)`` (seeds.py); every
environment's test trajectories use the same engine seeds (``seed + t``; training episodes
draw theirs from a disjoint range, see :func:`tem_continual.data.train_seed`), so every
environment's test trajectory t starts at the same spot. ``paired_source`` replays a target's
test trajectories in the source to make those pairs explicitly.
"""

from __future__ import annotations

from dataclasses import replace
from functools import cached_property
from pathlib import Path

import torch

from tem_continual.data import (
    Trajectories,
    Transitions,
    load_or_collect_trajectories,
    load_or_collect_transitions,
    load_or_replay_transitions,
    observations,
    replay,
)
from tem_continual.envs.looks import UNSEEN_STREAM, draw_looks
from tem_continual.protocol import EnvSpec, Protocol
from tem_continual.seeds import seed_for


def family_looks(protocol: Protocol) -> list[EnvSpec]:
    """The source's family beyond the source itself: looks 1..M-1 as env specs named
    ``<source>.look<i>`` (empty without ``family:``)."""
    fam, src = protocol.family, protocol.source
    if fam is None or fam.looks <= 1:
        return []
    drawn = draw_looks(protocol.scenario, fam.looks, fam.seed, (fam.light[0], fam.light[1]))
    return [
        replace(src, name=f"{src.name}.look{i:02d}", appearance=a)
        for i, a in enumerate(drawn)
        if i > 0
    ]


def unseen_looks(
    protocol: Protocol, count: int | None = None, seed: int | None = None
) -> list[EnvSpec]:
    """``evaluation.unseen_looks`` (or ``count``) looks nobody trains on, named ``unseen<i>``:
    drawn like the family's (its light range, or 120-255 without one) from a disjoint stream of
    ``seed`` (default: the family's seed, or the protocol's without one)."""
    n = protocol.evaluation.unseen_looks if count is None else count
    fam = protocol.family
    if seed is None:
        seed = fam.seed if fam is not None else protocol.seed
    light = (fam.light[0], fam.light[1]) if fam is not None else (120, 255)
    drawn = draw_looks(protocol.scenario, n, seed, light, stream=UNSEEN_STREAM)
    return [
        replace(protocol.source, name=f"unseen{i:02d}", appearance=a) for i, a in enumerate(drawn)
    ]


class EnvironmentFamily:
    """Datasets of every environment of ``protocol``, collected once and cached on disk."""

    def __init__(self, protocol: Protocol, cache_dir: Path | None = None, progress: bool = True):
        self.protocol = protocol
        self.cache_dir = cache_dir
        self.progress = progress
        self._transitions: dict[str, Transitions] = {}
        self._tests: dict[str, Trajectories] = {}
        self._paired: dict[str, Trajectories] = {}
        self._extra = {s.name: s for s in [*family_looks(protocol), *unseen_looks(protocol)]}

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.protocol.sequence]

    @property
    def look_names(self) -> list[str]:
        """The family's drawn looks (the source's own look is ``names[0]``)."""
        return [s.name for s in family_looks(self.protocol)]

    @property
    def unseen_names(self) -> list[str]:
        return [s.name for s in unseen_looks(self.protocol)]

    def spec(self, name: str) -> EnvSpec:
        if name in self._extra:
            return self._extra[name]
        return self.protocol.env(name)

    def look_transitions(self, name: str) -> Transitions:
        """A drawn look's D_T: the source D_T's first ``family.transitions`` transitions
        replayed in it, so transition i is the source's transition i in another look."""
        fam = self.protocol.family
        count = fam.transitions if fam is not None else None
        return load_or_replay_transitions(
            self.spec(name),
            self.transitions(self.protocol.source.name),
            count,
            cache_dir=self.cache_dir,
            progress=self.progress,
        )

    def look_frames(self) -> torch.Tensor:
        """Pose-paired frames of the whole family (M, N, S, S, 3) uint8: look 0 is the source;
        N is ``family.transitions`` (or all of D_T)."""
        return self._paired_frames(family_looks(self.protocol))

    def localiser_frames(self) -> torch.Tensor:
        """Pose-paired frames (L, N, S, S, 3) uint8 an edge localiser trains on
        (``training.phase1.localiser_looks``): the family's own (0), else a family of L drawn
        with its seed, the source D_T replayed in each look as the family's are, so its first
        looks are :meth:`look_frames`' and the rest never reach the core's other parts; N' is
        ``localiser_transitions`` (0: ``family.transitions``)."""
        p, cfg = self.protocol, self.protocol.training.phase1
        wanted, poses = cfg.localiser_looks, cfg.localiser_transitions or None
        if p.family is None or (wanted in (0, p.family.looks) and poses is None):
            return self.look_frames()
        drawn = p.family if wanted == 0 else replace(p.family, looks=wanted)
        return self._paired_frames(family_looks(replace(p, family=drawn)), poses)

    def _paired_frames(self, looks: list[EnvSpec], count: int | None = None) -> torch.Tensor:
        """The source's D_T frames and the same transitions replayed in each of ``looks``
        (``count`` of them, default ``family.transitions``), stacked look by look."""
        source = self.transitions(self.protocol.source.name)
        fam = self.protocol.family
        if count is None:
            count = fam.transitions if fam is not None else None
        others = [
            load_or_replay_transitions(
                spec, source, count, cache_dir=self.cache_dir, progress=self.progress
            ).obs
            for spec in looks
        ]
        n = min([len(source), *(len(o) for o in others)])
        n = min(n, count or n)
        return torch.stack([source.obs[:n], *(o[:n] for o in others)])

    def index(self, name: str) -> int:
        """Sequence position (its data seed); the extra looks come after the sequence."""
        if name in self._extra:
            return len(self.names) + list(self._extra).index(name)
        return self.names.index(name)

    def transitions(self, name: str, count: int | None = None) -> Transitions:
        """D_T of ``name`` (``count`` transitions, default the protocol's |D_T| of it:
        ``data.source_transitions`` for the source where set, else ``data.transitions``)."""
        n = count or self.protocol.transitions_of(name)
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

    def dataset_hash(self, name: str) -> str:
        """sha256 of the D_T file behind ``name``: its own, or a drawn look's replay."""
        if name in self.look_names:
            return self.look_transitions(name).meta.get("sha256", "")
        return self.dataset_hashes[name]

    @cached_property
    def dataset_hashes(self) -> dict[str, str]:
        return {n: self.transitions(n).meta.get("sha256", "") for n in self.names}
