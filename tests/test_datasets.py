"""Datasets: deterministic collection, disjoint seeds, pose-paired replays, a safe cache."""

from __future__ import annotations

import hashlib
import warnings

import numpy as np
import pytest
import torch

from tem_continual.data import (
    collect_trajectories,
    collect_transitions,
    coverage,
    dataset_path,
    first_observations,
    load_or_collect_trajectories,
    load_or_collect_transitions,
    load_trajectories,
    load_transitions,
    observations,
    reachable_cells,
    replay,
    train_seed,
)
from tem_continual.data.explore import ExplorePolicy
from tem_continual.errors import DatasetError
from tem_continual.protocol import Appearance, EnvSpec, ExploreConfig
from tem_continual.sweep import first

SOURCE = EnvSpec(name="source", frame_size=32)
TARGET = EnvSpec(
    name="target", frame_size=32, appearance=Appearance(textures={"BIGBRIK1": "STONE2"}, light=128)
)
EXPLORE = ExploreConfig(episode_steps=30)


def _equal(a, b, fields) -> bool:
    return all(torch.equal(getattr(a, f), getattr(b, f)) for f in fields)


TFIELDS = ("obs", "actions", "next_obs", "poses")


@pytest.fixture(scope="module")
def d_t():
    return collect_transitions(SOURCE, 70, 0, EXPLORE, progress=False, workers=2)


def test_transitions_have_the_documented_shapes_and_types(d_t):
    assert d_t.obs.shape == d_t.next_obs.shape == (70, 32, 32, 3)
    assert d_t.obs.dtype == d_t.next_obs.dtype == torch.uint8
    assert d_t.actions.dtype == torch.int64 and d_t.actions.shape == (70,)
    assert d_t.poses.dtype == torch.float64 and d_t.poses.shape == (70, 3)
    assert set(d_t.actions.tolist()) <= {0, 1, 2}
    for key in ("spec_hash", "spec", "policy", "seed", "count", "kind"):
        assert key in d_t.meta
    assert d_t.meta["count"] == "70" and d_t.meta["kind"] == "transitions"


def test_next_observation_is_the_following_observation_within_an_episode(d_t):
    # episodes of 30 steps: transition 0..28 chain, 29 -> 30 starts a new episode
    assert torch.equal(d_t.next_obs[:29], d_t.obs[1:30])
    assert not torch.equal(d_t.next_obs[29], d_t.obs[30])


@pytest.mark.slow
def test_collection_is_bit_identical_for_any_number_of_workers(d_t):
    again = collect_transitions(SOURCE, 70, 0, EXPLORE, progress=False, workers=1)
    assert _equal(d_t, again, TFIELDS)
    assert again.meta == d_t.meta and d_t.meta["episodes"] == "3"  # so the file's sha256 too
    other = collect_transitions(SOURCE, 70, 1, EXPLORE, progress=False, workers=1)
    assert not torch.equal(d_t.poses, other.poses)


def test_test_seeds_are_disjoint_from_training_seeds():
    traj = collect_trajectories(SOURCE, 3, 4, 5, EXPLORE, progress=False)
    assert traj.seeds == [5, 6, 7]
    assert traj.frames.shape == (3, 5, 32, 32, 3) and traj.actions.shape == (3, 4)
    assert traj.poses.shape == (3, 5, 3)
    assert min(train_seed(s, j) for s in range(100) for j in range(1000)) >= 2**31
    with pytest.raises(DatasetError, match="reserved for training"):
        collect_trajectories(SOURCE, 2, 4, 2**31 - 1, EXPLORE, progress=False)


@pytest.mark.slow
def test_replay_in_another_variant_gives_the_same_poses_and_other_frames():
    traj = collect_trajectories(SOURCE, 2, 6, 0, EXPLORE, progress=False)
    same = replay(SOURCE, traj.seeds, traj.actions)
    other = replay(TARGET, traj.seeds, traj.actions)
    assert torch.equal(same.frames, traj.frames)
    assert torch.equal(other.poses, traj.poses)
    assert not torch.equal(other.frames, traj.frames)


def test_replay_refuses_malformed_actions():
    with pytest.raises(DatasetError, match="shape"):
        replay(SOURCE, [0, 1], torch.zeros(3, 4, dtype=torch.int64))
    with pytest.raises(DatasetError, match=r"0\.\.2"):
        replay(SOURCE, [0], torch.full((1, 2), 5))


def test_observations_are_an_evenly_spaced_subset_of_d_t(d_t):
    assert torch.equal(observations(d_t), d_t.obs)
    assert torch.equal(observations(d_t, 1), d_t.obs[:1])
    o = observations(d_t, 7)
    assert o.shape == (7, 32, 32, 3)
    assert torch.equal(o[-1], d_t.obs[-1])
    with pytest.raises(DatasetError, match="only 70"):
        observations(d_t, 71)


def test_a_targets_observations_are_the_first_of_its_d_t(d_t):
    """adapt.target_observations: N means what the agent saw in its first N steps, whatever the
    length of the D_T handed in (the runner passes all of it, the unseen looks only N)."""
    assert torch.equal(first_observations(d_t, 3), d_t.obs[:3])
    assert torch.equal(first_observations(d_t, 3), first_observations(first(d_t, 3), 3))
    for bad, match in ((71, "only 70"), (0, "expected an integer >= 1")):
        with pytest.raises(DatasetError, match=match):
            first_observations(d_t, bad)


def test_cache_round_trip_is_bit_identical(tmp_path, d_t):
    first = load_or_collect_transitions(SOURCE, 70, 0, EXPLORE, cache_dir=tmp_path, progress=False)
    assert _equal(first, d_t, TFIELDS)
    path = dataset_path(SOURCE, "transitions", 0, EXPLORE, tmp_path, count=70)
    assert path.is_file()
    assert first.meta["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        second = load_or_collect_transitions(
            SOURCE, 70, 0, EXPLORE, cache_dir=tmp_path, progress=False
        )
    assert _equal(first, second, TFIELDS)
    assert second.meta["sha256"] == first.meta["sha256"]
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temp files left


def test_trajectory_cache_round_trip_is_bit_identical(tmp_path):
    a = load_or_collect_trajectories(SOURCE, 2, 3, 0, EXPLORE, cache_dir=tmp_path, progress=False)
    b = load_trajectories(next(tmp_path.iterdir()))
    assert _equal(a, b, ("frames", "actions", "poses")) and a.seeds == b.seeds
    assert b.meta["horizon"] == "3"


def _cached_file(tmp_path):
    load_or_collect_transitions(SOURCE, 70, 0, EXPLORE, cache_dir=tmp_path, progress=False)
    return dataset_path(SOURCE, "transitions", 0, EXPLORE, tmp_path, count=70)


def test_truncated_file_raises_dataset_error_naming_it(tmp_path):
    path = _cached_file(tmp_path)
    path.write_bytes(path.read_bytes()[:-1000])
    with pytest.raises(DatasetError, match=path.name):
        load_transitions(path)


def test_flipped_bytes_are_detected_by_the_content_hash(tmp_path):
    path = _cached_file(tmp_path)
    data = bytearray(path.read_bytes())
    data[-5000] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=r"content hash mismatch"):
        load_transitions(path)


@pytest.mark.slow
def test_corrupt_cache_is_collected_again_with_a_warning(tmp_path, d_t):
    path = _cached_file(tmp_path)
    path.write_bytes(b"garbage")
    with pytest.warns(UserWarning, match=r"not a readable safetensors file.*collecting it again"):
        again = load_or_collect_transitions(
            SOURCE, 70, 0, EXPLORE, cache_dir=tmp_path, progress=False
        )
    assert _equal(again, d_t, TFIELDS)
    assert load_transitions(path).meta["sha256"] == again.meta["sha256"]


@pytest.mark.slow
def test_cache_file_of_another_dataset_is_not_trusted(tmp_path):
    path = _cached_file(tmp_path)
    other = dataset_path(SOURCE, "transitions", 1, EXPLORE, tmp_path, count=70)
    other.write_bytes(path.read_bytes())  # a file under the wrong name
    with pytest.warns(UserWarning, match=r"metadata seed='0', expected '1'"):
        d = load_or_collect_transitions(SOURCE, 70, 1, EXPLORE, cache_dir=tmp_path, progress=False)
    assert d.meta["seed"] == "1"


def test_a_trajectory_file_is_not_read_as_transitions(tmp_path):
    load_or_collect_trajectories(SOURCE, 1, 2, 0, EXPLORE, cache_dir=tmp_path, progress=False)
    with pytest.raises(DatasetError, match="expected 'transitions'"):
        load_transitions(next(tmp_path.iterdir()))


def test_explore_policy_is_deterministic_given_its_seed():
    def actions(seed):
        p = ExplorePolicy(EXPLORE, seed, 6)
        p.reset()
        return [p.act({"pose": (0.0, 0.0, 0.0)}) for _ in range(50)]

    assert actions(1) == actions(1) != actions(2)


def test_coverage_counts_reachable_cells_only():
    cells = reachable_cells("my_way_home", 32)
    assert 100 < len(cells) < 1000
    centres = np.array([[(i + 0.5) * 32, (j + 0.5) * 32, 0.0] for i, j in cells])
    assert coverage("my_way_home", centres) == 1.0
    assert coverage("my_way_home", centres[: len(centres) // 2]) == pytest.approx(0.5, abs=0.01)
    assert coverage("my_way_home", np.array([[1e5, 1e5, 0.0]])) == 0.0
