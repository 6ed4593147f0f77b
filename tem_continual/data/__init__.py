"""Datasets: D_T (transitions), D_O (observations) and test trajectories, cached on disk.

See :mod:`tem_continual.data.datasets` for seeds, file format and cache, and
:mod:`tem_continual.data.explore` for the exploring policy and its coverage.
"""

from __future__ import annotations

from tem_continual.data.datasets import (
    Trajectories,
    Transitions,
    cache_dir,
    collect_trajectories,
    collect_transitions,
    dataset_path,
    episode_bounds,
    first_observations,
    load_or_collect_trajectories,
    load_or_collect_transitions,
    load_or_replay_transitions,
    load_trajectories,
    load_transitions,
    observations,
    replay,
    replay_depth,
    replay_transitions,
    save_trajectories,
    save_transitions,
    test_seeds,
    train_seed,
)
from tem_continual.data.explore import ExplorePolicy, coverage, reachable_cells

__all__ = [
    "ExplorePolicy",
    "Trajectories",
    "Transitions",
    "cache_dir",
    "collect_trajectories",
    "collect_transitions",
    "coverage",
    "dataset_path",
    "episode_bounds",
    "first_observations",
    "load_or_collect_trajectories",
    "load_or_collect_transitions",
    "load_or_replay_transitions",
    "load_trajectories",
    "load_transitions",
    "observations",
    "reachable_cells",
    "replay",
    "replay_depth",
    "replay_transitions",
    "save_trajectories",
    "save_transitions",
    "test_seeds",
    "train_seed",
]
