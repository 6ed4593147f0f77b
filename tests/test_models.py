"""TEM and the Oh baseline: shapes, the head/core split, one predict call, rebuild from JSON."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tem_continual.errors import ProtocolError, TemContinualError
from tem_continual.models import TEM, OhArchitecture, OhModel, TEMArchitecture
from tem_continual.protocol import BaselineConfig, CurriculumStage, ModelConfig

TINY_TEM = ModelConfig(
    latent_dim=8, head_channels=8, core_channels=[16, 16], predictor_hidden=32,
    predictor_factors=32,
)  # fmt: skip
TINY_OH = BaselineConfig(
    channels=[8, 8], kernels=[4, 4], hidden=32, factors=32,
    curriculum=[CurriculumStage(steps=1, epochs=1, lr=1e-3, batch_size=8)],
)  # fmt: skip


def tiny_tem(size: int = 32) -> TEM:
    torch.manual_seed(0)
    return TEM.build(TINY_TEM, 3, size)


def tiny_oh(size: int = 32) -> OhModel:
    torch.manual_seed(0)
    return OhModel.build(TINY_OH, 3, size)


@pytest.mark.parametrize("make", [tiny_tem, tiny_oh])
def test_rollout_returns_one_frame_per_action(make) -> None:
    model = make()
    out = model.rollout(torch.rand(2, 3, 32, 32), torch.tensor([[0, 1, 2], [2, 2, 0]]))
    assert out.shape == (2, 3, 3, 32, 32)


@pytest.mark.parametrize("make", [tiny_tem, tiny_oh])
def test_predict_maps_uint8_frames_to_uint8_frames_single_and_batched(make) -> None:
    model = make()
    obs = np.random.default_rng(0).integers(0, 256, (2, 32, 32, 3), dtype=np.uint8)
    one = model.predict(obs[0], [0, 1, 2, 0])
    many = model.predict(obs, [[0, 1, 2, 0], [1, 1, 1, 1]])
    assert one.dtype == np.uint8 and one.shape == (4, 32, 32, 3)
    assert many.shape == (2, 4, 32, 32, 3)
    np.testing.assert_array_equal(one, many[0])


@pytest.mark.parametrize("make", [tiny_tem, tiny_oh])
@pytest.mark.parametrize(
    ("obs", "actions"),
    [
        (np.zeros((32, 32, 3), np.float32), [0]),  # wrong dtype
        (np.zeros((16, 16, 3), np.uint8), [0]),  # wrong size
        (np.zeros((32, 32, 3), np.uint8), [3]),  # action out of range
        (np.zeros((32, 32, 3), np.uint8), [-1]),
        (np.zeros((2, 32, 32, 3), np.uint8), [[0], [0], [0]]),  # batch mismatch
    ],
)
def test_predict_refuses_bad_input_with_a_library_error(make, obs, actions) -> None:
    with pytest.raises(TemContinualError, match="predict"):
        make().predict(obs, actions)


def test_head_is_at_most_a_tenth_of_tem_at_the_default_sizes() -> None:
    split = TEM.build(ModelConfig(), 3, 64).parameter_split()
    assert split["head"] + split["core"] == split["total"]
    assert split["head"] / split["total"] <= 0.10


def test_oh_at_paper_widths_has_the_published_size_and_works_at_64x64() -> None:
    model = OhModel.build(BaselineConfig(), 3, 64)
    assert 18e6 < model.parameter_count() < 20e6
    convs = [m for m in model.encoder if isinstance(m, torch.nn.Conv2d)]
    assert [c.kernel_size[0] for c in convs] == [8, 6, 6, 4]
    assert [c.out_channels for c in convs] == [64, 128, 128, 128]
    assert model.w_enc.out_features == 2048
    with torch.no_grad():
        assert model.step(torch.rand(1, 3, 64, 64), torch.tensor([1])).shape == (1, 3, 64, 64)


def test_oh_action_transform_is_multiplicative_in_the_one_hot_action() -> None:
    model = tiny_oh()
    x = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        model.w_a.weight.zero_()  # (W_a a) = 0 for every action: all actions predict the same
        outs = [model.step(x, torch.tensor([a])) for a in range(3)]
    torch.testing.assert_close(outs[0], outs[1])
    torch.testing.assert_close(outs[0], outs[2])


@pytest.mark.parametrize("make", [tiny_tem, tiny_oh])
def test_architecture_round_trips_through_json_and_rebuilds_the_same_model(make) -> None:
    model = make()
    arch_cls = type(model.arch)
    data = json.loads(json.dumps(model.arch.to_dict()))
    arch = arch_cls.from_dict(data)
    assert arch == model.arch
    rebuilt = type(model)(arch)
    rebuilt.load_state_dict(model.state_dict())
    obs = np.full((32, 32, 3), 100, np.uint8)
    np.testing.assert_array_equal(rebuilt.predict(obs, [0, 1]), model.predict(obs, [0, 1]))


def test_architecture_of_the_wrong_kind_is_refused() -> None:
    with pytest.raises(ProtocolError, match="kind"):
        OhArchitecture.from_dict(tiny_tem().arch.to_dict())
    with pytest.raises(ProtocolError, match="kind"):
        TEMArchitecture.from_dict(tiny_oh().arch.to_dict())


def test_oh_refuses_a_frame_size_its_encoder_cannot_halve() -> None:
    with pytest.raises(ProtocolError, match="halved"):
        OhModel.build(TINY_OH, 3, 30)


def test_tem_pixel_and_latent_unrolls_share_their_first_step() -> None:
    model = tiny_tem()
    x = torch.rand(2, 3, 32, 32)
    a = torch.tensor([[0, 1], [2, 0]])
    with torch.no_grad():
        pixel = model.rollout(x, a, unroll="pixel")
        latent = model.rollout(x, a, unroll="latent")
    torch.testing.assert_close(pixel[:, 0], latent[:, 0])


def recurrent_tem(size: int = 32) -> TEM:
    torch.manual_seed(0)
    cfg = dataclasses.replace(TINY_TEM, dynamics="recurrent", state_dim=16)
    return TEM.build(cfg, 3, size)


def test_a_recurrent_core_carries_a_gru_state_and_belongs_to_the_core() -> None:
    model = recurrent_tem()
    names = set(model.core.state_dict())
    assert any(n.startswith("predictor.cell.") for n in names)
    assert not any("cell" in n for n in model.head.state_dict())
    for p in model.core.predictor.parameters():  # make its output depend on the state
        torch.nn.init.normal_(p, std=0.3)
    z = torch.randn(2, 3, 8)
    past_a, past_b = torch.tensor([[0, 1], [0, 1]]), torch.tensor([[2, 2], [2, 2]])
    with torch.no_grad():
        za, ha = model.warm(z, past_a)
        zb, hb = model.warm(z, past_b)
        assert torch.equal(za, z[:, -1]) and not torch.equal(ha, hb)
        step_a = model.step(za, torch.tensor([0, 0]), ha)[0]
        step_b = model.step(zb, torch.tensor([0, 0]), hb)[0]
    assert not torch.equal(step_a, step_b)  # the history changes the prediction


def test_a_recurrent_architecture_round_trips_through_json_and_predicts_the_same() -> None:
    model = recurrent_tem()
    arch = TEMArchitecture.from_dict(json.loads(json.dumps(model.arch.to_dict())))
    assert arch.model.dynamics == "recurrent" and arch.model.state_dim == 16
    rebuilt = TEM(arch)
    rebuilt.load_state_dict(model.state_dict())
    obs = np.random.default_rng(0).integers(0, 256, (4, 32, 32, 3), dtype=np.uint8)
    kw = {"context_actions": [0, 1, 2]}
    np.testing.assert_array_equal(
        rebuilt.predict(obs, [0, 1], **kw), model.predict(obs, [0, 1], **kw)
    )


@pytest.mark.parametrize("make", [tiny_tem, recurrent_tem, tiny_oh])
def test_the_one_frame_form_equals_the_context_form_with_one_frame(make) -> None:
    model = make()
    obs = np.random.default_rng(1).integers(0, 256, (2, 32, 32, 3), dtype=np.uint8)
    one = model.predict(obs, [[0, 1, 2], [2, 1, 0]])
    ctx = model.predict(obs[:, None], [[0, 1, 2], [2, 1, 0]], context_actions=np.zeros((2, 0)))
    np.testing.assert_array_equal(one, ctx)


def test_a_markov_core_predicts_from_the_last_context_frame_only() -> None:
    model = tiny_tem()
    obs = np.random.default_rng(2).integers(0, 256, (3, 32, 32, 3), dtype=np.uint8)
    ctx = model.predict(obs, [0, 1], context_actions=[2, 2])
    np.testing.assert_array_equal(ctx, model.predict(obs[-1], [0, 1]))


def test_context_actions_of_the_wrong_length_are_refused() -> None:
    obs = np.zeros((3, 32, 32, 3), np.uint8)
    with pytest.raises(TemContinualError, match="context_actions"):
        recurrent_tem().predict(obs, [0], context_actions=[1])


def test_the_oh_baseline_stacks_its_history_of_frames() -> None:
    torch.manual_seed(0)
    oh = OhModel.build(dataclasses.replace(TINY_OH, history=4), 3, 32)
    assert oh.encoder[0].in_channels == 12
    obs = np.random.default_rng(3).integers(0, 256, (4, 32, 32, 3), dtype=np.uint8)
    four = oh.predict(obs, [0, 1], context_actions=[0, 0, 0])
    other = obs.copy()
    other[0] = 0
    assert not np.array_equal(four, oh.predict(other, [0, 1], context_actions=[0, 0, 0]))
    # one frame seen: it is repeated to fill the history
    one = oh.predict(obs[-1], [0, 1])
    same = oh.predict(np.repeat(obs[-1:], 4, axis=0), [0, 1], context_actions=[0, 0, 0])
    np.testing.assert_array_equal(one, same)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    frames=st.integers(0, 4),
    batch=st.one_of(st.none(), st.integers(1, 2)),
    past=st.one_of(st.none(), st.lists(st.integers(-1, 3), max_size=4)),
    actions=st.lists(st.integers(-1, 3), max_size=3),
    unroll=st.sampled_from(["pixel", "latent", "x"]),
)
def test_any_predict_call_predicts_or_raises_the_projects_error(
    frames, batch, past, actions, unroll
) -> None:
    model = _RECURRENT
    shape = (frames, 32, 32, 3) if batch is None else (batch, frames, 32, 32, 3)
    obs = np.zeros(shape, np.uint8)
    acts = actions if batch is None else [actions] * batch
    ctx = past if batch is None or past is None else [past] * batch
    try:
        out = model.predict(obs, acts, unroll=unroll, context_actions=ctx)
    except TemContinualError as exc:
        assert str(exc).startswith("predict: ")
    else:
        assert out.shape[-4:] == (len(actions), 32, 32, 3) and out.dtype == np.uint8


_RECURRENT = recurrent_tem()


def test_a_frame_size_the_convs_do_not_halve_evenly_builds_no_tem() -> None:
    """36 px through a head and two shared stride-2 convs decoded to 32 px frames."""
    with pytest.raises(ValueError, match="frame size 36 must be a positive multiple of 8"):
        TEM.build(TINY_TEM, 3, 36)
    assert TEM.build(TINY_TEM, 3, 40).frame_size == 40


@pytest.mark.parametrize("make", [tiny_tem, tiny_oh])
def test_a_context_without_the_actions_between_its_frames_is_refused(make) -> None:
    model = make()
    with pytest.raises(TemContinualError, match="4 context frames need the 3 actions"):
        model.rollout(torch.rand(1, 4, 3, 32, 32), torch.tensor([[0, 1]]))
    assert model.rollout(torch.rand(1, 1, 3, 32, 32), torch.tensor([[0, 1]])).shape[1] == 2


@pytest.mark.parametrize("make", [tiny_tem, tiny_oh])
def test_a_diverged_model_is_refused_not_scored_as_black_frames(make) -> None:
    model = make()
    with torch.no_grad():
        for p in model.parameters():
            p.fill_(float("nan"))
    with pytest.raises(TemContinualError, match="non-finite values"):
        model.predict(np.zeros((32, 32, 3), np.uint8), [0, 1])


def test_a_cuda_device_object_is_checked_like_the_name() -> None:
    from tem_continual.device import resolve_device

    assert resolve_device(torch.device("cpu")) == torch.device("cpu")
    if not torch.cuda.is_available():
        with pytest.raises(TemContinualError, match="'cuda' was asked for"):
            resolve_device(torch.device("cuda"))
