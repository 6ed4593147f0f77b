"""The edge localiser (``model.localiser: edges``): a key of each frame's Sobel edges, trained
over a family's pose pairs on real ViZDoom frames, is what a keyed pose core localises by; z is
still what it renders, the rest of the core is untouched by its training, and the store, the
continual run and zero forgetting see an ordinary core."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
import yaml
from click.testing import CliRunner

from tem_continual import HeadStore, load_protocol
from tem_continual.cli import main
from tem_continual.data import replay_depth
from tem_continual.errors import DatasetError, ProtocolError, TemContinualError
from tem_continual.evaluation.alignment import alignment, key_alignment
from tem_continual.family import EnvironmentFamily
from tem_continual.models import TEM
from tem_continual.models.base import to_float
from tem_continual.models.localiser import DEPTH_SIZE, depth_target, edges
from tem_continual.protocol import protocol_from_mapping
from tem_continual.trainers import TEMTrainer
from tem_continual.training.localiser import train_localiser
from tem_continual.training.phases import encode_frames
from tem_continual.training.pose import map_indices

HERE = Path(__file__).parent
EDGES = HERE / "protocols" / "tiny_family_pose_edges.yaml"
PLAIN = HERE / "protocols" / "tiny_family_pose.yaml"


def state(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in module.state_dict().items()}


@pytest.fixture(scope="module")
def keyed() -> SimpleNamespace:
    """tiny_family_pose_edges.yaml's core, trained as the runner trains it, with its family."""
    p = load_protocol(EDGES)
    family = EnvironmentFamily(p, progress=False)
    source = p.source.name
    looks, wider = family.look_frames(), family.localiser_frames()
    model = TEMTrainer(p, progress=False).train_source(
        family.observations(source), family.transitions(source), looks, wider
    )
    return SimpleNamespace(p=p, family=family, looks=looks, wider=wider, model=model)


def test_the_localiser_looks_are_the_familys_and_more_of_its_draw(keyed) -> None:
    """localiser_looks 5 over a family of 3: the family's own pose-paired frames first, then
    two more looks of the same draw with the same poses."""
    looks, wider = keyed.looks, keyed.wider
    assert wider.shape == (5, *looks.shape[1:])
    assert torch.equal(wider[:3], looks)
    five = dataclasses.replace(keyed.p.family, looks=5)
    bigger = EnvironmentFamily(dataclasses.replace(keyed.p, family=five), progress=False)
    assert torch.equal(bigger.look_frames(), wider)  # the first 5 looks of the family's draw
    assert not torch.equal(wider[3], wider[4]) and not torch.equal(wider[3], looks[1])
    own = dataclasses.replace(
        keyed.p, training=dataclasses.replace(
            keyed.p.training,
            phase1=dataclasses.replace(keyed.p.training.phase1, localiser_looks=0),
        ),
    )  # fmt: skip
    assert torch.equal(EnvironmentFamily(own, progress=False).localiser_frames(), looks)


def test_edges_keep_where_a_frame_changes_and_drop_its_colour_and_light(keyed) -> None:
    frames = to_float(keyed.looks[1, :8])
    e = edges(frames)
    assert e.shape == frames.shape and float(e.min()) >= 0.0 and float(e.max()) <= 1.0
    assert torch.allclose(edges(frames[:, [2, 0, 1]]), e, atol=1e-6)  # any channel order
    dim = edges(frames * 0.6)  # the same frame in a darker light
    assert torch.allclose(dim, e, atol=1e-5)
    flat = torch.full((1, 3, 8, 8), 0.4)
    assert float(edges(flat).abs().max()) < 1e-5  # float rounding of the grey level only
    step = torch.zeros((1, 3, 8, 8))
    step[..., 4:] = 1.0  # a vertical edge: a horizontal response only
    assert float(edges(step)[0, 0].max()) > 0.0 and float(edges(step)[0, 1].abs().max()) == 0.0


def test_a_keys_frame_is_the_same_in_any_channel_order(keyed) -> None:
    frames = to_float(keyed.looks[2, :6])
    loc = keyed.model.core.localiser
    with torch.no_grad():
        assert torch.allclose(loc(frames[:, [1, 2, 0]]), loc(frames), atol=1e-5)


def test_the_localiser_starts_from_the_core_and_trains_alone(keyed) -> None:
    """A copy of the trained core: the localiser starts as its conditioner and f_S, and its
    training leaves every other part of the core and the head bit-identical."""
    p, model = keyed.p, keyed.model
    copy = type(model)(model.arch, head=model.clone_head(), core=None)
    copy.core.load_state_dict(model.core.state_dict())
    copy.core.localiser.start_from(copy.core.looks, copy.core.encoder)
    assert all(
        torch.equal(v, copy.core.encoder.state_dict()[k])
        for k, v in copy.core.localiser.encoder.state_dict().items()
    )
    others = {n: state(m) for n, m in copy.core.named_children() if n != "localiser"}
    head = state(copy.head)
    cfg = dataclasses.replace(p.training.phase1, localiser_steps=12, localiser_batch=8)
    history = train_localiser(copy, keyed.looks, cfg, seed=1, progress=False)
    assert len(history.steps) == 12 and "infonce" in history.epochs[-1]
    for name, before in others.items():
        after = getattr(copy.core, name).state_dict()
        assert all(torch.equal(before[k], after[k]) for k in before), name
    assert all(torch.equal(head[k], v) for k, v in copy.head.state_dict().items())
    moved = state(copy.core.localiser.encoder)
    assert any(not torch.equal(moved[k], v) for k, v in copy.core.encoder.state_dict().items())
    again = type(model)(model.arch, head=model.clone_head(), core=None)
    again.core.load_state_dict(model.core.state_dict())
    train_localiser(again, keyed.looks, cfg, seed=1, progress=False)
    retrained = again.core.localiser.encoder.state_dict()
    assert all(torch.equal(moved[k], v) for k, v in retrained.items())  # seeded: the same
    with pytest.raises(TemContinualError, match="at least two looks"):
        train_localiser(again, keyed.looks[:1], cfg, progress=False)


def test_a_keyed_core_localises_by_the_keys_and_not_the_latents(keyed) -> None:
    """Phase II kept the map frames' keys; a context of map frames localises to the same
    poses whatever latents come with it, and not at all without its keys."""
    model, data = keyed.model, keyed.family.transitions(keyed.p.source.name)
    pred = model.core.predictor
    assert pred.keyed and pred.map_key.shape == pred.map_z.shape
    obs = torch.as_tensor(data.obs)
    with torch.no_grad():
        keys = model.localiser_keys(to_float(obs))
    kept = map_indices(len(obs), pred.map_z.shape[0])
    assert torch.allclose(pred.map_key, keys[kept], atol=1e-5)
    # one frame of the map and one candidate: the pose of the nearest map key, its own
    z = encode_frames(model, obs[kept])[:, None]
    none = torch.zeros((len(kept), 0), dtype=torch.int64)
    try:
        pred.candidates = 1
        poses = pred.localise(z, none, pred.map_key[:, None])
        assert torch.equal(pred.localise(torch.zeros_like(z), none, pred.map_key[:, None]), poses)
        rolled = pred.localise(z, none, pred.map_key.roll(1, dims=0)[:, None])
    finally:
        pred.candidates = model.arch.model.pose_candidates

    def keyed_like(found: torch.Tensor, wanted: torch.Tensor) -> bool:
        """Each found pose is a map entry's whose key is the wanted one (a frame seen twice
        in D_T has one key and two poses: either is the answer)."""
        entry = (found[:, None] == pred.map_pose[None]).all(dim=-1)  # (N, map)
        same = torch.cdist(wanted, pred.map_key, compute_mode="donot_use_mm_for_euclid_dist") == 0
        return bool((entry & same).any(dim=1).all())

    assert keyed_like(poses, pred.map_key)  # by the keys, whatever the latents
    assert keyed_like(rolled, pred.map_key.roll(1, dims=0))
    assert not keyed_like(poses, pred.map_key.roll(1, dims=0))
    actions = torch.as_tensor(data.actions)[:2, None]
    with pytest.raises(TemContinualError, match="keys"):
        pred.localise(z[:2].repeat(1, 2, 1), actions)


def test_one_step_scoring_of_a_keyed_core_is_each_windows_prediction(keyed) -> None:
    """The shared-window scorer and predicting each window alone agree on a keyed core, as on
    a plain one (tests/test_pose.py)."""
    import numpy as np

    from tem_continual.evaluation.metrics import trajectory_contexts

    model = keyed.model
    test = keyed.family.test(keyed.p.source.name)
    frames, actions = np.asarray(test.frames), np.asarray(test.actions)
    c = keyed.p.evaluation.context
    ctx, past, acts, _ = trajectory_contexts(frames, actions, c)
    each = model.predict(ctx, acts[:, None], context_actions=past)[:, 0]
    shared = model.one_step_windows(frames, actions, c)
    assert shared.shape == each.shape
    assert np.abs(shared.astype(int) - each.astype(int)).max() <= 1  # float rounding only


def test_a_keyed_core_adapts_by_dynamics_localising_each_frame_by_its_key(keyed) -> None:
    """adapt.method dynamics steps the frozen predictor from single target frames: a keyed core
    localises each by its key, as one keyed warm-up of that frame would, and the head trains."""
    from tem_continual.protocol import AdaptConfig
    from tem_continual.training.adapt import adapt

    model, data = keyed.model, keyed.family.transitions("target1")
    obs = to_float(torch.as_tensor(data.obs[:6]))
    acts = torch.as_tensor(data.actions[:6])
    with torch.no_grad():
        z, keys = model.encode(obs), model.localiser_keys(obs)
        pred = model.core.predictor
        pose = pred.localise(z[:, None], acts.new_zeros((6, 0)), keys[:, None])
        assert torch.equal(model.step_latent(z, acts, keys), pred.rendered(pred.moved(pose, acts)))
    with pytest.raises(TemContinualError, match="keys"):
        model.step_latent(z, acts)
    cfg = AdaptConfig(method="dynamics", transitions=6, epochs=1, batch_size=4)
    frames = keyed.family.observations("target1")[:1]
    result = adapt(model, frames, frames, cfg, progress=False, target_transitions=data)
    assert result.transitions == 6 and len(result.history.steps) > 0


def test_key_alignment_scores_the_keys_and_a_look_against_itself_is_aligned(keyed) -> None:
    model = keyed.model
    frames = keyed.looks[0, :16]
    same = key_alignment(model, frames, frames)
    assert same["latent"] == 0.0 and same["retrieval"] == 1.0 and same["latent_chance"] > 0
    other = key_alignment(model, frames, keyed.looks[1, :16])
    assert other["latent"] > 0.0
    plain = alignment(model, model, frames, frames)
    assert plain["retrieval"] == 1.0
    with pytest.raises(ValueError, match="differ in shape"):
        key_alignment(model, frames, frames[:4])


def test_a_keyed_run_stores_its_core_and_forgets_nothing(tmp_path: Path) -> None:
    store, out = tmp_path / "store", tmp_path / "out"
    result = CliRunner().invoke(
        main, ["run", str(EDGES), "--store", str(store), "--out", str(out), "--quiet"]
    )
    assert result.exit_code == 0, result.output
    report = json.loads((out / "report.json").read_text())
    assert report["forgetting"]["tem"] == {"source": 0.0, "target1": 0.0}
    assert all(report["bit_identical"]["tem"].values())
    with HeadStore(store) as s:
        model = s.load("target1")
        assert model.core.localiser is not None and model.core.predictor.keyed
        assert float(model.core.predictor.map_key.abs().sum()) > 0  # the map's keys came back
    # the error budget localises a keyed core by its keys: its last stage is the run's score
    root = HERE.parent
    cmd = [sys.executable, str(root / "benchmarks" / "pose_error_budget.py"), str(EDGES)]
    cmd += ["--store", str(store), "--env", "target1", "--hypotheses", "2", "--threads", "1"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=root)
    assert done.returncode == 0, done.stderr[-2000:]
    budget = json.loads(done.stdout.strip().splitlines()[-1])
    scored = report["transfer"]["target1"]["mean_kstep"]["tem"]
    assert abs(budget["stages"]["localised_h2"]["mse"] - scored) <= 1e-6 + 1e-4 * scored
    assert 0 <= budget["lost_where_the_wrong_path_scores_better"] <= budget["lost"] <= 2


def test_the_localiser_key_is_checked_and_off_by_default_in_the_hash() -> None:
    raw = yaml.safe_load(EDGES.read_text())
    for change, match in (
        ({"dynamics": "markov"}, "model.localiser: edges"),
        ({"look_dim": 0}, "look_dim 0"),
    ):
        bad = json.loads(json.dumps(raw))
        bad["model"].update(change)
        bad["adapt"] = {"method": "paper"}  # zero-shot asks for a look vector of its own
        with pytest.raises(ProtocolError, match=match):
            protocol_from_mapping(bad, "edges.yaml")
    single = json.loads(json.dumps(raw))
    single["training"]["phase1"]["localiser_looks"] = 1
    with pytest.raises(ProtocolError, match="localiser_looks: 1 look has no pose pairs"):
        protocol_from_mapping(single, "edges.yaml")
    one = json.loads(json.dumps(raw))
    one["sequence"][0]["family"]["looks"] = 1
    with pytest.raises(ProtocolError, match="a family of 1"):
        protocol_from_mapping(one, "edges.yaml")
    plain = load_protocol(PLAIN)
    explicit = yaml.safe_load(PLAIN.read_text())
    explicit["model"]["localiser"] = "latents"
    explicit["training"]["phase1"]["localiser_steps"] = 5  # read by an edge localiser only
    same = protocol_from_mapping(explicit, "plain.yaml")
    assert same.settings_hash("model", "training") == plain.settings_hash("model", "training")
    edged = protocol_from_mapping(raw, "edges.yaml")
    fewer = json.loads(json.dumps(raw))
    fewer["training"]["phase1"]["localiser_steps"] = 5
    assert protocol_from_mapping(fewer, "e.yaml").settings_hash("training") != edged.settings_hash(
        "training"
    )


def test_the_localiser_can_train_on_more_poses_than_the_family_pass(keyed) -> None:
    """localiser_transitions P: the first P transitions of the source's D_T in each of the
    localiser's looks (more poses than family.transitions), the family's poses first; 0 is the
    family's and stays out of the settings hash; 1 pose is refused."""
    raw = yaml.safe_load(EDGES.read_text())
    more = json.loads(json.dumps(raw))
    more["training"]["phase1"]["localiser_transitions"] = 48
    p = protocol_from_mapping(more, "more.yaml")
    wider = EnvironmentFamily(p, progress=False).localiser_frames()
    assert wider.shape == (5, 48, *keyed.wider.shape[2:])
    assert torch.equal(wider[:, :32], keyed.wider)  # the same looks, the same first poses
    source = keyed.family.transitions(keyed.p.source.name)
    assert torch.equal(wider[0], source.obs[:48])
    zero = json.loads(json.dumps(raw))
    zero["training"]["phase1"]["localiser_transitions"] = 0
    edged = protocol_from_mapping(raw, "edges.yaml")
    assert protocol_from_mapping(zero, "z.yaml").settings_hash("training") == edged.settings_hash(
        "training"
    )
    assert p.settings_hash("training") != edged.settings_hash("training")
    one = json.loads(json.dumps(raw))
    one["training"]["phase1"]["localiser_transitions"] = 1
    with pytest.raises(ProtocolError, match="localiser_transitions: 1 pose"):
        protocol_from_mapping(one, "one.yaml")


def test_the_depth_term_trains_the_key_to_read_the_geometry_and_stores_nothing(keyed) -> None:
    """localiser_depth W: a reader regresses each pose's depth map (the engine's depth buffer
    of D_T, replayed) from the keys; its term is logged, it moves the key away from the
    InfoNCE-only one, nothing of it reaches the stored core, and a missing target is an error."""
    p, model = keyed.p, keyed.model
    data = keyed.family.transitions(p.source.name)
    n = keyed.looks.shape[1]
    depth = depth_target(replay_depth(p.source, data, n))
    assert depth.shape == (n, DEPTH_SIZE**2) and float(depth.min()) >= 0 and float(depth.max()) <= 1
    assert float(depth.std()) > 0

    def copied() -> TEM:
        c = type(model)(model.arch, head=model.clone_head(), core=None)
        c.core.load_state_dict(model.core.state_dict())
        return c

    plain_cfg = dataclasses.replace(p.training.phase1, localiser_steps=12, localiser_batch=8)
    cfg = dataclasses.replace(plain_cfg, localiser_depth=5.0)
    plain, geometric = copied(), copied()
    train_localiser(plain, keyed.looks, plain_cfg, seed=1, progress=False)
    history = train_localiser(geometric, keyed.looks, cfg, seed=1, progress=False, depth=depth)
    assert "depth" in history.epochs[-1] and history.epochs[-1]["depth"] > 0
    a, b = (m.core.localiser.encoder.state_dict() for m in (plain, geometric))
    assert any(not torch.equal(a[k], b[k]) for k in a)
    assert set(geometric.core.state_dict()) == set(model.core.state_dict())  # no reader kept
    with pytest.raises(DatasetError, match="a depth target per pose"):
        train_localiser(copied(), keyed.looks, cfg, progress=False)
    with pytest.raises(DatasetError, match="a depth target per pose"):
        train_localiser(copied(), keyed.looks, cfg, progress=False, depth=depth[:-1])
    raw = yaml.safe_load(EDGES.read_text())
    zero = json.loads(json.dumps(raw))
    zero["training"]["phase1"]["localiser_depth"] = 0.0
    edged = protocol_from_mapping(raw, "edges.yaml")
    off = protocol_from_mapping(zero, "z.yaml").settings_hash("training")
    assert off == edged.settings_hash("training")
    # the trainer hands the term D_T's depth when the protocol asks for it, and only then
    on = dataclasses.replace(p, training=dataclasses.replace(p.training, phase1=cfg))
    assert torch.equal(TEMTrainer(on, progress=False)._depth(data, n), depth)
    assert TEMTrainer(p, progress=False)._depth(data, n) is None
    with pytest.raises(DatasetError, match="needs its transitions"):
        TEMTrainer(on, progress=False)._depth(data.obs, n)
