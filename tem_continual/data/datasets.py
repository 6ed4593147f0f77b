"""The datasets the models learn from and are tested on, cached as safetensors with provenance.

* D_T, :class:`Transitions`: ``(o_t, a_t, o_t+1)`` from exploring episodes.
* D_O, :func:`observations`: a subset of D_T's observations (no actions).
* Test trajectories, :class:`Trajectories`: ``N_t`` trajectories of ``K`` steps.

**Seeds.** Trajectory ``i`` of ``collect_trajectories(..., seed)`` starts from engine seed
``seed + i`` (which must stay below 2**31); exploring episode ``j`` of ``collect_transitions(...,
seed)`` starts from engine seed ``2**31 + (seed * 1_000_003 + j) mod 2**31``. The two ranges
never meet, so test seeds are disjoint from training seeds. The policy's random stream is
seeded from the same numbers, so a dataset depends only on (spec, count, seed, explore), never
on how many threads collected it.

**Terminations.** ``my_way_home`` ends an episode when the agent picks up the armour. A
transition into such an end has no next frame and is dropped (the episode ends there); a test
trajectory that ends early is re-drawn with the same start seed and a fresh action stream.

**Files.** ``<kind>-<spec hash>-<key>.safetensors`` under ``cache_dir()/datasets`` (or the
``cache_dir`` argument). Frames are uint8 tensors; the provenance (spec hash and JSON, policy,
seed, count, kind, a sha256 of the tensors) is the safetensors metadata; files are written
atomically (temp file, fsync, rename). A cache file that is corrupt, truncated or does not
match the request is reported with a warning and collected again; :func:`load_transitions`
and :func:`load_trajectories` raise :class:`~tem_continual.errors.DatasetError` instead. After
saving or loading, ``meta["sha256"]`` is the sha256 of the file.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from tqdm import tqdm

from tem_continual.atomic import write_atomic
from tem_continual.cache import cache_root
from tem_continual.data.explore import ExplorePolicy, describe_policy
from tem_continual.envs import make_env, map_geometry
from tem_continual.errors import DatasetError
from tem_continual.protocol import EnvSpec, ExploreConfig

__all__ = [
    "FORMAT_VERSION",
    "Trajectories",
    "Transitions",
    "cache_dir",
    "collect_trajectories",
    "collect_transitions",
    "dataset_path",
    "load_or_collect_trajectories",
    "load_or_collect_transitions",
    "load_trajectories",
    "load_transitions",
    "observations",
    "replay",
    "save_trajectories",
    "save_transitions",
    "test_seeds",
    "train_seed",
]

FORMAT_VERSION = "1"
_TRAIN_SEED_BASE = 2**31
_MAX_ATTEMPTS = 50


def cache_dir() -> Path:
    """The project's cache folder: ``$TEM_CONTINUAL_CACHE``, else ``~/.cache/tem-continual``."""
    return cache_root()


def train_seed(seed: int, episode: int) -> int:
    """Engine seed of exploring episode ``episode`` of a D_T collected with ``seed``."""
    return _TRAIN_SEED_BASE + (int(seed) * 1_000_003 + int(episode)) % _TRAIN_SEED_BASE


def test_seeds(seed: int, n: int) -> list[int]:
    """Engine seeds of ``n`` test trajectories collected with ``seed``: seed, seed+1, ..."""
    if seed < 0 or seed + n > _TRAIN_SEED_BASE:
        raise DatasetError(
            f"test trajectory seeds {seed}..{seed + n - 1} must lie in 0..{_TRAIN_SEED_BASE - 1} "
            "(higher engine seeds are reserved for training episodes)"
        )
    return list(range(seed, seed + n))


@dataclass
class Transitions:
    """D_T: ``obs[i]`` --``actions[i]``--> ``next_obs[i]``; ``poses[i]`` is the pose at obs."""

    obs: torch.Tensor  # uint8 (N, S, S, 3)
    actions: torch.Tensor  # int64 (N,)
    next_obs: torch.Tensor  # uint8 (N, S, S, 3)
    poses: torch.Tensor  # float64 (N, 3)
    meta: dict[str, str] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.actions.shape[0])


@dataclass
class Trajectories:
    """Test set: ``frames[i, t+1]`` follows ``frames[i, t]`` under ``actions[i, t]``."""

    frames: torch.Tensor  # uint8 (N_t, K+1, S, S, 3)
    actions: torch.Tensor  # int64 (N_t, K)
    poses: torch.Tensor  # float64 (N_t, K+1, 3)
    seeds: list[int]
    meta: dict[str, str] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.actions.shape[1])


# --------------------------------------------------------------------------------------------
# Collection


@dataclass
class _Episode:
    frames: np.ndarray  # (T+1, S, S, 3)
    actions: np.ndarray  # (T,)
    poses: np.ndarray  # (T+1, 3)
    terminated: bool


def _run_episode(
    env: Any,
    engine_seed: int,
    policy: ExplorePolicy | None,
    steps: int,
    actions: Sequence[int] | None = None,
) -> _Episode:
    """Reset with ``engine_seed`` and take ``steps`` steps (policy's or the given actions)."""
    obs, info = env.reset(seed=engine_seed)
    frames = [obs]
    poses = [info["pose"]]
    taken: list[int] = []
    if policy is not None:
        policy.reset()
    terminated = False
    for t in range(steps):
        a = int(actions[t]) if actions is not None else policy.act(info)  # type: ignore[union-attr]
        obs, _, terminated, _, info = env.step(a)
        if terminated:
            break
        frames.append(obs)
        poses.append(info["pose"])
        taken.append(a)
    return _Episode(
        frames=np.stack(frames),
        actions=np.asarray(taken, dtype=np.int64),
        poses=np.asarray(poses, dtype=np.float64),
        terminated=terminated,
    )


def _workers(workers: int | None, jobs: int) -> int:
    if workers is None:
        workers = min(2, os.cpu_count() or 1)
    return max(1, min(int(workers), jobs))


def _parallel_ordered(
    spec: EnvSpec,
    job: Callable[[Any, int], _Episode],
    enough: Callable[[list[_Episode]], bool],
    max_jobs: int,
    workers: int,
    on_done: Callable[[_Episode], None],
) -> list[_Episode]:
    """Run ``job(env, j)`` for j = 0, 1, ... on ``workers`` threads, in-order prefix results.

    Stops issuing new jobs once ``enough(prefix)`` holds for the contiguous prefix of finished
    jobs; returns the shortest prefix for which it holds (more workers may have finished a job
    past it). Results never depend on the number of workers.
    """
    # Engines start here, one after the other, before any worker runs (DoomGame.init changes
    # the process's directory for a moment; see tem_continual.envs.vizdoom).
    envs: list[Any] = []
    try:
        for _ in range(workers):
            envs.append(make_env(spec, max_episode_steps=None))
    except BaseException:
        for env in envs:
            env.close()
        raise
    results: dict[int, _Episode] = {}
    state = {"next": 0, "stop": False, "error": None}
    lock = threading.Lock()

    def prefix() -> list[_Episode]:
        out = []
        j = 0
        while j in results:
            out.append(results[j])
            j += 1
        return out

    def worker(env: Any) -> None:
        try:
            while True:
                with lock:
                    if state["stop"] or state["next"] >= max_jobs:
                        return
                    j = state["next"]
                    state["next"] += 1
                ep = job(env, j)
                with lock:
                    results[j] = ep
                    on_done(ep)
                    if enough(prefix()):
                        state["stop"] = True
        except BaseException as exc:  # surfaced in the calling thread
            with lock:
                state["error"] = exc
                state["stop"] = True

    ex = ThreadPoolExecutor(max_workers=workers) if workers > 1 else None
    try:
        if ex is None:
            worker(envs[0])
        else:
            for future in [ex.submit(worker, env) for env in envs]:
                future.result()
    except BaseException:  # e.g. Ctrl-C: workers stop after their current episode
        with lock:
            state["stop"] = True
        raise
    finally:
        if ex is not None:
            ex.shutdown(wait=True)
        for env in envs:
            env.close()
    if state["error"] is not None:
        raise state["error"]  # type: ignore[misc]
    out = prefix()
    while len(out) > 1 and enough(out[:-1]):
        out.pop()
    return out


def _check_count(name: str, value: int, low: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise DatasetError(f"{name}: expected an integer >= {low}, got {value!r}")
    return int(value)


def _base_meta(
    spec: EnvSpec, kind: str, seed: int, explore: ExploreConfig | None
) -> dict[str, str]:
    import vizdoom

    return {
        "format": FORMAT_VERSION,
        "kind": kind,
        "env_name": spec.name,
        "spec_hash": spec.spec_hash(),
        "spec": json.dumps(spec.to_dict(), sort_keys=True),
        "policy": describe_policy(explore) if explore is not None else "replay",
        "seed": str(seed),
        "vizdoom": str(getattr(vizdoom, "__version__", "")),
    }


def collect_transitions(
    spec: EnvSpec,
    count: int,
    seed: int,
    explore: ExploreConfig,
    progress: bool = True,
    workers: int | None = None,
) -> Transitions:
    """Collect D_T: ``count`` transitions from exploring episodes of ``explore.episode_steps``.

    Runs ``workers`` environments on threads (default: 2, or 1 on a one-core machine); the
    result is bit-identical for any number of workers.
    """
    count = _check_count("count", count)
    seed = _check_count("seed", seed, low=0)
    steps = min(explore.episode_steps, count)
    bar = tqdm(total=count, desc=f"{spec.name} D_T", unit="tr", disable=not progress, leave=False)

    geometry = map_geometry(spec.scenario)

    def job(env: Any, j: int) -> _Episode:
        policy = ExplorePolicy(
            explore, np.random.SeedSequence([1, seed, j]), spec.frame_skip, geometry
        )
        return _run_episode(env, train_seed(seed, j), policy, steps)

    total = [0]

    def on_done(ep: _Episode) -> None:
        n = len(ep.actions)
        bar.update(max(0, min(n, count - total[0])))
        total[0] += n

    def enough(prefix: list[_Episode]) -> bool:
        return sum(len(e.actions) for e in prefix) >= count

    # An episode ends early only on a scenario's exit; allow many such before giving up.
    max_jobs = 4 * (-(-count // steps)) + 100
    try:
        episodes = _parallel_ordered(
            spec, job, enough, max_jobs, _workers(workers, -(-count // steps)), on_done
        )
    finally:
        bar.close()
    if not enough(episodes):
        raise DatasetError(
            f"{spec.name}: only {sum(len(e.actions) for e in episodes)} of {count} transitions "
            f"after {len(episodes)} episodes (episodes keep ending early)"
        )
    obs, nxt, acts, poses = [], [], [], []
    for ep in episodes:
        n = len(ep.actions)
        obs.append(ep.frames[:n])
        nxt.append(ep.frames[1 : n + 1])
        acts.append(ep.actions)
        poses.append(ep.poses[:n])
    meta = _base_meta(spec, "transitions", seed, explore)
    meta.update(count=str(count), episodes=str(len(episodes)))
    return Transitions(
        obs=torch.from_numpy(np.concatenate(obs)[:count]),
        actions=torch.from_numpy(np.concatenate(acts)[:count]),
        next_obs=torch.from_numpy(np.concatenate(nxt)[:count]),
        poses=torch.from_numpy(np.concatenate(poses)[:count]),
        meta=meta,
    )


def _trajectories(
    spec: EnvSpec,
    seeds: list[int],
    horizon: int,
    job_for: Callable[[Any, int], _Episode],
    progress: bool,
    workers: int | None,
    desc: str,
) -> list[_Episode]:
    bar = tqdm(total=len(seeds), desc=desc, unit="traj", disable=not progress, leave=False)
    try:
        episodes = _parallel_ordered(
            spec,
            job_for,
            lambda prefix: len(prefix) >= len(seeds),
            len(seeds),
            _workers(workers, len(seeds)),
            lambda ep: bar.update(1),
        )
    finally:
        bar.close()
    return episodes


def collect_trajectories(
    spec: EnvSpec,
    n: int,
    horizon: int,
    seed: int,
    explore: ExploreConfig,
    progress: bool = True,
    workers: int | None = None,
) -> Trajectories:
    """Collect ``n`` test trajectories of ``horizon`` steps; trajectory i starts from seed + i.

    Actions come from the exploring policy (seeded by the start seed and the attempt number);
    a trajectory that the scenario ends before ``horizon`` steps is drawn again.
    """
    n = _check_count("n", n)
    horizon = _check_count("horizon", horizon)
    seed = _check_count("seed", seed, low=0)
    seeds = test_seeds(seed, n)

    geometry = map_geometry(spec.scenario)

    def job(env: Any, i: int) -> _Episode:
        for attempt in range(_MAX_ATTEMPTS):
            policy = ExplorePolicy(
                explore, np.random.SeedSequence([2, seeds[i], attempt]), spec.frame_skip, geometry
            )
            ep = _run_episode(env, seeds[i], policy, horizon)
            if len(ep.actions) == horizon:
                return ep
        raise DatasetError(
            f"{spec.name}: trajectory from seed {seeds[i]} ended before {horizon} steps in "
            f"{_MAX_ATTEMPTS} attempts"
        )

    episodes = _trajectories(spec, seeds, horizon, job, progress, workers, f"{spec.name} test")
    meta = _base_meta(spec, "trajectories", seed, explore)
    meta.update(count=str(n), horizon=str(horizon))
    return _stack_trajectories(episodes, seeds, meta)


def replay(
    spec: EnvSpec,
    seeds: Sequence[int],
    actions: torch.Tensor | Sequence[Sequence[int]],
    progress: bool = False,
    workers: int | None = None,
) -> Trajectories:
    """Re-render trajectories (start seeds + action sequences) in ``spec``'s environment.

    Every appearance variant of a scenario moves identically, so a replay in another variant
    gives the same poses: frames paired by pose across environments.
    """
    if len(seeds) == 0:
        raise DatasetError("replay: no trajectories (an empty list of start seeds)")
    acts = torch.as_tensor(actions, dtype=torch.int64)
    if acts.ndim != 2 or acts.shape[0] != len(seeds):
        raise DatasetError(
            f"replay: expected actions of shape ({len(seeds)}, K), got {tuple(acts.shape)}"
        )
    if acts.numel() and (acts.min() < 0 or acts.max() > 2):
        raise DatasetError("replay: actions must lie in 0..2")
    seeds = [int(s) for s in seeds]
    horizon = int(acts.shape[1])
    arr = acts.numpy()

    def job(env: Any, i: int) -> _Episode:
        ep = _run_episode(env, seeds[i], None, horizon, actions=arr[i])
        if len(ep.actions) != horizon:
            raise DatasetError(
                f"{spec.name}: replay of seed {seeds[i]} ended after {len(ep.actions)} of "
                f"{horizon} steps"
            )
        return ep

    episodes = _trajectories(spec, seeds, horizon, job, progress, workers, f"{spec.name} replay")
    meta = _base_meta(spec, "replay", seeds[0] if seeds else 0, None)
    meta.update(count=str(len(seeds)), horizon=str(horizon))
    return _stack_trajectories(episodes, seeds, meta)


def episode_bounds(transitions: Transitions) -> list[tuple[int, int]]:
    """(start, end) of each exploring episode of a D_T, in collection order: a transition whose
    ``next_obs`` is not the following ``obs`` ends an episode (the next one starts at a spawn)."""
    n = len(transitions)
    if n == 0:
        return []
    same = (transitions.next_obs[:-1] == transitions.obs[1:]).flatten(1).all(dim=1)
    ends = [int(i) + 1 for i in torch.nonzero(~same).flatten()] + [n]
    starts = [0, *ends[:-1]]
    return list(zip(starts, ends, strict=True))


def replay_transitions(
    spec: EnvSpec,
    source: Transitions,
    count: int | None = None,
    progress: bool = False,
    workers: int | None = None,
) -> Transitions:
    """The first ``count`` transitions of D_T ``source`` rendered again in ``spec``'s look.

    Episode j of a D_T collected with seed s starts from engine seed ``train_seed(s, j)``;
    replaying its actions gives the same poses in any look of the scenario (checked: a pose
    that differs raises), so transition i here is transition i of ``source`` in another look.
    """
    n = len(source) if count is None else min(_check_count("count", count), len(source))
    seed = int(source.meta.get("seed", "0"))
    bounds = [(a, b) for a, b in episode_bounds(source) if a < n]
    jobs = [(j, a, min(b, n)) for j, (a, b) in enumerate(bounds)]

    def job(env: Any, k: int) -> _Episode:
        j, a, b = jobs[k]
        return _run_episode(env, train_seed(seed, j), None, b - a, actions=source.actions[a:b])

    episodes = _trajectories(
        spec, list(range(len(jobs))), 0, job, progress, workers, f"{spec.name} replay"
    )
    obs, nxt, acts, poses = [], [], [], []
    for (j, a, b), ep in zip(jobs, episodes, strict=True):
        got = torch.from_numpy(ep.poses[: b - a])
        if len(ep.actions) != b - a or not torch.allclose(got, source.poses[a:b], atol=1e-3):
            raise DatasetError(
                f"{spec.name}: replay of episode {j} (engine seed {train_seed(seed, j)}) does "
                "not follow the source's poses; the looks do not share the scenario's geometry"
            )
        obs.append(ep.frames[:-1])
        nxt.append(ep.frames[1:])
        acts.append(ep.actions)
        poses.append(ep.poses[:-1])
    meta = _base_meta(spec, "transitions", seed, None)
    meta.update(count=str(n), source_sha256=source.meta.get("sha256", ""))
    return Transitions(
        obs=torch.from_numpy(np.concatenate(obs)),
        actions=torch.from_numpy(np.concatenate(acts)),
        next_obs=torch.from_numpy(np.concatenate(nxt)),
        poses=torch.from_numpy(np.concatenate(poses)),
        meta=meta,
    )


def replay_depth(spec: EnvSpec, source: Transitions, count: int | None = None) -> torch.Tensor:
    """The depth (N, S, S) uint8 of the first ``count`` observations of D_T ``source``,
    rendered again in ``spec``'s scenario with the engine's depth buffer (one engine, in
    order). The pose alone fixes a frame's depth whatever its look, so this is the geometry
    of every look's pose-paired frame i; a replay whose poses leave the source's raises."""
    n = len(source) if count is None else min(_check_count("count", count), len(source))
    seed = int(source.meta.get("seed", "0"))
    out: list[np.ndarray] = []
    env = make_env(spec, max_episode_steps=None, depth=True)
    try:
        for j, (a, b) in enumerate(episode_bounds(source)):
            if a >= n:
                break
            b = min(b, n)
            _, info = env.reset(seed=train_seed(seed, j))
            for i in range(a, b):
                if not np.allclose(info["pose"], source.poses[i].numpy(), atol=1e-3):
                    raise DatasetError(
                        f"{spec.name}: the depth replay of episode {j} (engine seed "
                        f"{train_seed(seed, j)}) leaves the source's poses at transition {i}"
                    )
                out.append(info["depth"])
                if i + 1 < b:
                    _, _, _, _, info = env.step(int(source.actions[i]))
    finally:
        env.close()
    return torch.from_numpy(np.stack(out))


def load_or_replay_transitions(
    spec: EnvSpec,
    source: Transitions,
    count: int | None = None,
    cache_dir: Path | None = None,
    progress: bool = False,
    workers: int | None = None,
) -> Transitions:
    """:func:`replay_transitions` from the cache, else replayed and cached (keyed by the look
    and the source D_T's content hash; a source without one, never saved, is replayed every
    time)."""
    n = len(source) if count is None else min(count, len(source))
    sha = source.meta.get("sha256", "")
    if not sha:  # a source never saved has no content hash to key a cache file by
        data = replay_transitions(spec, source, n, progress, workers)
        data.meta["env_name"] = spec.name
        return data
    path = dataset_path(
        spec,
        "replayed",
        int(source.meta.get("seed", "0")),
        ExploreConfig(),
        cache_dir,
        count=n,
        source=int(sha[:12] or "0", 16),
    )
    expected = {"spec_hash": spec.spec_hash(), "count": str(n), "source_sha256": sha}
    data = _cached(
        path,
        load_transitions,
        expected,
        lambda: replay_transitions(spec, source, n, progress, workers),
        save_transitions,
    )
    data.meta["env_name"] = spec.name
    return data


def _stack_trajectories(
    episodes: list[_Episode], seeds: list[int], meta: dict[str, str]
) -> Trajectories:
    return Trajectories(
        frames=torch.from_numpy(np.stack([e.frames for e in episodes])),
        actions=torch.from_numpy(np.stack([e.actions for e in episodes])),
        poses=torch.from_numpy(np.stack([e.poses for e in episodes])),
        seeds=list(seeds),
        meta=meta,
    )


def first_observations(transitions: Transitions, count: int) -> torch.Tensor:
    """A target's observations: the first ``count`` of its D_T (the paper's one is o_0), what
    an agent has seen after ``count`` steps, not frames spread over every episode."""
    count = _check_count("count", count)
    if count > len(transitions):
        raise DatasetError(
            f"target observations: asked for {count}, D_T has only {len(transitions)}"
        )
    return transitions.obs[:count]


def observations(transitions: Transitions, count: int | None = None) -> torch.Tensor:
    """D_O: ``count`` observations of D_T, evenly spaced (``count=1``: the first one)."""
    n = len(transitions)
    if count is None:
        return transitions.obs
    count = _check_count("count", count)
    if count > n:
        raise DatasetError(f"D_O: asked for {count} observations, D_T has only {n}")
    idx = torch.from_numpy(np.round(np.linspace(0, n - 1, count)).astype(np.int64))
    return transitions.obs[idx]


# --------------------------------------------------------------------------------------------
# Files


def _content_hash(tensors: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].contiguous()
        h.update(name.encode())
        h.update(str(t.dtype).encode())
        h.update(json.dumps(list(t.shape)).encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()


def _save(path: Path, tensors: dict[str, torch.Tensor], meta: dict[str, str]) -> str:
    meta = {k: v for k, v in meta.items() if k != "sha256"}
    meta["content_sha256"] = _content_hash(tensors)
    data = st_save({k: v.contiguous() for k, v in tensors.items()}, metadata=meta)
    try:
        write_atomic(Path(path), data)
    except OSError as exc:
        raise DatasetError(f"{path}: cannot write dataset: {exc}") from exc
    return hashlib.sha256(data).hexdigest()


def _load(path: Path, kind: str, names: tuple[str, ...]) -> tuple[dict[str, torch.Tensor], dict]:
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read dataset: {exc}") from exc
    try:
        tensors = st_load(data)
        header_len = int.from_bytes(data[:8], "little")
        meta = json.loads(data[8 : 8 + header_len]).get("__metadata__") or {}
    except Exception as exc:  # any decoding failure means a corrupt file
        raise DatasetError(f"{path}: not a readable safetensors file ({exc})") from None
    if meta.get("kind") != kind and not (kind == "trajectories" and meta.get("kind") == "replay"):
        raise DatasetError(f"{path}: holds {meta.get('kind')!r}, expected {kind!r}")
    if meta.get("format") != FORMAT_VERSION:
        raise DatasetError(
            f"{path}: dataset format {meta.get('format')!r}, this version reads {FORMAT_VERSION!r}"
        )
    missing = [n for n in names if n not in tensors]
    if missing:
        raise DatasetError(f"{path}: missing tensors {', '.join(missing)}")
    if _content_hash(tensors) != meta.get("content_sha256"):
        raise DatasetError(f"{path}: content hash mismatch (the file is corrupt)")
    meta = dict(meta)
    meta["sha256"] = hashlib.sha256(data).hexdigest()
    return tensors, meta


_TRANSITION_TENSORS = ("frames", "obs_index", "next_index", "actions", "poses")
_TRAJECTORY_TENSORS = ("frames", "actions", "poses", "seeds")


def save_transitions(t: Transitions, path: str | Path) -> Path:
    """Write D_T atomically; frames shared by consecutive transitions are stored once."""
    path = Path(path)
    n = len(t)
    # o_t+1 of transition i is o_t of transition i+1 within an episode: store each frame once.
    same = torch.zeros(n, dtype=torch.bool)
    if n > 1:
        same[1:] = (t.obs[1:] == t.next_obs[:-1]).flatten(1).all(dim=1)
    frames: list[torch.Tensor] = []
    obs_index = torch.empty(n, dtype=torch.int64)
    next_index = torch.empty(n, dtype=torch.int64)
    k = 0
    for i in range(n):
        if i == 0 or not same[i]:
            frames.append(t.obs[i])
            k += 1
        obs_index[i] = k - 1
        frames.append(t.next_obs[i])
        k += 1
        next_index[i] = k - 1
    tensors = {
        "frames": torch.stack(frames) if frames else t.obs[:0],
        "obs_index": obs_index,
        "next_index": next_index,
        "actions": t.actions.to(torch.int64),
        "poses": t.poses.to(torch.float64),
    }
    t.meta["sha256"] = _save(path, tensors, t.meta)
    return path


def load_transitions(path: str | Path) -> Transitions:
    """Read a D_T file; raises DatasetError naming the file if it is unreadable or corrupt."""
    tensors, meta = _load(Path(path), "transitions", _TRANSITION_TENSORS)
    frames = tensors["frames"]
    try:
        obs = frames[tensors["obs_index"]]
        nxt = frames[tensors["next_index"]]
    except IndexError as exc:
        raise DatasetError(f"{path}: frame index out of range ({exc})") from None
    return Transitions(
        obs=obs, actions=tensors["actions"], next_obs=nxt, poses=tensors["poses"], meta=meta
    )


def save_trajectories(t: Trajectories, path: str | Path) -> Path:
    path = Path(path)
    tensors = {
        "frames": t.frames,
        "actions": t.actions.to(torch.int64),
        "poses": t.poses.to(torch.float64),
        "seeds": torch.tensor(t.seeds, dtype=torch.int64),
    }
    t.meta["sha256"] = _save(path, tensors, t.meta)
    return path


def load_trajectories(path: str | Path) -> Trajectories:
    """Read a test-trajectory file; raises DatasetError naming the file if it is corrupt."""
    tensors, meta = _load(Path(path), "trajectories", _TRAJECTORY_TENSORS)
    return Trajectories(
        frames=tensors["frames"],
        actions=tensors["actions"],
        poses=tensors["poses"],
        seeds=[int(s) for s in tensors["seeds"].tolist()],
        meta=meta,
    )


def dataset_path(
    spec: EnvSpec,
    kind: str,
    seed: int,
    explore: ExploreConfig,
    cache: Path | None = None,
    **sizes: int,
) -> Path:
    """Cache file of a dataset: named by the spec hash and a hash of everything that decides it."""
    key = json.dumps(
        {
            "format": FORMAT_VERSION,
            "kind": kind,
            "spec_hash": spec.spec_hash(),
            "seed": seed,
            "policy": describe_policy(explore),
            **sizes,
        },
        sort_keys=True,
    )
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    folder = Path(cache) if cache is not None else cache_dir() / "datasets"
    return folder / f"{kind}-{spec.spec_hash()[:12]}-{digest}.safetensors"


def _expect(meta: dict, expected: dict[str, str], path: Path) -> None:
    for k, v in expected.items():
        if meta.get(k) != v:
            raise DatasetError(f"{path}: metadata {k}={meta.get(k)!r}, expected {v!r}")


def _check_writable(folder: Path) -> None:
    """Raise OSError unless ``folder`` exists (made here if need be) and takes new files."""
    folder.mkdir(parents=True, exist_ok=True)
    if not os.access(folder, os.W_OK | os.X_OK):
        raise PermissionError(13, "Permission denied", str(folder))


def _cached(
    path: Path,
    load: Callable[[Path], Any],
    expected: dict[str, str],
    collect: Callable[[], Any],
    save: Callable[[Any, Path], Any],
) -> Any:
    try:
        present = path.exists()
        if not present:
            _check_writable(path.parent)  # before collecting, not after
    except OSError as exc:
        raise DatasetError(
            f"cannot use the dataset cache folder {path.parent} ({exc.strerror or exc}); "
            "set TEM_CONTINUAL_CACHE to a folder you can write"
        ) from None
    if present:
        try:
            data = load(path)
            _expect(data.meta, expected, path)
            return data
        except DatasetError as exc:
            warnings.warn(f"{exc}; collecting it again", stacklevel=3)
    data = collect()
    save(data, path)
    return data


def load_or_collect_transitions(
    spec: EnvSpec,
    count: int,
    seed: int,
    explore: ExploreConfig,
    cache_dir: Path | None = None,
    progress: bool = True,
    workers: int | None = None,
) -> Transitions:
    """D_T from the cache, else collected and cached (a bad cache file is warned about and
    collected again). ``meta["sha256"]`` is the file's sha256."""
    path = dataset_path(spec, "transitions", seed, explore, cache_dir, count=count)
    expected = {
        "spec_hash": spec.spec_hash(),
        "seed": str(seed),
        "count": str(count),
        "policy": describe_policy(explore),
    }
    data = _cached(
        path,
        load_transitions,
        expected,
        lambda: collect_transitions(spec, count, seed, explore, progress, workers),
        save_transitions,
    )
    data.meta["env_name"] = spec.name
    return data


def load_or_collect_trajectories(
    spec: EnvSpec,
    n: int,
    horizon: int,
    seed: int,
    explore: ExploreConfig,
    cache_dir: Path | None = None,
    progress: bool = True,
    workers: int | None = None,
) -> Trajectories:
    """Test trajectories from the cache, else collected and cached."""
    path = dataset_path(spec, "trajectories", seed, explore, cache_dir, count=n, horizon=horizon)
    expected = {
        "spec_hash": spec.spec_hash(),
        "seed": str(seed),
        "count": str(n),
        "horizon": str(horizon),
        "policy": describe_policy(explore),
    }
    data = _cached(
        path,
        load_trajectories,
        expected,
        lambda: collect_trajectories(spec, n, horizon, seed, explore, progress, workers),
        save_trajectories,
    )
    data.meta["env_name"] = spec.name
    return data
