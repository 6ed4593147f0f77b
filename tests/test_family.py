"""A core over a family of random looks (issue 12): the draw, pose-paired replays, the
look-conditioned head, phase I over the family, zero-shot adaptation and a run end to end."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from tem_continual import HeadStore, load_protocol
from tem_continual.cli import main
from tem_continual.data import (
    Trajectories,
    Transitions,
    collect_transitions,
    episode_bounds,
    load_or_replay_transitions,
    replay,
    replay_depth,
    replay_transitions,
    train_seed,
)
from tem_continual.envs import check_appearance, make_env
from tem_continual.envs.looks import UNSEEN_STREAM, draw_looks, texture_slots
from tem_continual.envs.pwad import flat_names, wall_texture_names
from tem_continual.errors import DatasetError, ProtocolError, TemContinualError
from tem_continual.models.base import to_float
from tem_continual.models.tem import TEM
from tem_continual.protocol import (
    Appearance,
    EnvSpec,
    ExploreConfig,
    ModelConfig,
    Protocol,
    protocol_from_mapping,
)
from tem_continual.runner import run_key
from tem_continual.training.adapt import adapt
from tem_continual.training.family import (
    centred_alignment,
    contrastive_alignment,
    cosine_alignment,
    family_loss_fn,
    pair_means,
    pose_features,
    start_family,
    train_family_alignment,
    train_family_phase1,
)

HERE = Path(__file__).parent
TINY = HERE / "protocols" / "tiny_family.yaml"
SMALL = ModelConfig(
    latent_dim=8,
    head_channels=4,
    core_channels=[8, 16],
    predictor_hidden=16,
    predictor_factors=16,
    look_dim=6,
)


def test_a_family_is_reproducible_and_each_slot_gets_a_name_of_its_kind() -> None:
    looks = draw_looks("my_way_home", 5, seed=3, light=(100, 140))
    assert looks == draw_looks("my_way_home", 5, seed=3, light=(100, 140))
    assert looks[:3] == draw_looks("my_way_home", 3, seed=3, light=(100, 140))
    assert looks != draw_looks("my_way_home", 5, seed=4, light=(100, 140))
    unseen = draw_looks("my_way_home", 5, seed=3, light=(100, 140), stream=UNSEEN_STREAM)
    assert not set(map(repr, unseen)) & set(map(repr, looks))
    slots = texture_slots("my_way_home")
    assert slots["FLAT1_1"] == "flat" and slots["BIGBRIK1"] == "wall"
    for look in looks:
        assert 100 <= look.light <= 140
        assert set(look.textures) == set(slots)
        for slot, name in look.textures.items():
            assert name in (flat_names() if slots[slot] == "flat" else wall_texture_names())


def test_no_look_uses_the_null_wall_texture() -> None:
    """AASHITTY, TEXTURE1's first entry, is the engine's "no texture" (a wall of it renders
    black). Family seed 2 drew it for look 50; that look now takes the next name, and looks
    that never drew it are unchanged."""
    from tem_continual.envs.pwad import null_wall_texture

    null = null_wall_texture()
    assert null == "AASHITTY"
    looks = draw_looks("my_way_home", 64, seed=2)
    assert all(null not in look.textures.values() for look in looks)
    assert looks[50].textures["BIGBRIK1"] == "AASTINKY"  # drew AASHITTY; the next name taken
    spec = EnvSpec(name="x", appearance=Appearance(textures={"BIGBRIK1": "aashitty"}))
    with pytest.raises(TemContinualError, match="null texture"):
        check_appearance(spec.scenario, spec.appearance)


def test_a_drawn_look_renders_the_same_place_in_other_colours() -> None:
    spec = EnvSpec(name="source", frame_size=32)
    look = replace(spec, name="look", appearance=draw_looks("my_way_home", 2, seed=0)[1])
    frames = []
    for s in (spec, look):
        env = make_env(s, seed=5)
        try:
            obs, info = env.reset(seed=5)
            frames.append((obs, info["pose"]))
        finally:
            env.close()
    (a, pose_a), (b, pose_b) = frames
    assert pose_a == pose_b
    assert (a.astype(int) - b.astype(int)).__abs__().mean() > 5  # another look, not the same


def test_replayed_transitions_follow_the_source_poses_in_another_look() -> None:
    spec = EnvSpec(name="source", frame_size=32)
    source = collect_transitions(spec, 40, 3, ExploreConfig(episode_steps=16), progress=False)
    assert [b - a for a, b in episode_bounds(source)] == [16, 16, 8]
    look = replace(spec, name="look", appearance=draw_looks("my_way_home", 2, seed=1)[1])
    replayed = replay_transitions(look, source, 30)
    assert len(replayed) == 30
    assert torch.equal(replayed.actions, source.actions[:30])
    assert torch.allclose(replayed.poses, source.poses[:30], atol=1e-3)
    assert not torch.equal(replayed.obs, source.obs[:30])
    # a source never saved has no content hash: it is replayed, never read from another's file
    assert torch.equal(load_or_replay_transitions(look, source, 30).obs, replayed.obs)
    other = Transitions(
        obs=source.obs, actions=2 - source.actions, next_obs=source.next_obs, poses=source.poses,
        meta={k: v for k, v in source.meta.items() if k != "sha256"},
    )  # fmt: skip
    with pytest.raises(DatasetError, match="replay of episode 0"):  # other actions, other poses
        load_or_replay_transitions(look, other, 30)
    with pytest.raises(DatasetError, match="no trajectories"):
        replay(look, [], torch.zeros((0, 3), dtype=torch.int64))


def test_the_depth_of_a_pose_is_the_same_in_every_look_and_replays_with_d_t() -> None:
    """The engine's depth buffer (``make_env(..., depth=True)``) is the geometry a look-invariant
    key can learn from: two looks of one pose differ in colour, not in depth; replay_depth
    gives D_T's observations' depth, in order, and refuses a D_T whose poses it leaves."""
    spec = EnvSpec(name="source", frame_size=32)
    look = replace(spec, name="look", appearance=draw_looks("my_way_home", 2, seed=0)[1])
    seen = []
    for s in (spec, look):
        env = make_env(s, depth=True)
        try:
            obs, info = env.reset(seed=5)
            obs, _, _, _, info = env.step(0)
            seen.append((obs, info["depth"]))
        finally:
            env.close()
    (a, da), (b, db) = seen
    assert da.shape == (32, 32) and da.dtype == np.uint8 and da.max() > da.min()
    assert np.array_equal(da, db) and np.abs(a.astype(int) - b.astype(int)).mean() > 5
    plain = make_env(spec)
    try:
        assert "depth" not in plain.reset(seed=5)[1]
    finally:
        plain.close()
    source = collect_transitions(spec, 40, 3, ExploreConfig(episode_steps=16), progress=False)
    depth = replay_depth(look, source, 20)
    assert depth.shape == (20, 32, 32) and depth.dtype == torch.uint8
    env = make_env(spec, depth=True)
    try:
        _, info = env.reset(seed=int(train_seed(3, 0)))
        assert np.array_equal(info["depth"], depth[0].numpy())
    finally:
        env.close()
    moved = replace(source, poses=source.poses + 100.0)
    with pytest.raises(DatasetError, match="depth replay of episode 0"):
        replay_depth(spec, moved, 5)


@pytest.mark.parametrize(
    ("film", "head_input"), [("head", "raw"), ("decoder", "raw"), ("head", "standardised")]
)
def test_a_look_head_is_a_plain_head_equal_to_the_conditioned_one(
    film: str, head_input: str
) -> None:
    torch.manual_seed(0)
    model = TEM.build(replace(SMALL, look_film=film, head_input=head_input), 3, 32)
    looks = model.core.looks
    assert looks is not None
    torch.nn.init.normal_(looks.film.weight, std=0.5)
    torch.nn.init.normal_(looks.film.bias, std=0.5)
    o = torch.rand(4, 3, 32, 32)
    s = looks.look(o[:1])
    head = model.look_head(o[:1])
    conditioned = looks.decode(looks.encode(o, s.expand(4, -1)), s.expand(4, -1))
    plain = head.decoder(head.encoder(o))
    assert torch.allclose(conditioned, plain, atol=1e-5)
    assert sorted(head.state_dict()) == sorted(model.head.state_dict())
    # decoder: every look's encoder is the template's; head: the look changes it
    other = model.look_head(torch.rand(1, 3, 32, 32))
    same_f = all(
        torch.equal(v, other.encoder.state_dict()[k]) for k, v in head.encoder.state_dict().items()
    )
    assert same_f == (film == "decoder")
    assert not torch.equal(head.decoder.net[0].weight, other.decoder.net[0].weight)


def test_the_family_pass_starts_from_the_source_head() -> None:
    torch.manual_seed(0)
    model = TEM.build(SMALL, 3, 32)
    start_family(model)
    head = model.look_head(torch.rand(1, 3, 32, 32))
    for name, value in model.head.state_dict().items():
        assert torch.equal(head.state_dict()[name], value), name


def test_family_phase_one_trains_and_zero_shot_makes_a_head_without_training() -> None:
    torch.manual_seed(0)
    model = TEM.build(SMALL, 3, 32)
    p = load_protocol(TINY)
    frames = torch.randint(0, 256, (3, 24, 32, 32, 3), dtype=torch.uint8)
    history = train_family_phase1(model, frames, p.training.phase1, seed=0, progress=False)
    assert {"recon_mse", "translate_mse", "align", "kl"} <= set(history.epochs[-1])
    model.eval()
    result = adapt(model, frames[0], frames[1, :1], p.adapt)
    assert result.method == "zero-shot" and result.history.samples == 0
    expected = model.look_head(to_float(frames[1, :1]))
    for name, value in expected.state_dict().items():
        assert torch.equal(result.head.state_dict()[name], value)


def _fitted_family_core() -> tuple[TEM, Protocol, torch.Tensor]:
    """A small family core after one family pass over random frames of three looks."""
    torch.manual_seed(0)
    model = TEM.build(SMALL, 3, 32)
    p = load_protocol(TINY)
    frames = torch.randint(0, 256, (3, 24, 32, 32, 3), dtype=torch.uint8)
    train_family_phase1(model, frames, p.training.phase1, seed=0, progress=False)
    return model.eval(), p, frames


def test_look_fit_fits_only_the_look_vector_and_reconstructs_its_image_better() -> None:
    """look-fit starts from the zero-shot head's look vector and moves only it: the core and
    the conditioner are untouched, the head is still one the FiLM maps make (head_for of some
    s), and the one target image comes back closer than through the zero-shot head."""
    model, p, frames = _fitted_family_core()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    cfg = replace(p.adapt, method="look-fit", look_steps=60, lr=0.05)
    fit = adapt(model, frames[0], frames[1, :1], cfg, seed=0)
    again = adapt(model, frames[0], frames[1, :1], cfg, seed=0)
    assert fit.method == "look-fit" and fit.history.samples == 60
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in before.items())
    for name, value in fit.head.state_dict().items():  # deterministic for a seed
        assert torch.equal(again.head.state_dict()[name], value)
    y = to_float(frames[1, :1])
    zero = model.look_head(y)

    def recon(head: torch.nn.Module) -> float:
        with torch.no_grad():
            return float((model.decode(model.encode(y, head), head) - y).pow(2).mean())

    assert recon(fit.head) < recon(zero)
    # a head the FiLM maps make: the template's weights scaled per output channel
    w_fit = fit.head.decoder.net[0].weight
    w_tmp = model.core.looks.template_decoder.net[0].weight
    ratio = (w_fit / w_tmp)[w_tmp.abs() > 1e-6]
    assert ratio.numel() > 0 and torch.isfinite(ratio).all()


def test_decoder_fit_moves_only_the_decoders_shifts_and_keeps_every_latent() -> None:
    """decoder-fit: from the zero-shot head, only the biases of the decoder's two convolutions
    train; the encoder (so every frame's latent), every weight and the core stay, the one
    target image comes back closer than through the zero-shot head, and a seed repeats it."""
    model, p, frames = _fitted_family_core()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    cfg = replace(p.adapt, method="decoder-fit", look_steps=40, lr=0.05)
    fit = adapt(model, frames[0], frames[1, :1], cfg, seed=0)
    again = adapt(model, frames[0], frames[1, :1], cfg, seed=0)
    assert fit.method == "decoder-fit" and fit.history.samples == 40
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in before.items())
    y = to_float(frames[1, :1])
    zero = model.look_head(y)
    moved = {
        n for n, v in fit.head.state_dict().items() if not torch.equal(v, zero.state_dict()[n])
    }
    assert moved == {"decoder.net.0.bias", "decoder.net.2.bias"}
    for name, value in fit.head.state_dict().items():
        assert torch.equal(again.head.state_dict()[name], value)

    def recon(head: torch.nn.Module) -> float:
        with torch.no_grad():
            return float((model.decode(model.encode(y, head), head) - y).pow(2).mean())

    assert recon(fit.head) < recon(zero)
    raw = json.loads(json.dumps(_tiny_mapping()))
    raw["model"]["look_dim"] = 0
    raw["adapt"]["method"] = "decoder-fit"
    with pytest.raises(ProtocolError, match="decoder-fit needs a look-conditioned core"):
        protocol_from_mapping(raw, "tiny_family.yaml")


def test_pose_features_standardise_the_position_and_wrap_the_angle() -> None:
    poses = torch.tensor([[0.0, 10.0, 0.0], [2.0, 30.0, 90.0], [4.0, 50.0, 360.0]])
    f = pose_features(poses)
    assert f.shape == (3, 4) and f.dtype == torch.float32
    assert torch.allclose(f[:, :2].mean(0), torch.zeros(2), atol=1e-6)
    assert torch.allclose(f[:, :2].std(0), torch.ones(2), atol=1e-6)
    assert torch.allclose(f[0, 2:], f[2, 2:], atol=1e-6)  # 0 and 360 degrees: one angle
    assert torch.allclose(f[1, 2:], torch.tensor([0.0, 1.0]), atol=1e-6)


def test_the_pose_term_trains_a_readout_and_needs_the_poses() -> None:
    p = load_protocol(TINY)
    cfg = replace(p.training.phase1, pose_weight=10.0, epochs=3)
    frames = torch.randint(0, 256, (3, 24, 32, 32, 3), dtype=torch.uint8)
    with pytest.raises(DatasetError, match=r"needs the frames' poses \(24, 3\)"):
        train_family_phase1(TEM.build(SMALL, 3, 32), frames, cfg, progress=False)
    poses = torch.rand(24, 3, dtype=torch.float64) * torch.tensor([100.0, 100.0, 360.0])
    torch.manual_seed(0)
    history = train_family_phase1(
        TEM.build(SMALL, 3, 32), frames, cfg, seed=0, progress=False, poses=poses
    )
    first, last = history.epochs[0]["pose"], history.epochs[-1]["pose"]
    assert last < first  # the readout learns (it starts at zero: error = |pi(p)|^2)
    # off (the default) the term is absent and the settings hash is what it was before it
    off = train_family_phase1(TEM.build(SMALL, 3, 32), frames, p.training.phase1, progress=False)
    assert "pose" not in off.epochs[-1]
    on = p.with_changes(training=replace(p.training, phase1=cfg))
    assert p.settings_hash("training") != on.settings_hash("training")
    zero = p.with_changes(training=replace(p.training, phase1=replace(cfg, pose_weight=0.0)))
    assert zero.settings_hash("training") == replace(
        p, training=replace(p.training, phase1=replace(p.training.phase1, epochs=3))
    ).settings_hash("training")


@pytest.mark.parametrize("partner", ["any", "source"])
def test_the_family_partner_is_another_look_or_always_the_source(partner: str) -> None:
    """The second frame of a pair (the partner's encoder input) is another look's frame of
    the same pose; with family_partner source it is the source's (look 0) for every sample."""
    p = load_protocol(TINY)
    cfg = replace(p.training.phase1, family_partner=partner)
    frames = torch.randint(0, 256, (4, 6, 32, 32, 3), dtype=torch.uint8)
    model = TEM.build(SMALL, 3, 32)
    seen: list[torch.Tensor] = []
    first_conv = model.core.looks.template_encoder.net[0]
    hook = first_conv.register_forward_pre_hook(lambda _, args: seen.append(args[0].detach()))
    idx = torch.arange(6, 24)  # every pose of looks 1, 2 and 3
    torch.manual_seed(0)
    loss, terms = family_loss_fn(model, frames, cfg)(idx)
    hook.remove()
    assert torch.isfinite(loss) and "align" in terms and "translate_mse" in terms
    x, x2 = seen  # f's first convolution: the sample's frames, then its partner's
    assert torch.equal(x, to_float(frames.flatten(0, 1)[idx]))
    for i, pose in enumerate((idx % 6).tolist()):
        look = int(idx[i]) // 6
        matches = [m for m in range(4) if torch.equal(x2[i], to_float(frames[m, pose][None])[0])]
        if partner == "source":
            assert matches == [0]
        else:
            assert len(matches) == 1 and matches[0] != look
    on = p.with_changes(training=replace(p.training, phase1=cfg))
    assert (on.settings_hash("training") == p.settings_hash("training")) == (partner == "any")


def test_cosine_alignment_is_scale_free_and_prefers_the_pose_pairs() -> None:
    """align: cosine (InfoNCE on cosine similarities): shrinking every latent leaves it where
    it was, which the squared-distance InfoNCE does not (the KL's pull to 0 flattens it), and
    pairs of one pose score lower than the same latents paired with other poses."""
    torch.manual_seed(0)
    mean = torch.randn(16, 8)
    mean2 = mean + 0.1 * torch.randn(16, 8)
    shuffled = mean2[torch.randperm(16)]
    for scale in (1.0, 0.01):
        assert cosine_alignment(scale * mean, scale * mean2) < cosine_alignment(mean, shuffled)
    assert torch.allclose(
        cosine_alignment(0.01 * mean, 0.01 * mean2), cosine_alignment(mean, mean2)
    )
    flat = contrastive_alignment(0.01 * mean, 0.01 * mean2)
    assert abs(float(flat) - float(torch.log(torch.tensor(16.0)))) < 1e-3  # near uniform
    p = load_protocol(TINY)
    cfg = replace(p.training.phase1, align="cosine")
    frames = torch.randint(0, 256, (3, 6, 32, 32, 3), dtype=torch.uint8)
    loss, terms = family_loss_fn(TEM.build(SMALL, 3, 32), frames, cfg)(torch.arange(18))
    assert torch.isfinite(loss) and "align" in terms
    on = p.with_changes(training=replace(p.training, phase1=cfg))
    assert on.settings_hash("training") != p.settings_hash("training")


def test_centred_alignment_ignores_a_part_every_frame_shares() -> None:
    """align: centred: a common offset of every latent, which puts every pair at nearly the
    same cosine (the plain cosine term then sits near a uniform guess), leaves it unchanged;
    it still prefers the pose pairs, and the family pass and the alignment stage accept it."""
    torch.manual_seed(0)
    mean = torch.randn(16, 8)
    mean2 = mean + 0.1 * torch.randn(16, 8)
    offset = 30.0 * torch.randn(1, 8)
    assert torch.allclose(
        centred_alignment(mean + offset, mean2 + offset), centred_alignment(mean, mean2), atol=1e-5
    )
    uniform = float(torch.log(torch.tensor(16.0)))
    assert float(cosine_alignment(mean + offset, mean2 + offset)) > uniform - 0.1  # lost in it
    assert centred_alignment(mean, mean2) < centred_alignment(mean, mean2[torch.randperm(16)])
    p = load_protocol(TINY)
    cfg = replace(p.training.phase1, align="centred", align_epochs=1)
    frames = torch.randint(0, 256, (3, 6, 32, 32, 3), dtype=torch.uint8)
    loss, terms = family_loss_fn(TEM.build(SMALL, 3, 32), frames, cfg)(torch.arange(18))
    assert torch.isfinite(loss) and "align" in terms
    history = train_family_alignment(TEM.build(SMALL, 3, 32), frames, cfg, progress=False)
    assert "align" in history.epochs[-1]
    cosine = p.with_changes(training=replace(p.training, phase1=replace(cfg, align="cosine")))
    centred = p.with_changes(training=replace(p.training, phase1=cfg))
    assert centred.settings_hash("training") != cosine.settings_hash("training")


def test_the_alignment_stage_trains_the_encoder_on_the_term_alone_and_is_another_core() -> None:
    """training.phase1.align_epochs: passes of the alignment term alone before the family pass.
    It moves the look conditioner and f_S, never g_S; off (0) it decides no hash, whatever
    align_lr says; with align mse (a pull that collapses alone) the protocol is refused."""
    p = load_protocol(TINY)
    cfg = replace(p.training.phase1, align="cosine", align_epochs=2)
    torch.manual_seed(0)
    model = TEM.build(SMALL, 3, 32)
    encoder = [t.clone() for t in model.core.encoder.parameters()]
    decoder = [t.clone() for t in model.core.decoder.parameters()]
    frames = torch.randint(0, 256, (3, 8, 32, 32, 3), dtype=torch.uint8)
    history = train_family_alignment(model, frames, cfg, progress=False)
    assert len(history.epochs) == 2 and "align" in history.epochs[-1]
    now_encoder, now_decoder = (
        list(model.core.encoder.parameters()),
        model.core.decoder.parameters(),
    )
    assert any(not torch.equal(a, b) for a, b in zip(encoder, now_encoder, strict=True))
    assert all(torch.equal(a, b) for a, b in zip(decoder, list(now_decoder), strict=True))
    with pytest.raises(TemContinualError, match="contrastive or cosine"):
        train_family_alignment(model, frames, replace(cfg, align="mse"), progress=False)
    on = p.with_changes(training=replace(p.training, phase1=cfg))
    assert on.settings_hash("training") != p.settings_hash("training")
    off = replace(p.training.phase1, align_epochs=0, align_lr=0.01)
    assert p.with_changes(training=replace(p.training, phase1=off)).settings_hash(
        "training"
    ) == p.settings_hash("training")
    with pytest.raises(ProtocolError, match="align_epochs: an alignment stage needs"):
        p.with_changes(training=replace(p.training, phase1=replace(cfg, align="mse")))


def test_a_kept_alignment_stage_leaves_the_encoding_bit_identical_through_the_family_pass() -> None:
    """training.phase1.align_freeze: the family pass after the stage trains g_S, the template's
    decoder and the FiLM map only, so every pose's latent in every look is what the stage left
    (the encoder's FiLM rows included); off it decides no hash, and without a stage it is
    refused."""
    p = load_protocol(TINY)
    cfg = replace(p.training.phase1, align="cosine", align_epochs=1, align_freeze=True)
    torch.manual_seed(0)
    model = TEM.build(SMALL, 3, 32)
    frames = torch.randint(0, 256, (3, 8, 32, 32, 3), dtype=torch.uint8)
    train_family_alignment(model, frames, cfg, progress=False)
    conditioner = model.core.looks
    assert conditioner is not None
    probe = to_float(frames[1, :4])

    def latent() -> torch.Tensor:
        with torch.no_grad():
            s = conditioner.look(probe[:1]).expand(4, -1)
            return model.core.encoder(conditioner.encode(probe, s))[0]

    before, decoder = latent(), [t.clone() for t in model.core.decoder.parameters()]
    history = train_family_phase1(model, frames, replace(cfg, epochs=1), progress=False)
    assert "align" not in history.epochs[-1] and torch.equal(latent(), before)
    assert any(
        not torch.equal(a, b) for a, b in zip(decoder, model.core.decoder.parameters(), strict=True)
    )
    on = p.with_changes(training=replace(p.training, phase1=cfg))
    stage = replace(cfg, align_freeze=False)
    staged = p.with_changes(training=replace(p.training, phase1=stage))
    assert on.settings_hash("training") != staged.settings_hash("training")
    with pytest.raises(ProtocolError, match="align_freeze: there is no alignment stage"):
        p.with_changes(training=replace(p.training, phase1=replace(cfg, align_epochs=0)))


def test_look_film_decoder_is_another_core() -> None:
    """The default (head) decides no hash (tests/test_runner.py pins the run key); decoder
    is another core, and it folds fewer FiLM maps."""
    p = load_protocol(TINY)
    decoder = p.with_changes(model=replace(p.model, look_film="decoder"))
    assert decoder.settings_hash("model") != p.settings_hash("model")
    head, dec = TEM.build(p.model, 3, 32).core.looks, TEM.build(decoder.model, 3, 32).core.looks
    assert head is not None and dec is not None
    assert dec.film.out_features < head.film.out_features


def test_a_standardised_head_input_sees_one_frame_in_any_tint_and_light_alike() -> None:
    """head_input: standardised takes a per-channel shift and scale of the frame out before
    f_X (what a look's tint and light do), so such a frame gives the same features; raw does
    not. It is another core with the same parameter shapes (that the default decides no hash is
    what tests/test_runner.py's pinned run key checks)."""
    torch.manual_seed(0)
    o = torch.rand(2, 3, 32, 32) * 0.5 + 0.2
    tinted = o * torch.tensor([0.6, 0.9, 1.3])[None, :, None, None] + 0.1
    raw = TEM.build(SMALL, 3, 32)
    std = TEM.build(replace(SMALL, head_input="standardised"), 3, 32)
    std.load_state_dict(raw.state_dict())
    assert not torch.allclose(raw.head.encoder(o), raw.head.encoder(tinted), atol=1e-3)
    # equal up to the floor added to each channel's spread
    assert torch.allclose(std.head.encoder(o), std.head.encoder(tinted), atol=0.05)
    flat = torch.full((1, 3, 32, 32), 0.4)
    assert torch.isfinite(std.head.encoder(flat)).all()
    p = load_protocol(TINY)
    standardised = p.with_changes(model=replace(p.model, head_input="standardised"))
    assert standardised.settings_hash("model") != p.settings_hash("model")


def test_zero_shot_needs_a_look_conditioned_core() -> None:
    plain = TEM.build(replace(SMALL, look_dim=0), 3, 32)
    with pytest.raises(TemContinualError, match="look_dim"):
        plain.look_head(torch.rand(1, 3, 32, 32))
    raw = json.loads(json.dumps(_tiny_mapping()))
    raw["model"]["look_dim"] = 0
    with pytest.raises(ProtocolError, match="zero-shot needs a look-conditioned core"):
        protocol_from_mapping(raw, "tiny_family.yaml")


def _tiny_mapping() -> dict:
    import yaml

    return yaml.safe_load(TINY.read_text())


def test_only_the_source_has_a_family() -> None:
    raw = _tiny_mapping()
    raw["sequence"][1]["family"] = {"looks": 2}
    with pytest.raises(ProtocolError, match=r"sequence\[1\]\.family: only the source"):
        protocol_from_mapping(raw, "tiny_family.yaml")


@settings(max_examples=60, deadline=None)
@given(
    family=st.one_of(
        st.none(),
        st.integers(-3, 3),
        st.dictionaries(
            st.sampled_from(["looks", "seed", "light", "transitions", "colour"]),
            st.one_of(
                st.integers(-5, 300),
                st.lists(st.integers(-5, 300), max_size=3),
                st.text(max_size=4),
                st.none(),
            ),
            max_size=4,
        ),
    )
)
def test_any_family_section_loads_or_fails_with_a_message(family) -> None:
    raw = _tiny_mapping()
    raw["sequence"][0]["family"] = family
    try:
        p = protocol_from_mapping(raw, "tiny_family.yaml")
    except ProtocolError as exc:
        assert "tiny_family.yaml" in str(exc) and "family" in str(exc)
        return
    if family is not None:
        assert p.family is not None and p.family.light[0] <= p.family.light[1]


@pytest.mark.slow
def test_a_family_run_stores_the_family_heads_and_scores_unseen_looks(tmp_path: Path) -> None:
    store, out = tmp_path / "store", tmp_path / "out"
    result = CliRunner().invoke(
        main, ["run", str(TINY), "--store", str(store), "--out", str(out), "--quiet"]
    )
    assert result.exit_code == 0, result.output
    report = json.loads((out / "report.json").read_text())
    assert report["forgetting"]["tem"] == {"source": 0.0, "target1": 0.0}
    assert all(report["bit_identical"]["tem"].values())
    assert report["adaptation"]["method"] == "zero-shot"
    assert sorted(report["unseen"]) == ["unseen00", "unseen01"]
    for name, look in report["unseen"].items():
        assert len(look["kstep"]["tem"]) == 3 and look["method"] == "zero-shot"
        assert look["tem_to_copy_last"] > 0
        assert len(look["kstep"]["oh_full"]) == 3  # evaluation.unseen_oh_full
        mean = look["mean_kstep"]
        assert look["tem_to_oh_full"] == pytest.approx(mean["tem"] / mean["oh_full"])
        assert (out / "baseline" / f"oh_full-{name}.safetensors").exists()
    md = (out / "report.md").read_text()
    assert "Looks nobody trained on" in md and "TEM / Oh from scratch" in md
    # scores kept from before unseen_oh_full was asked for are completed, not trusted
    kept = json.loads((out / "unseen.json").read_text())
    for look in kept.values():
        look["tem_to_oh_full"] = None
        del look["kstep"]["oh_full"], look["mean_kstep"]["oh_full"]
        look["tem_to_copy_last"] = 123.0  # a kept score is kept, not measured again
    (out / "unseen.json").write_text(json.dumps(kept))
    trained = {p: p.stat().st_mtime_ns for p in (out / "baseline").glob("oh_full-unseen*")}
    with HeadStore(store) as s:
        names = {e.name for e in s.list()}
        assert {"source", "target1", "source.look01", "source.look02"} <= names
        family_head = s.load("source.look01")
        assert family_head.core.looks is not None
        (core,) = s.list_cores()
        assert core.tags["family"]["looks"] == 3 and core.tags["family"]["seed"] == 0
        assert sorted(core.tags["family"]["drawn_looks"]) == ["source.look01", "source.look02"]
    again = CliRunner().invoke(
        main, ["run", str(TINY), "--store", str(store), "--out", str(out), "--quiet"]
    )
    assert again.exit_code == 0, again.output
    completed = json.loads((out / "report.json").read_text())["unseen"]
    assert {k: v["tem_to_copy_last"] for k, v in completed.items()} == dict.fromkeys(kept, 123.0)
    for k, look in completed.items():
        look["tem_to_copy_last"] = report["unseen"][k]["tem_to_copy_last"]
    assert completed == report["unseen"]  # the from-scratch references are filled in again
    assert {p: p.stat().st_mtime_ns for p in trained} == trained  # the Oh models were kept
    p = load_protocol(TINY)
    off = p.with_changes(evaluation=replace(p.evaluation, unseen_oh_full=False))
    assert run_key(off) == run_key(p)  # it decides no head, so it leaves the run key alone
    with HeadStore(store) as s:  # as if killed after the source, before its family's heads
        s.rm("source.look02")
    fresh = tmp_path / "out2"
    resumed = CliRunner().invoke(
        main, ["run", str(TINY), "--store", str(store), "--out", str(fresh), "--quiet"]
    )
    assert resumed.exit_code == 0, resumed.output
    with HeadStore(store) as s:  # the source is reused; only the missing look is stored again
        assert s.versions("source") == [1] and s.versions("source.look01") == [1]
        assert s.versions("source.look02") == [2]
    (out / "unseen.json").write_text("{not json")
    broken = CliRunner().invoke(
        main, ["run", str(TINY), "--store", str(store), "--out", str(out), "--quiet"]
    )
    assert broken.exit_code != 0
    assert "unseen.json: unreadable scores of the unseen looks" in broken.output
    assert "remove it to redo" in broken.output


#: benchmarks/family.py's cell options of the tiny run below (decoder_probe.py takes them too)
TINY_CELL = ["--seeds", "0", "--unseen", "1", "--per-look", "16", "--images", "32", "--seen", "1"]


@pytest.fixture(scope="module")
def scaling_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[str], Path, Any]:
    """benchmarks/family.py on tiny_family.yaml, M = 1 and 2: (its command, --out, the run)."""
    import subprocess
    import sys

    out = tmp_path_factory.mktemp("scaling")
    cmd = [
        sys.executable, str(HERE.parent / "benchmarks" / "family.py"), str(TINY),
        "--looks", "1,2", *TINY_CELL, "--localise", "--strips", "1", "--oh-full",
        "--out", str(out),
    ]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=HERE.parent)
    return cmd, out, done


@pytest.mark.slow
def test_the_scaling_benchmark_ends_with_its_figures(scaling_run) -> None:
    import subprocess

    root = HERE.parent
    cmd, tmp_path, done = scaling_run
    assert done.returncode == 0, done.stderr[-2000:]
    figures = json.loads(done.stdout.strip().splitlines()[-1])
    assert figures["benchmark"] == "family" and figures["looks"] == [1, 2]
    for m in ("1", "2"):
        row = figures["figures"][m]
        assert {"unseen_to_copy_last", "targets_to_copy_last", "source", "unseen_z_std"} <= set(row)
    # M = 2 has one drawn look to score as seen; M = 1 has none
    assert "seen_alignment" in figures["figures"]["2"]
    assert "seen_alignment" not in figures["figures"]["1"]
    rows = json.loads((tmp_path / "rows.json").read_text())
    for cell in ("M1-s0", "M2-s0"):
        for env in (
            rows[cell]["source_localisation"],
            *(e["localisation"] for e in rows[cell]["envs"].values()),
        ):
            assert set(env) == {
                f"{w}_{q}" for w in ("latent", "pixels", "chance") for q in ("position", "angle")
            }
            assert 0.0 <= env["latent_angle"] <= 180.0 and env["pixels_position"] >= 0.0
    # each new look's oh_full is trained on its own position's D_T (target1 is the runner's
    # step 1; unseen00 follows the sequence and the targets: 2 + 1), never another look's
    from tem_continual.seeds import seed_for

    position = {"target1": 1, "unseen00": 3}
    for cell in ("M1-s0", "M2-s0"):
        for name, env in rows[cell]["envs"].items():
            if env["seen"]:
                assert "oh_full" not in env
                continue
            assert env["oh_full_explore_seed"] == seed_for("explore", 0, env=position[name])
            kept = tmp_path / "oh" / f"full-{name}-s0-env{position[name]}-t64.safetensors"
            assert kept.exists()
    assert (tmp_path / "scaling.png").stat().st_size > 0
    assert (tmp_path / "curves.png").stat().st_size > 0
    curves = json.loads((tmp_path / "curves.json").read_text())
    for m in ("1", "2"):  # tiny_family.yaml's K on new looks is 3
        assert {"tem", "copy_last", "oh_unadapted", "oh_full", "mean_image"} == set(curves[m])
        assert len(curves[m]["tem"]["mean"]) == len(curves[m]["oh_full"]["mean"]) == 3
    strips = {p.name for p in (tmp_path / "strips").iterdir()}
    assert {"M2-s0-unseen00.png", "M1-s0-target1.png"} <= strips  # not the seen look's
    assert not any("look" in name for name in strips)
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=root)
    assert json.loads(again.stdout.strip().splitlines()[-1])["figures"] == figures["figures"]


@pytest.mark.slow
def test_oh_full_from_another_run_is_taken_only_for_the_looks_it_scored_alike(
    scaling_run, tmp_path: Path
) -> None:
    """family.py --oh-full-from: a run on the same cores without --oh-full takes each new look's
    oh_full from the --oh-full run (same figures, the run named), and refuses a reference that
    scored a look on other trajectories."""
    import subprocess

    cmd, first, done = scaling_run
    assert done.returncode == 0, done.stderr[-2000:]
    base = [c for c in cmd[: cmd.index("--out")] if c != "--oh-full"]
    out = tmp_path / "again"
    again = [*base, "--cores", str(first), "--oh-full-from", str(first), "--out", str(out)]
    got = subprocess.run(again, capture_output=True, text=True, timeout=600, cwd=HERE.parent)
    assert got.returncode == 0, got.stderr[-2000:]
    theirs, ours = (json.loads((d / "rows.json").read_text()) for d in (first, out))
    for cell in ("M1-s0", "M2-s0"):
        for name, env in ours[cell]["envs"].items():
            if env["seen"]:
                assert "oh_full" not in env
                continue
            assert env["oh_full"] == theirs[cell]["envs"][name]["oh_full"]
            assert env["kstep"]["oh_full"] == theirs[cell]["envs"][name]["kstep"]["oh_full"]
            assert env["oh_full_from"] == str(first)
    figures = json.loads(got.stdout.strip().splitlines()[-1])["figures"]
    assert "unseen_to_oh_full" in figures["2"] and "targets_one_step_to_oh_full" in figures["1"]
    bad = tmp_path / "bad"
    bad.mkdir()
    theirs["M2-s0"]["envs"]["unseen00"]["copy_last"] *= 1.5  # scored on other trajectories
    (bad / "rows.json").write_text(json.dumps(theirs))
    fresh = tmp_path / "fresh"
    refused = subprocess.run(
        [*base, "--cores", str(first), "--oh-full-from", str(bad), "--out", str(fresh)],
        capture_output=True, text=True, timeout=600, cwd=HERE.parent,
    )  # fmt: skip
    assert refused.returncode != 0
    assert "M2-s0 unseen00 was scored otherwise there (copy_last" in refused.stderr


@pytest.mark.slow
def test_compare_rows_puts_runs_side_by_side_only_on_the_same_yardsticks(
    scaling_run, tmp_path: Path
) -> None:
    """benchmarks/compare_rows.py on the scaling run's rows: a run against itself gives equal
    figures and a picture; a run whose look was scored against another copy-last, a cell it
    lacks or a spec without a label stop with a message naming it."""
    _, first, done = scaling_run
    assert done.returncode == 0, done.stderr[-2000:]
    bench = _bench("compare_rows")
    png = tmp_path / "curves.png"
    line = bench.main(
        [f"a={first}", f"b={first / 'rows.json'}", "--cell", "M2-s0", "--plot", str(png),
         "--over", "M1-s0,M2-s0"]
    )  # fmt: skip
    assert line["runs"]["a"] == line["runs"]["b"] and png.stat().st_size > 0
    pooled = line["over"]["a"]
    assert pooled == line["over"]["b"] and pooled["looks"] == 4  # two new looks in each cell
    assert pooled["to_copy_last"]["n"] == 2 and pooled["to_copy_last"]["std"] >= 0.0
    assert set(line["per_look"]) == {"target1", "unseen00"}  # the new looks, not the seen one
    assert line["runs"]["a"]["looks"] == 2 and 0 <= line["runs"]["a"]["within_oh_full"] <= 2
    rows = json.loads((first / "rows.json").read_text())
    rows["M2-s0"]["envs"]["unseen00"]["copy_last"] *= 2.0
    other = tmp_path / "other.json"
    other.write_text(json.dumps(rows))
    for argv, message in (
        ([f"a={first}", f"b={other}", "--cell", "M2-s0"], "b: unseen00's copy_last"),
        ([f"a={first}", "--cell", "M9-s0"], "a: "),
        ([str(first)], "give a run as LABEL=DIR"),
        ([f"a={tmp_path / 'none'}"], "a: no rows.json"),
    ):
        with pytest.raises(SystemExit, match=message):
            bench.main(argv)


@settings(max_examples=60, deadline=None)
@given(spec=st.text(max_size=40), cell=st.text(max_size=12))
def test_compare_rows_reads_any_run_spec_or_says_what_is_wrong(spec: str, cell: str) -> None:
    """Whatever LABEL=DIR and cell a user types: a run's cell, or SystemExit with a message."""
    bench = _bench("compare_rows")
    try:
        label, row = bench.read_cell(spec, cell)
    except SystemExit as exc:
        assert isinstance(exc.code, str) and exc.code
    else:
        assert label and isinstance(row, dict)


def test_a_palette_fitted_to_one_frame_paints_it_and_falls_back_to_its_mean_colour() -> None:
    """benchmarks/decoder_probe.py's closed-form palette: with one-hot class maps and a small
    ridge it recovers the colours that painted the frame exactly; a class the frame does not
    show gets the frame's mean colour, whatever the ridge."""
    bench = _bench("decoder_probe")
    g = torch.Generator().manual_seed(0)
    labels = torch.randint(0, 3, (2, 8, 8), generator=g)  # classes 0-2 of K = 4: 3 never shown
    classes = torch.nn.functional.one_hot(labels, 4).permute(0, 3, 1, 2).double()
    palette = torch.rand(2, 4, 3, generator=g, dtype=torch.float64)
    frames = bench.paint(classes, palette)
    fitted = bench.fit_palette(classes.flatten(2), frames.flatten(2), 1e-9)
    assert torch.allclose(fitted[:, :3], palette[:, :3], atol=1e-6)
    mean = frames.flatten(2).mean(dim=2)
    for ridge in (1e-9, 10.0):
        got = bench.fit_palette(classes.flatten(2), frames.flatten(2), ridge)
        assert torch.allclose(got[:, 3], mean, atol=1e-9)
    assert torch.allclose(bench.paint(classes, fitted), frames, atol=1e-6)


@pytest.mark.slow
def test_the_decoder_probe_retrains_a_stored_cores_decoder_and_ends_with_its_figures(
    scaling_run,
) -> None:
    """benchmarks/decoder_probe.py on the tiny scaling run's M = 2 core: both decoders train
    and score every look before and after, phase II included; settings that did not make the
    cores, or no --cores, are refused."""
    import subprocess
    import sys

    _, out, done = scaling_run
    assert done.returncode == 0, done.stderr[-2000:]
    cmd = [
        sys.executable, str(HERE.parent / "benchmarks" / "decoder_probe.py"), str(TINY),
        "--looks", "2", *TINY_CELL,
    ]  # fmt: skip
    runs = {
        "palette": [
            "--steps",
            "3",
            "--classes",
            "4",
            "--every",
            "2",
            "--phase2",
            "1",
            "--strips",
            "1",
            "--out",
            str(out / "probe"),
        ],
        "film": ["--epochs", "1"],
        "none": ["--phase2", "1", "--core", str(out / "cores" / "M2-s0.safetensors")],
    }
    for decoder, extra in runs.items():
        got = subprocess.run(
            [*cmd, "--cores", str(out), "--decoder", decoder, *extra],
            capture_output=True, text=True, timeout=600, cwd=HERE.parent,
        )  # fmt: skip
        assert got.returncode == 0, got.stderr[-2000:]
        line = json.loads(got.stdout.strip().splitlines()[-1])
        assert line["benchmark"] == "decoder_probe" and line["decoder"] == decoder
        (cell,) = line["cells"]
        for when in ("before", "after"):
            assert cell[when]["new"]["looks"] == 2 and cell[when]["seen"]["looks"] == 1
            assert 0.0 <= cell[when]["new"]["retrieval"] <= 1.0
            assert cell[when]["seen"]["alignment"] >= 0.0
        assert cell["core"].endswith("M2-s0.safetensors")
        assert set(line["rows"]["M2-s0"]) == {"target1", "unseen00"} | {
            n for n, r in line["rows"]["M2-s0"].items() if r["seen"]
        }
    strips = {p.name for p in (out / "probe" / "strips-M2-s0").iterdir()}
    assert strips == {"target1.png", "unseen00.png"}  # the new looks, not the seen one
    other = subprocess.run(
        [*cmd, "--cores", str(out), "--decoder", "film", "--images", "64"],
        capture_output=True, text=True, timeout=600, cwd=HERE.parent,
    )  # fmt: skip
    assert other.returncode != 0 and "images 32 (now 64)" in other.stderr
    bare = subprocess.run([*cmd, "--decoder", "film"], capture_output=True, text=True, timeout=60)
    assert bare.returncode != 0 and "--cores" in bare.stderr
    two = [*cmd, "--cores", str(out), "--decoder", "none", "--core", "x", "--seeds", "0,1"]
    got = subprocess.run(two, capture_output=True, text=True, timeout=60)
    assert got.returncode != 0 and "--core is one core" in got.stderr
    unused = [*cmd, "--cores", str(out), "--decoder", "film", "--method", "colour"]
    got = subprocess.run(unused, capture_output=True, text=True, timeout=60)
    assert got.returncode != 0 and "--method: family.py's, not used here" in got.stderr


def test_localisation_finds_a_frame_of_the_map_exactly_and_chance_does_not() -> None:
    """benchmarks/family.py --localise: a test frame that is a D_T frame is matched to itself
    by latent and by pixels (error 0); a random D_T frame is not."""
    bench = _bench("family")
    g = torch.Generator().manual_seed(0)
    obs = torch.randint(0, 256, (12, 32, 32, 3), dtype=torch.uint8, generator=g)
    poses = torch.rand(12, 3, generator=g, dtype=torch.float64) * torch.tensor(
        [500.0, 500.0, 360.0]
    )
    d_t = Transitions(obs, torch.zeros(12, dtype=torch.int64), obs, poses)
    test = Trajectories(obs[None], torch.zeros(1, 11, dtype=torch.int64), poses[None], [0])
    torch.manual_seed(0)
    loc = bench.localisation(TEM.build(SMALL, 3, 32).eval(), test, d_t)
    assert loc["latent_position"] == 0.0 and loc["latent_angle"] == 0.0
    assert loc["pixels_position"] == 0.0 and loc["pixels_angle"] == 0.0
    assert loc["chance_position"] > 0.0


def _bench(name: str):
    import importlib.util
    import sys

    path = HERE.parent / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"bench_{name}", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # a benchmark's dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_cross_look_matches_a_map_frame_to_itself_by_every_matcher_and_chance_does_not() -> None:
    """benchmarks/cross_look.py: frames that are map frames, in the same look, are matched to
    themselves by latent and by every fixed feature (error 0, all found); a random match is not;
    an unknown feature is a clear error."""
    bench = _bench("cross_look")
    g = torch.Generator().manual_seed(0)
    obs = torch.randint(0, 256, (12, 32, 32, 3), dtype=torch.uint8, generator=g)
    poses = torch.rand(12, 3, generator=g, dtype=torch.float64) * torch.tensor(
        [500.0, 500.0, 360.0]
    )
    torch.manual_seed(0)
    model = TEM.build(SMALL, 3, 32).eval()
    rows = bench.localise(model, model, obs, poses, obs, poses)
    for name in ("latent", *bench.FEATURES):
        assert rows[name] == {"position": 0.0, "angle": 0.0, "found": 1.0}, name
    assert rows["chance"]["found"] < 1.0 and rows["chance"]["position"] > 0.0
    with pytest.raises(ValueError, match="unknown kind 'sift'"):
        bench.image_features(obs, "sift")


@settings(max_examples=200, deadline=None)
@given(st.lists(st.text(max_size=12), max_size=3))
def test_cross_look_version_options_parse_or_raise_the_projects_error(items: list[str]) -> None:
    """benchmarks/cross_look.py --version ENV=V: any text parses to {env: V >= 1} or raises
    TemContinualError naming the option."""
    bench = _bench("cross_look")
    try:
        got = bench.parse_versions(items)
    except TemContinualError as exc:
        assert "--version" in str(exc) and "ENV=V" in str(exc)
    else:
        assert all(isinstance(v, int) and v >= 1 for v in got.values())
        assert set(got) <= {i.partition("=")[0] for i in items}
    assert bench.parse_versions(["target1=2", "source=1"]) == {"target1": 2, "source": 1}


def test_align_probe_scores_identical_looks_as_aligned_and_trains_a_stored_core(tmp_path) -> None:
    """benchmarks/align_probe.py: looks that are one look are retrieved exactly (alignment 0);
    on a stored family core of tiny_family.yaml (real ViZDoom frames) it trains the alignment
    term alone and ends with its JSON line, before and after, on training and held-out poses."""
    import subprocess
    import sys

    from tem_continual.models import checkpoint

    bench = _bench("align_probe")
    torch.manual_seed(0)
    model = TEM.build(SMALL, 3, 32)
    frames = torch.randint(0, 256, (1, 10, 32, 32, 3), dtype=torch.uint8).expand(3, -1, -1, -1, -1)
    same = bench.pose_pairing(model, frames, slice(0, 10))
    assert same["retrieval"] == 1.0 and same["alignment_to_chance"] == 0.0
    assert same["retrieval_near"] == 1.0
    p = load_protocol(TINY)
    core = tmp_path / "core.safetensors"
    checkpoint.save(TEM.build(p.model, 3, p.data.frame_size), core)
    cmd = [sys.executable, str(HERE.parent / "benchmarks" / "align_probe.py"), str(TINY), str(core)]
    done = subprocess.run(
        [*cmd, "--steps", "4", "--every", "2", "--held", "8", "--batch", "8"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=HERE.parent,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    line = json.loads(done.stdout.strip().splitlines()[-1])
    assert line["benchmark"] == "align_probe" and len(line["curve"]) == 2
    assert set(line["after"]) == {"train", "held"} and line["poses"] == 32
    assert all(s["retrieval_near"] >= s["retrieval"] for s in line["after"].values())
    bad = subprocess.run([*cmd, "--held", "40"], capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and "--held" in bad.stderr
    # a larger family than the protocol's and unseen looks scored beside it
    grow = ["--looks", "4", "--unseen", "1"]
    more = subprocess.run(
        [*cmd, *grow, "--steps", "2", "--every", "2", "--held", "8", "--batch", "8"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=HERE.parent,
    )
    assert more.returncode == 0, more.stderr[-2000:]
    line = json.loads(more.stdout.strip().splitlines()[-1])
    assert line["looks"] == 4 and line["unseen"] == 1
    assert set(line["after"]) == {"train", "held", "unseen_train", "unseen_held"}
    bad = subprocess.run([*cmd, "--looks", "1"], capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and "--looks" in bad.stderr
    # --joint: the family pass's whole loss, so g_S trains too (the term alone leaves it)
    kept = tmp_path / "joint.safetensors"
    joint = subprocess.run(
        [*cmd, "--joint", "10", "--save", str(kept), "--steps", "2", "--every", "1", "--held", "8",
         "--batch", "8", "--core-seed", "1"],
        capture_output=True, text=True, timeout=300, cwd=HERE.parent,
    )  # fmt: skip
    assert joint.returncode == 0, joint.stderr[-2000:]
    line = json.loads(joint.stdout.strip().splitlines()[-1])
    assert line["joint"] == 10.0 and len(line["recon_curve"]) == 2 == len(line["curve"])
    assert line["core_seed"] == 1
    assert all(v["recon_to_mean_image"] > 0 for v in line["after"].values())
    trained, stored = checkpoint.load(kept, TEM), checkpoint.load(core, TEM)
    g_s = [
        torch.equal(a, b)
        for a, b in zip(
            trained.core.decoder.parameters(), stored.core.decoder.parameters(), strict=True
        )
    ]
    assert not all(g_s)
    negative = subprocess.run([*cmd, "--joint", "-1"], capture_output=True, text=True, timeout=60)
    assert negative.returncode != 0 and "--joint must be a weight" in negative.stderr
    # --jitter: grey frames at unit gains are the same in any channel order, so the recoloured
    # pairs' means are pair_means's own (one code pose: both draw the same head frame)
    grey = torch.randint(0, 256, (3, 6, 32, 32, 1), dtype=torch.uint8).expand(-1, -1, -1, -1, 3)
    look, other, pose = torch.tensor([0, 1, 2]), torch.tensor([1, 2, 0]), torch.tensor([5, 0, 3])
    plain = pair_means(model, grey, look, other, pose, 1)
    recoloured = pair_means(model, grey, look, other, pose, 1, bench.palette((1.0, 1.0)))
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(plain, recoloured, strict=True))
    brighter = pair_means(model, grey, look, other, pose, 1, bench.palette((1.4, 1.5)))
    assert not torch.allclose(plain[0], brighter[0])
    jitter = subprocess.run(
        [*cmd, "--jitter", "--steps", "2", "--every", "2", "--held", "8", "--batch", "8"],
        capture_output=True, text=True, timeout=300, cwd=HERE.parent,
    )  # fmt: skip
    assert jitter.returncode == 0, jitter.stderr[-2000:]
    assert json.loads(jitter.stdout.strip().splitlines()[-1])["jitter"] is True
    both = subprocess.run([*cmd, "--jitter", "--joint", "1"], capture_output=True, text=True)
    assert both.returncode != 0 and "--jitter" in both.stderr
    # --input edges: a flat frame has none, a vertical step only horizontal ones, and halving
    # the light leaves them where they were (each frame scaled by its own largest edge)
    flat = torch.full((1, 16, 16, 3), 90, dtype=torch.uint8)
    assert bench.edge_frames(flat).max() == 0
    step = flat.clone()
    step[:, :, 8:] = 200
    e = bench.edge_frames(step)
    assert e.shape == step.shape and e[0, :, 7:9, 0].min() > 0 and e[..., 1].max() == 0
    dim = bench.edge_frames((step.float() * 0.5).round().to(torch.uint8))
    assert (dim.int() - e.int()).abs().max() <= 3
    edges = subprocess.run(
        [*cmd, "--input", "edges", "--steps", "2", "--every", "2", "--held", "8", "--batch", "8"],
        capture_output=True, text=True, timeout=300, cwd=HERE.parent,
    )  # fmt: skip
    assert edges.returncode == 0, edges.stderr[-2000:]
    assert json.loads(edges.stdout.strip().splitlines()[-1])["input"] == "edges"
    # --depth: the geometry head trains beside the term and scores every split
    depth = subprocess.run(
        [*cmd, "--depth", "5", "--steps", "2", "--every", "1", "--held", "8", "--batch", "8"],
        capture_output=True, text=True, timeout=300, cwd=HERE.parent,
    )  # fmt: skip
    assert depth.returncode == 0, depth.stderr[-2000:]
    line = json.loads(depth.stdout.strip().splitlines()[-1])
    assert line["depth"] == 5.0 and len(line["depth_curve"]) == 2
    after = line["after"].values()
    assert all(0 <= v["depth_retrieval"] <= 1 and v["depth_to_mean"] > 0 for v in after)
    for wrong in (["--depth", "0"], ["--depth", "1", "--joint", "1"]):
        bad = subprocess.run([*cmd, *wrong], capture_output=True, text=True, timeout=60)
        assert bad.returncode != 0 and "--depth" in bad.stderr


def test_source_transitions_collects_a_larger_d_t_for_the_source_and_no_other(tmp_path) -> None:
    """``data.source_transitions``: the core's D_T grows, the targets' stays data.transitions
    (real ViZDoom collections, cached apart by size)."""
    from tem_continual.family import EnvironmentFamily

    p = load_protocol(Path(__file__).resolve().parent / "protocols" / "tiny_run.yaml")
    p = p.with_changes(data=replace(p.data, source_transitions=96))
    family = EnvironmentFamily(p, cache_dir=tmp_path, progress=False)
    assert len(family.transitions("source").actions) == 96
    assert len(family.transitions("target1").actions) == 64
    assert len(family.observations("source")) == 96  # D_O: every o_t of the source's D_T


def test_the_keyed_protocol_is_the_cell_its_results_section_scored() -> None:
    """protocols/quick-family-keyed.yaml is benchmarks/family.py's seed-0 cell of docs/results.md
    section 12 ("The offset's decay"): the same core, data and use, so its continual run is of
    that core; only its name, the device and the unseen looks' count differ."""
    fb = _bench("family")
    figure = HERE.parent / "docs" / "figures" / "family-edges" / "quick-family-pose-edges-5k.yaml"
    args = fb.parser().parse_args([
        str(figure), "--looks", "64", "--seeds", "0", "--unseen", "8", "--per-look", "500",
        "--images", "64000", "--transitions", "5000", "--target-horizon", "30",
        "--test-trajectories", "10", "--pose-offset", "--pose-offset-decay", "0.5",
    ])  # fmt: skip
    args.light = fb._list(args.light, int)
    cell = fb.family_protocol(load_protocol(figure), 64, 0, args)
    keyed = load_protocol(HERE.parent / "protocols" / "quick-family-keyed.yaml")
    assert keyed.model.pose_offset and keyed.model.pose_offset_decay == 0.5
    assert keyed.evaluation.unseen_looks == 8
    same = replace(
        keyed, name=cell.name, source_file=cell.source_file, device=cell.device,
        evaluation=replace(keyed.evaluation, unseen_looks=cell.evaluation.unseen_looks),
    )  # fmt: skip
    assert same == cell


def test_the_family_benchmarks_score_after_the_protocols_context(tmp_path: Path) -> None:
    """benchmarks/family.py (and decoder_probe.py through it) scores as the runner does: after
    ``evaluation.context`` observed frames, so a pose core localises on its 8 frames and not on
    one; the strip's truth starts at the last context frame, the first one a model saw."""
    from tem_continual.evaluation.continual import score
    from tem_continual.evaluation.metrics import CopyLastFrame

    bench = _bench("family")
    g = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 256, (2, 6, 16, 16, 3), generator=g, dtype=torch.uint8)
    test = Trajectories(frames, torch.zeros(2, 5, dtype=torch.int64), torch.zeros(2, 6, 3), [0, 1])
    p = load_protocol(TINY)
    context3 = p.with_changes(evaluation=replace(p.evaluation, context=3))
    one = bench.scored(p, CopyLastFrame(), test)
    three = bench.scored(context3, CopyLastFrame(), test)
    assert len(one.kstep) == 5 and len(three.kstep) == 3
    assert three.kstep == score(CopyLastFrame(), frames, test.actions, context=3).kstep
    assert three.kstep != one.kstep[2:]  # copy-last from o_2, not from o_0
    bench.strip_png(context3, test, {"copy-last": CopyLastFrame()}, 1, tmp_path / "strip.png")
    assert (tmp_path / "strip.png").stat().st_size > 0


def test_family_py_evaluation_options_change_the_new_looks_data_and_not_the_core() -> None:
    """family.py --transitions, --target-horizon, --test-trajectories: a new look's D_T (oh_full
    trains on it), K and the test count change; what the core trains on does not, so a --cores
    folder stays usable; without them the protocol's values stand."""
    bench = _bench("family")
    p = load_protocol(TINY)
    options = [str(TINY), "--transitions", "40", "--target-horizon", "5"]
    options += ["--test-trajectories", "3"]

    def cell(argv: list[str]) -> Protocol:
        args = bench.parser().parse_args(argv)
        args.light = bench._list(args.light, int)  # as main() reads it
        return bench.family_protocol(p, 2, 0, args)

    plain, q = cell([str(TINY)]), cell(options)
    assert (q.data.transitions, q.data.target_horizon, q.data.test_trajectories) == (40, 5, 3)
    assert (plain.data.transitions, plain.data.target_horizon) == (64, 3)
    assert q.test_steps("target1") == 5 + q.evaluation.context - 1
    assert q.data.source_transitions == plain.data.source_transitions
    assert (q.family, q.training, q.model) == (plain.family, plain.training, plain.model)
    for bad in ("0", "-3", "x"):  # refused by argparse with the option named, before any work
        with pytest.raises(SystemExit):
            bench.parser().parse_args([str(TINY), "--target-horizon", bad])
    assert {"transitions", "target_horizon", "test_trajectories"} <= set(bench.ROW_SETTINGS)
    assert not {"transitions", "target_horizon", "test_trajectories"} & set(bench.CORE_SETTINGS)


def test_the_family_summary_counts_the_looks_within_the_oh_full_bar(tmp_path: Path) -> None:
    """summary(): per group, the share of new looks whose TEM error is at most 1.25x oh_full's
    (the bar itself counts), mean ± std over the seeds, beside the mean ratio."""
    bench = _bench("family")

    def look(tem: float, full: float) -> dict[str, Any]:
        return {"tem": tem, "copy_last": 1.0, "oh_unadapted": 1.0, "oh_full": full,
                "latent": 1.0, "retrieval": 0.0, "seen": False}  # fmt: skip

    rows = bench.Rows(tmp_path)
    rows.rows = {
        "M16-s0": {"source": 0.1, "train_seconds": 1.0,
                   "envs": {"target1": look(1.25, 1.0), "unseen00": look(1.3, 1.0)}},
        "M16-s1": {"source": 0.1, "train_seconds": 1.0,
                   "envs": {"target1": look(0.5, 1.0), "unseen00": look(2.0, 4.0)}},
    }  # fmt: skip
    got = bench.summary(rows, [16], [0, 1], ["target1"])["16"]
    assert got["targets_within_oh_full"]["mean"] == 1.0  # 1.25x is within the bar
    assert got["unseen_within_oh_full"]["mean"] == pytest.approx(0.5)  # 1.3x misses, 0.5x meets
    assert got["unseen_to_oh_full"]["mean"] == pytest.approx(0.9)
    assert got["unseen_within_oh_full"]["std"] == pytest.approx(2**0.5 / 2)
    assert "unseen_one_step_to_oh_full" not in got  # rows without one-step errors
    for cell, one in (("M16-s0", 2.0), ("M16-s1", 4.0)):
        for e in rows.rows[cell]["envs"].values():
            e.update(tem_one_step=one, oh_full_one_step=1.0, mean_image=1.28)
    got = bench.summary(rows, [16], [0, 1], ["target1"])["16"]
    assert got["unseen_one_step_to_oh_full"]["mean"] == pytest.approx(3.0)
    assert got["unseen_below_mean_image"]["mean"] == 0.0  # 1.3 and 2.0 against 1.28
    assert got["targets_below_mean_image"]["mean"] == pytest.approx(1.0)  # 1.25 and 0.5
    # the error curves: over the new looks, then over the seeds; a seen look is not among them
    for cell, tem in (("M16-s0", [1.0, 3.0]), ("M16-s1", [3.0, 5.0])):
        for name, e in rows.rows[cell]["envs"].items():
            e["kstep"] = {"tem": tem if name == "target1" else [0.0, 0.0], "copy_last": [1.0, 1.0]}
            e["mean_image"] = 0.5
    rows.rows["M16-s1"]["envs"]["look01"] = {**look(9.0, 1.0), "seen": True, "kstep": {}}
    curves = bench.error_curves(rows, 16, [0, 1])
    assert curves["tem"]["mean"] == pytest.approx([1.0, 2.0]) and curves["tem"]["n"] == 2
    assert curves["tem"]["std"] == pytest.approx([0.5**0.5] * 2)  # seeds' 0.5 and 1.5 at k = 1
    assert curves["mean_image"]["mean"] == pytest.approx([0.5])
    assert bench.error_curves(rows, 4, [0, 1]) == {}


@pytest.mark.slow
def test_the_joint_probe_chain_runs_on_a_pose_core(tmp_path: Path) -> None:
    """family.py, align_probe.py --joint --save and decoder_probe.py --phase2 --core on a tiny
    family pose core: every look is scored after the protocol's 2 context frames (copy-last's
    error is the runner's), and phase II refits the pose core's map to the joint encoder."""
    import subprocess
    import sys

    from tem_continual.evaluation.continual import score_copy_last
    from tem_continual.models import checkpoint

    pose = HERE / "protocols" / "tiny_family_pose.yaml"
    bench = HERE.parent / "benchmarks"
    out, joint = tmp_path / "out", tmp_path / "J.safetensors"

    def ran(*cmd: str) -> dict[str, Any]:
        done = subprocess.run(
            [sys.executable, *cmd], capture_output=True, text=True, timeout=600, cwd=HERE.parent
        )  # fmt: skip
        assert done.returncode == 0, done.stderr[-2000:]
        return json.loads(done.stdout.strip().splitlines()[-1])

    ran(str(bench / "family.py"), str(pose), "--looks", "2", *TINY_CELL, "--out", str(out))
    rows = json.loads((out / "rows.json").read_text())["M2-s0"]["envs"]
    p = load_protocol(pose)
    b = _bench("family")
    for look in b.cell_looks(p, p, b.EnvironmentFamily(p, progress=False), 1, 0):
        context = score_copy_last(look.test.frames, look.test.actions, context=2).mean_kstep
        assert rows[look.spec.name]["copy_last"] == pytest.approx(context)
    core = str(out / "cores" / "M2-s0.safetensors")
    probe = ran(
        str(bench / "align_probe.py"), str(pose), core, "--looks", "3", "--steps", "2",
        "--batch", "4", "--held", "4", "--joint", "10", "--save", str(joint),
    )  # fmt: skip
    assert probe["joint"] == 10.0
    line = ran(
        str(bench / "decoder_probe.py"), str(pose), "--cores", str(out), "--core", str(joint),
        "--looks", "2", *TINY_CELL, "--decoder", "none", "--phase2", "1",
    )  # fmt: skip
    after = line["rows"]["M2-s0"]
    assert after["target1"]["copy_last"] == pytest.approx(rows["target1"]["copy_last"])
    (cell,) = line["cells"]  # phase II refitted the map: the stale one predicted otherwise
    assert cell["before"]["new"]["tem_to_copy_last"] != cell["after"]["new"]["tem_to_copy_last"]
    assert checkpoint.load(joint, TEM).core.predictor.map_z.shape == (48, 8)
    # the offset's decay, chosen on validation looks of another seed than the scored ones
    decay = ran(
        str(bench / "offset_decay.py"), str(pose), "--looks", "2", *TINY_CELL, "--cores", str(out),
        "--decays", "1,0", "--valid-looks", "1", "--out", str(tmp_path / "decay"),
    )  # fmt: skip
    figures = decay["figures"]
    assert figures["ratio_to_plain_mean"][0] == 1.0 and figures["chosen"] in (1.0, 0.0)
    errors = json.loads((tmp_path / "decay" / "offset_decay.json").read_text())["errors"]
    (valid,) = errors["M2-s0"].values()  # one validation look, scored at each λ
    assert list(errors["M2-s0"]) == ["valid00"] and len(valid) == 2 and min(valid) > 0.0
    ratios = figures["ratio_to_plain_mean"]
    assert ratios == pytest.approx([1.0, valid[1] / valid[0]])
    assert figures["chosen"] == [1.0, 0.0][ratios.index(min(ratios))]
    scored = subprocess.run(
        [sys.executable, str(bench / "offset_decay.py"), str(pose), "--cores", str(out),
         "--valid-seed", "1000"], capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert scored.returncode != 0 and "draws the scored looks" in scored.stderr
    centred = ran(
        str(bench / "centred_alignment.py"), str(pose), "--looks", "2", *TINY_CELL,
        "--cores", str(out),
    )  # fmt: skip
    looks = centred["rows"]["M2-s0"]
    assert set(looks) == {"target1", "unseen00"}
    assert all(0.0 <= r["centred_retrieval"] <= 1.0 for r in looks.values())
    for key in ("alignment", "centred_alignment", "retrieval", "centred_retrieval"):
        mean = sum(r[key] for r in looks.values()) / len(looks)
        assert centred["figures"][key]["mean"] == pytest.approx(mean)
