"""The pose core (``model.dynamics: pose``): trained on real ViZDoom D_T with its poses, it moves,
localises far better than chance, is stored with its map, and refuses what it cannot use."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import torch

from tem_continual import HeadStore
from tem_continual.data import collect_transitions
from tem_continual.envs import ACTIONS
from tem_continual.errors import DatasetError, TemContinualError
from tem_continual.models import TEM
from tem_continual.models.pose import PosePredictor
from tem_continual.protocol import EnvSpec, ExploreConfig, ModelConfig, Phase1Config, Phase2Config
from tem_continual.training import train_phase1, train_phase2, windows_from_transitions
from tem_continual.training.phases import encode_frames
from tem_continual.training.pose import consecutive, map_indices, pose_change

SIZE = 32
POSE_TEM = ModelConfig(
    latent_dim=16, head_channels=8, core_channels=[16, 32], predictor_hidden=64,
    predictor_factors=64, dynamics="pose", pose_candidates=16, pose_map=240,
)  # fmt: skip


def state(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in module.state_dict().items()}


@pytest.fixture(scope="module")
def source() -> SimpleNamespace:
    """A small real D_T of the source (poses recorded) and a pose core trained on it."""
    data = collect_transitions(
        EnvSpec(name="source", frame_size=SIZE), 480, 0, ExploreConfig(episode_steps=120),
        progress=False,
    )  # fmt: skip
    torch.manual_seed(0)
    model = TEM.build(POSE_TEM, len(ACTIONS), SIZE)
    train_phase1(model, data.obs, Phase1Config(epochs=4, batch_size=32, lr=2e-3), progress=False)
    frozen = {n: state(getattr(model.core, n)) for n in ("encoder", "decoder")}
    frozen["head"] = state(model.head)
    history = train_phase2(
        model, data, Phase2Config(epochs=60, batch_size=32, lr=3e-3), progress=False
    )
    return SimpleNamespace(data=data, model=model.eval(), frozen=frozen, history=history)


def test_the_pose_core_learns_the_moves_with_the_abstractor_frozen(source) -> None:
    model, data = source.model, source.data
    for name, before in source.frozen.items():
        module = model.head if name == "head" else getattr(model.core, name)
        assert all(torch.equal(before[k], v) for k, v in module.state_dict().items()), name
    pred = model.core.predictor
    assert isinstance(pred, PosePredictor)
    t = consecutive(data)
    poses = data.poses.to(torch.float32)
    with torch.no_grad():
        moved = pred.moved(poses[t], data.actions[t])
        back = pred.moved(poses[t + 1], data.actions[t], inverse=True)
    stay = pose_change(poses[t], poses[t + 1]).pow(2).sum(1).mean()  # "nothing moves"
    assert pose_change(moved, poses[t + 1]).pow(2).sum(1).mean() < 0.1 * stay
    assert pose_change(back, poses[t]).pow(2).sum(1).mean() < 0.1 * stay
    assert source.history.epochs[-1]["latent"] < source.history.epochs[0]["latent"]


def test_the_map_keeps_evenly_spaced_frames_and_localises_held_out_ones_better_than_chance(
    source,
) -> None:
    model, data = source.model, source.data
    pred = model.core.predictor
    kept = map_indices(len(data), POSE_TEM.pose_map)
    assert len(set(kept.tolist())) == POSE_TEM.pose_map and int(kept[-1]) == len(data) - 1
    assert pred.map_z.shape == (POSE_TEM.pose_map, POSE_TEM.latent_dim)
    assert torch.equal(pred.map_pose, data.poses[kept].to(torch.float32))
    c = 4  # frames s .. s + c - 1 of one episode, the last one left out of the map
    starts = windows_from_transitions(data, c).index[:, 0]
    held_out = ~torch.isin(starts + c - 1, kept)
    starts = starts[held_out][::5]
    idx = starts[:, None] + torch.arange(c)[None]
    z = encode_frames(model, data.obs[idx.flatten()]).view(len(idx), c, -1)
    got = pred.localise(z, data.actions[idx[:, :-1]])
    truth = data.poses[idx[:, -1]].to(torch.float32)
    err = (got[:, :2] - truth[:, :2]).norm(dim=1)
    rng = torch.Generator().manual_seed(0)
    chance = (pred.map_pose[torch.randint(len(kept), (len(idx),), generator=rng), :2]
              - truth[:, :2]).norm(dim=1)  # fmt: skip
    assert len(idx) >= 20
    assert err.median() < 0.5 * chance.median()


def test_the_pose_keys_decide_a_pose_core_and_nothing_else() -> None:
    from tem_continual.protocol import protocol_from_mapping

    base = {"name": "p", "sequence": [{"name": "source"}], "data": {"transitions": 300}}
    markov = protocol_from_mapping(base)
    other = protocol_from_mapping({**base, "model": {"pose_map": 200, "pose_candidates": 8}})
    assert markov.settings_hash("model") == other.settings_hash("model")
    pose = protocol_from_mapping({**base, "model": {"dynamics": "pose", "pose_map": 300}})
    smaller = protocol_from_mapping({**base, "model": {"dynamics": "pose", "pose_map": 200}})
    assert pose.settings_hash("model") != smaller.settings_hash("model")


def kinematics(pose: torch.Tensor, action: torch.Tensor, inverse: bool = False) -> torch.Tensor:
    """Exact moves of a wall-less maze: forward 10 units along the heading, turns of 30 deg."""
    sign = -1.0 if inverse else 1.0
    ahead = (action == 0).to(pose.dtype) * 10.0 * sign
    heading = torch.deg2rad(pose[:, 2])
    turn = ((action == 1).to(pose.dtype) - (action == 2).to(pose.dtype)) * 30.0 * sign
    return torch.stack(
        [pose[:, 0] + ahead * heading.cos(), pose[:, 1] + ahead * heading.sin(),
         (pose[:, 2] + turn) % 360], dim=1,
    )  # fmt: skip


def exact_paths(
    actions: torch.Tensor, mapped: int, g: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Two contexts walked by :func:`kinematics` from fixed starts along ``actions`` (2, C - 1):
    their paths (2, C, 3), a map's poses (200 random ones, then each path's pose at frame
    ``mapped``, the only context frame in the map) and a pose box holding them all (inside
    [-1, 1] after scaling: no Fourier aliases)."""
    paths = []
    for start, acts in zip(([40.0, 50.0, 10.0], [20.0, 70.0, 200.0]), actions, strict=True):
        path = [torch.tensor([start])]
        for a in acts:
            path.append(kinematics(path[-1], a[None]))
        paths.append(torch.cat(path))
    out = torch.stack(paths)
    others = torch.cat(
        [torch.rand(200, 2, generator=g) * 100, torch.rand(200, 1, generator=g) * 360], 1
    )
    poses = torch.cat([others, out[:, mapped]])
    return out, poses, torch.cat([poses, out.flatten(0, 1)])


def test_localising_carries_proposals_back_and_forward_along_each_samples_actions() -> None:
    """With an exact renderer and exact moves, contexts whose only frame in the map is the
    middle one are localised exactly at every frame: the proposal is carried back (m⁻¹) and
    forward (m) along that sample's actions, and the path that explains every latent wins."""
    g = torch.Generator().manual_seed(0)
    pred = PosePredictor(
        latent_dim=8, n_actions=3, hidden=8, frequencies=2, candidates=3, map_size=202
    )
    w = torch.randn(pred.features.size, 8, generator=g)
    pred.moved = kinematics
    pred.rendered = lambda pose: pred.features(pose) @ w
    actions = torch.tensor([[0, 1, 0, 0, 2, 0], [2, 0, 0, 1, 0, 0]])
    paths, poses, box = exact_paths(actions, 3, g)  # (2, 7, 3)
    pred.features.set_box(box)  # rendered() below needs it before set_map sets it
    pred.set_map(pred.rendered(poses), poses, torch.ones(1, 3), box=box)
    z = pred.rendered(paths.flatten(0, 1)).view(2, 7, -1)
    assert torch.allclose(pred.localise_path(z, actions), paths, atol=1e-3)
    assert torch.allclose(pred.localise(z, actions), paths[:, -1], atol=1e-3)


def test_hypotheses_are_the_best_poses_that_lie_apart_with_equal_weights() -> None:
    """A pose joins the kept ones in score order unless a kept one is within two mean position
    steps and 20 degrees of it (headings compared across 0/360); empty slots weigh nothing."""
    pred = PosePredictor(
        latent_dim=4, n_actions=3, hidden=8, frequencies=2, candidates=4, map_size=8,
        hypotheses=3,
    )  # fmt: skip
    pred.step_scale.copy_(torch.tensor([5.0, 5.0, 20.0]))  # same position: within 10 units
    ends = torch.tensor([
        [[0, 0, 0], [3, 0, 10], [0, 0, 180], [50, 0, 0], [100, 0, 0]],  # 2 near 1; 4 left out
        [[0, 0, 350], [1, 1, 5], [2, 0, 0], [0, 2, 355], [9, 0, 20]],  # all one hypothesis
    ], dtype=torch.float32)  # fmt: skip
    score = torch.tensor([[1.0, 2, 3, 4, 5], [2.0, 1, 3, 4, 5]])
    poses, weights, _ = pred.distinct(ends, score)
    assert torch.equal(poses[0], ends[0, [0, 2, 3]])
    assert torch.allclose(weights[0], torch.full((3,), 1 / 3))
    assert torch.equal(poses[1], ends[1, [1, 1, 1]])  # the best, at weight 1
    assert torch.equal(weights[1], torch.tensor([1.0, 0, 0]))


def test_a_pose_core_with_hypotheses_predicts_the_mean_of_their_frames(source) -> None:
    """With H > 1 the first hypothesis is the single best localisation, and the rollout is
    the weighted mean of the rollouts each hypothesis' pose gives alone."""
    model, data = source.model, source.data
    pred = model.core.predictor
    steps, c = 8, 4
    starts = windows_from_transitions(data, steps).index[::60, 0][:4]
    idx = starts[:, None] + torch.arange(steps + 1)[None]
    frames = data.obs[idx].permute(0, 1, 4, 2, 3).float() / 255
    actions = data.actions[idx[:, :-1]]
    z = encode_frames(model, data.obs[idx[:, :c].flatten()]).view(len(idx), c, -1)
    try:
        pred.hypotheses = 3
        hyp = pred.localise_hypotheses(z, actions[:, : c - 1])
        with torch.no_grad():
            mixed = model.rollout(frames[:, :c], actions[:, c - 1 :], "latent", actions[:, : c - 1])
    finally:
        pred.hypotheses = 1
    assert hyp.poses.shape == (4, 3, 3) and torch.allclose(hyp.weights.sum(1), torch.ones(4))
    assert torch.allclose(hyp.poses[:, 0], pred.localise(z, actions[:, : c - 1]), atol=1e-4)
    assert (hyp.weights[:, 1] > 0).any()  # some context fits a second pose
    each = []
    with torch.no_grad():
        for i in range(3):
            state, out = hyp.poses[:, i], []
            for k in range(steps - c + 1):
                zk, state = model.step(z[:, -1], actions[:, c - 1 + k], state)
                out.append(model.decode(zk))
            each.append(torch.stack(out, dim=1))
    want = sum(hyp.weights[:, i, None, None, None, None] * each[i] for i in range(3))
    assert torch.allclose(mixed, want, atol=1e-5)


def test_one_step_scoring_warms_all_windows_of_a_trajectory_at_once_with_the_same_answer(
    source,
) -> None:
    """``one_step_windows`` (what the scorer uses for a pose core after C frames) localises
    every window of a trajectory from shared carries; it must choose the poses and predict the
    frames that localising and predicting each window alone gives."""
    from tem_continual.evaluation.metrics import (
        context_one_step_errors,
        one_step_errors,
        trajectory_contexts,
    )

    model, data = source.model, source.data
    steps, c = 9, 4
    starts = windows_from_transitions(data, steps).index[::40, 0][:3]
    idx = starts[:, None] + torch.arange(steps + 1)[None]
    frames, actions = data.obs[idx].numpy(), data.actions[idx[:, :-1]].numpy()
    assert np.array_equal(data.obs[idx[:, -1]], data.next_obs[idx[:, -2]])  # one episode each
    pred = model.core.predictor
    z = encode_frames(model, data.obs[idx.flatten()]).view(len(idx), steps + 1, -1)
    a = torch.as_tensor(actions)
    last, poses = pred.warm_windows(z[:, :steps], a[:, : steps - 1], c)
    alone = torch.stack(
        [pred.localise(z[:, w : w + c], a[:, w : w + c - 1]) for w in range(steps - c + 1)],
        dim=1,
    )
    assert poses.shape == alone.shape == (3, steps - c + 1, 3)
    assert torch.allclose(poses, alone, atol=1e-4)
    assert torch.equal(last, z[:, c - 1 : steps])
    ctx, past, acts, nxt = trajectory_contexts(frames, actions, c)
    each = model.predict(ctx, acts[:, None], context_actions=past)[:, 0]
    shared = model.one_step_windows(frames, actions, c)
    assert shared.shape == each.shape == nxt.shape
    assert np.abs(shared.astype(int) - each.astype(int)).max() <= 1  # float rounding only
    fast = context_one_step_errors(model, frames, actions, context=c)
    slow = one_step_errors(model, ctx, acts, nxt, context_actions=past)
    assert fast.keys() == slow.keys()
    assert all(abs(fast[k] - slow[k]) <= 1e-3 * max(abs(slow[k]), 1e-6) for k in slow)
    try:  # the same with hypotheses: each window's, and the mean of their frames
        pred.hypotheses = 3
        _, hyp = pred.warm_windows(z[:, :steps], a[:, : steps - 1], c)
        for w in range(steps - c + 1):
            alone_h = pred.localise_hypotheses(z[:, w : w + c], a[:, w : w + c - 1])
            assert torch.allclose(hyp.poses[:, w], alone_h.poses, atol=1e-4)
            assert torch.equal(hyp.weights[:, w], alone_h.weights)
        each = model.predict(ctx, acts[:, None], context_actions=past)[:, 0]
        shared = model.one_step_windows(frames, actions, c)
    finally:
        pred.hypotheses = 1
    assert np.abs(shared.astype(int) - each.astype(int)).max() <= 1
    with pytest.raises(TemContinualError, match="1 <= context <= 9"):
        model.one_step_windows(frames, actions, steps + 1)
    with pytest.raises(TemContinualError, match="windows of 4 frames"):
        pred.warm_windows(z[:, :steps], a[:, :2], c)


def test_a_pose_core_is_stored_with_its_map_and_predicts_the_same_loaded(
    source, tmp_path: Path
) -> None:
    store = HeadStore(tmp_path / "store", create=True)
    try:
        store.save_core(source.model)
        version = store.save_head("source", source.model)
        loaded = store.load("source", version)
    finally:
        store.close()
    assert loaded.core.predictor.map_z.shape == source.model.core.predictor.map_z.shape
    obs = source.data.obs[:6].numpy().reshape(2, 3, SIZE, SIZE, 3)
    past, actions = [[0, 1], [2, 0]], [[0, 0, 1], [1, 2, 0]]
    want = source.model.predict(obs, actions, context_actions=past)
    assert np.array_equal(loaded.predict(obs, actions, context_actions=past), want)
    one = source.data.obs[:2].numpy()
    assert np.array_equal(loaded.predict(one, actions), source.model.predict(one, actions))
    with torch.no_grad():  # one step from a cold state (what the dynamics adaptation uses)
        z = loaded.encode(torch.as_tensor(one).permute(0, 3, 1, 2).float() / 255)
        a = torch.tensor([0, 1])
        first = loaded.rollout(torch.as_tensor(one).permute(0, 3, 1, 2).float() / 255, a[:, None])
        assert torch.equal(loaded.decode(loaded.step_latent(z, a)), first[:, 0])


def stored_as(source, tmp_path: Path, **used: object) -> tuple[TEM, TEM]:
    """The trained pose core with other use-only settings (``used``), and it loaded back from
    a real store."""
    model = TEM.build(dataclasses.replace(POSE_TEM, **used), len(ACTIONS), SIZE)
    model.load_state_dict(source.model.state_dict())
    model.eval()
    store = HeadStore(tmp_path / "store", create=True)
    try:
        store.save_core(model)
        loaded = store.load("source", store.save_head("source", model))
    finally:
        store.close()
    return model, loaded


def test_a_pose_core_keeps_its_hypotheses_through_the_store(source, tmp_path: Path) -> None:
    three, loaded = stored_as(source, tmp_path, pose_hypotheses=3)
    assert loaded.core.predictor.hypotheses == 3
    obs = source.data.obs[:8].numpy().reshape(2, 4, SIZE, SIZE, 3)
    past, actions = [[0, 1, 0], [2, 0, 0]], [[0, 0, 1], [1, 2, 0]]
    want = three.predict(obs, actions, context_actions=past)
    assert np.array_equal(loaded.predict(obs, actions, context_actions=past), want)
    assert not np.array_equal(source.model.predict(obs, actions, context_actions=past), want)


def test_an_untrained_pose_core_refuses_to_predict() -> None:
    model = TEM.build(POSE_TEM, len(ACTIONS), SIZE)
    with pytest.raises(TemContinualError, match="no map"):
        model.predict(np.zeros((SIZE, SIZE, 3), np.uint8), [0, 1])


def test_pose_phase_two_needs_transitions_with_their_poses(source) -> None:
    model = TEM.build(POSE_TEM, len(ACTIONS), SIZE)
    d = source.data
    no_poses = SimpleNamespace(obs=d.obs, actions=d.actions, next_obs=d.next_obs, meta={})
    trajectories = SimpleNamespace(frames=d.obs[None, :5], actions=d.actions[None, :4])
    for bad in (no_poses, trajectories):
        with pytest.raises(DatasetError, match="pose core"):
            train_phase2(model, bad, Phase2Config(epochs=1), progress=False)
    wrong = dataclasses.replace(d, poses=d.poses[:, :2])
    with pytest.raises(DatasetError, match="poses must be"):
        train_phase2(model, wrong, Phase2Config(epochs=1), progress=False)
    short = dataclasses.replace(d, obs=d.obs[:100], actions=d.actions[:100],
                                next_obs=d.next_obs[:100], poses=d.poses[:100])  # fmt: skip
    with pytest.raises(DatasetError, match="pose_map is 240, more than D_T's 100"):
        train_phase2(model, short, Phase2Config(epochs=1), progress=False)


def test_a_protocol_whose_pose_map_outgrows_its_d_t_is_refused() -> None:
    from tem_continual.errors import ProtocolError
    from tem_continual.protocol import protocol_from_mapping

    base = {"name": "p", "sequence": [{"name": "source"}], "data": {"transitions": 300}}
    ok = protocol_from_mapping({**base, "model": {"dynamics": "pose", "pose_map": 300}})
    assert ok.model.dynamics == "pose" and ok.model.pose_map == 300
    with pytest.raises(ProtocolError, match=r"model\.pose_map: 301 map entries"):
        protocol_from_mapping({**base, "model": {"dynamics": "pose", "pose_map": 301}})


def exact_keyed_core(
    seed: int, **kw: Any
) -> tuple[PosePredictor, torch.Tensor, torch.Tensor, torch.Generator]:
    """A keyed pose core with the offset (``kw``: its other settings) whose moves are
    :func:`kinematics` and whose renders of z and of keys are fixed random linear maps of the
    pose features, mapped so that it localises :func:`exact_paths`' two contexts exactly:
    (it, their actions (2, 5), their paths (2, 6, 3), the generator, for more draws)."""
    g = torch.Generator().manual_seed(seed)
    pred = PosePredictor(
        latent_dim=6, n_actions=3, hidden=8, frequencies=2, candidates=3, map_size=202,
        key_dim=8, offset=True, **kw,
    )  # fmt: skip
    wz = torch.randn(pred.features.size, 6, generator=g)
    wk = torch.randn(pred.features.size, 8, generator=g)
    pred.moved = kinematics
    pred.rendered = lambda pose: pred.features(pose) @ wz
    pred.rendered_key = lambda pose: pred.features(pose) @ wk
    actions = torch.tensor([[0, 1, 0, 0, 2], [2, 0, 0, 1, 0]])
    paths, poses, box = exact_paths(actions, 2, g)  # (2, 6, 3)
    pred.features.set_box(box)
    pred.set_map(
        pred.rendered(poses), poses, torch.ones(1, 3), box=box, keys=pred.rendered_key(poses)
    )
    return pred, actions, paths, g


def test_the_offset_recovers_a_looks_constant_displacement_of_z() -> None:
    """``model.pose_offset``: a keyed core that localises a context exactly (exact moves, an
    exact key render) on a look whose latents are the source's renders shifted by a constant
    δ measures δ from the context and adds it to every render it predicts."""
    pred, actions, paths, _ = exact_keyed_core(1, hypotheses=2)
    delta = torch.tensor([[0.5, -1.0, 2.0, 0.0, 0.3, -0.7], [-2.0, 0.1, 0.0, 1.5, -0.4, 0.9]])
    z = pred.rendered(paths.flatten(0, 1)).view(2, 6, -1) + delta[:, None]
    keys = pred.rendered_key(paths.flatten(0, 1)).view(2, 6, -1)
    last, hyp = pred.warm(z, actions, keys)
    assert torch.allclose(hyp.poses[:, 0], paths[:, -1], atol=1e-3)
    assert torch.allclose(hyp.offsets[:, 0], delta, atol=1e-3)
    nxt = kinematics(paths[:, -1], torch.tensor([0, 1]))
    z_next, moved = pred.step(last, torch.tensor([0, 1]), hyp)
    assert torch.allclose(z_next[:, 0], pred.rendered(nxt) + delta, atol=1e-3)
    assert torch.equal(moved.offsets, hyp.offsets)  # the offset stays with its hypothesis
    pred.offset = False
    _, plain = pred.warm(z, actions, keys)
    assert plain.offsets is None
    z_plain, _ = pred.step(last, torch.tensor([0, 1]), plain)
    assert torch.allclose(z_plain[:, 0], pred.rendered(nxt), atol=1e-3)


@pytest.mark.parametrize("decay", [1.0, 0.5, 0.0])
def test_the_offsets_decay_weighs_the_frames_nearest_the_last(decay: float) -> None:
    """``model.pose_offset_decay`` λ: on a look whose displacement of z drifts along the
    context (δ_t = δ_0 + t v), an exactly localising core measures the mean of δ_t weighted
    λ^(C - 1 - t): the plain mean at λ = 1, the last frame's δ at λ = 0."""
    pred, actions, paths, g = exact_keyed_core(2, hypotheses=1, offset_decay=decay)
    drift = torch.randn(2, 1, 6, generator=g) + torch.arange(6.0)[None, :, None] * torch.randn(
        2, 1, 6, generator=g
    )  # (2, 6, 6): δ_t per context frame t
    z = pred.rendered(paths.flatten(0, 1)).view(2, 6, -1) + drift
    keys = pred.rendered_key(paths.flatten(0, 1)).view(2, 6, -1)
    _, hyp = pred.warm(z, actions, keys)
    weights = decay ** torch.arange(5.0, -1.0, -1.0)  # frame t weighs λ^(5 - t); 0^0 is 1
    want = (drift * (weights / weights.sum())[None, :, None]).sum(dim=1)
    assert torch.allclose(hyp.offsets[:, 0], want, atol=1e-3)
    if decay == 0.0:
        assert torch.allclose(hyp.offsets[:, 0], drift[:, -1], atol=1e-3)


def test_with_the_offset_every_window_scores_as_it_would_alone(source) -> None:
    """With ``pose_offset`` (and one hypothesis, so the state is still :class:`Hypotheses`),
    the shared windows measure each window's offset from that window's own frames: poses and
    offsets as warming each window alone gives, and the one-step frames of ``predict``."""
    from tem_continual.evaluation.metrics import trajectory_contexts

    model, data = source.model, source.data
    pred = model.core.predictor
    steps, c = 9, 4
    starts = windows_from_transitions(data, steps).index[::40, 0][:3]
    idx = starts[:, None] + torch.arange(steps + 1)[None]
    frames, actions = data.obs[idx].numpy(), data.actions[idx[:, :-1]].numpy()
    z = encode_frames(model, data.obs[idx.flatten()]).view(len(idx), steps + 1, -1)
    a = torch.as_tensor(actions)
    ctx, past, acts, _ = trajectory_contexts(frames, actions, c)
    plain = model.predict(ctx, acts[:, None], context_actions=past)[:, 0]
    try:
        pred.offset = True
        _, hyp = pred.warm_windows(z[:, :steps], a[:, : steps - 1], c)
        for w in range(steps - c + 1):
            _, alone = pred.warm(z[:, w : w + c], a[:, w : w + c - 1])
            assert torch.allclose(hyp.poses[:, w], alone.poses, atol=1e-4)
            assert torch.allclose(hyp.offsets[:, w], alone.offsets, atol=1e-4)
        each = model.predict(ctx, acts[:, None], context_actions=past)[:, 0]
        shared = model.one_step_windows(frames, actions, c)
    finally:
        pred.offset = False
    assert np.abs(shared.astype(int) - each.astype(int)).max() <= 1  # float rounding only
    assert not np.array_equal(each, plain)  # the offset moves the source's predictions too


def test_the_offset_is_how_a_core_is_used_kept_through_the_store(source, tmp_path: Path) -> None:
    """``pose_offset`` learns nothing: off it leaves every settings hash as it was, on it
    travels with the core's architecture through the store, and ``use_as`` (``--reuse``,
    ``benchmarks/family.py --cores``) turns it on for a core trained without it."""
    from tem_continual.protocol import protocol_from_mapping
    from tem_continual.single_env import use_as

    base = {"name": "p", "sequence": [{"name": "source"}], "data": {"transitions": 300},
            "model": {"dynamics": "pose", "pose_map": 300}}  # fmt: skip
    off = protocol_from_mapping(base)
    explicit = protocol_from_mapping({**base, "model": {**base["model"], "pose_offset": False}})
    on = protocol_from_mapping({**base, "model": {**base["model"], "pose_offset": True}})
    decay = {**base, "model": {**base["model"], "pose_offset_decay": 0.5}}
    plain_mean = {**base, "model": {**base["model"], "pose_offset_decay": 1.0}}
    assert off.settings_hash("model") == explicit.settings_hash("model")
    assert off.settings_hash("model") != on.settings_hash("model")
    assert off.settings_hash("model") == protocol_from_mapping(plain_mean).settings_hash("model")
    assert off.settings_hash("model") != protocol_from_mapping(decay).settings_hash("model")
    shifted, loaded = stored_as(source, tmp_path, pose_offset=True, pose_offset_decay=0.5)
    assert loaded.core.predictor.offset and loaded.arch.model.pose_offset
    assert loaded.core.predictor.offset_decay == 0.5 == loaded.arch.model.pose_offset_decay
    obs = source.data.obs[:8].numpy().reshape(2, 4, SIZE, SIZE, 3)
    past, actions = [[0, 1, 0], [2, 0, 0]], [[0, 0, 1], [1, 2, 0]]
    want = shifted.predict(obs, actions, context_actions=past)
    assert np.array_equal(loaded.predict(obs, actions, context_actions=past), want)
    plain = TEM.build(POSE_TEM, len(ACTIONS), SIZE)
    plain.load_state_dict(source.model.state_dict())
    plain.eval()
    assert not np.array_equal(plain.predict(obs, actions, context_actions=past), want)
    use_as(plain, dataclasses.replace(plain.arch.model, pose_offset=True))
    assert not np.array_equal(plain.predict(obs, actions, context_actions=past), want)
    use_as(plain, dataclasses.replace(plain.arch.model, pose_offset=True, pose_offset_decay=0.5))
    assert np.array_equal(plain.predict(obs, actions, context_actions=past), want)
