"""Algorithm 1 (zero-interaction adaptation) and the alignment diagnostic."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from tem_continual.errors import TemContinualError
from tem_continual.evaluation.alignment import alignment, translation_strip
from tem_continual.models import TEM
from tem_continual.models.base import to_float
from tem_continual.protocol import AdaptConfig, ModelConfig
from tem_continual.training.adapt import adapt, cycle_loss

TINY = ModelConfig(
    latent_dim=8, head_channels=4, core_channels=[8, 16], predictor_hidden=16, predictor_factors=16
)


def _model(seed: int = 0) -> TEM:
    torch.manual_seed(seed)
    return TEM.build(TINY, 3, 32)


def _frames(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, 32, 32, 3), dtype=torch.uint8, generator=g)


@pytest.mark.slow
def test_algorithm1_trains_only_the_new_head() -> None:
    model = _model()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    result = adapt(
        model,
        _frames(24, 1),
        _frames(1, 2),
        AdaptConfig(method="paper", epochs=2, batch_size=8, source_cycle=1.0),
        progress=False,
    )
    after = model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before), "core or Θ_X changed"
    moved = [
        not torch.equal(a, b)
        for a, b in zip(result.head.parameters(), model.head.parameters(), strict=True)
    ]
    assert all(moved), "every tensor of Θ_Y (cloned from Θ_X) should have been updated"
    assert all(p.requires_grad for p in model.parameters()), "freezing must be undone afterwards"
    assert result.target_observations == 1 and result.transitions == 0


def test_cycle_loss_matches_the_composition_written_out() -> None:
    model = _model()
    head_y = model.new_head()
    y = to_float(_frames(2, 3))
    with torch.no_grad():
        z_y = model.core.encoder(head_y.encoder(y))[0]  # F_Y(y)
        t_yx = model.head.decoder(model.core.decoder(z_y))  # G_X(F_Y(y))
        z_x = model.core.encoder(model.head.encoder(t_yx))[0]  # F_X(T_YX(y))
        back = head_y.decoder(model.core.decoder(z_x))  # G_Y(F_X(T_YX(y)))
        expected = ((back - y) ** 2).sum(dim=(1, 2, 3)).mean()
        assert torch.allclose(cycle_loss(model, head_y, y), expected, rtol=1e-6)


def test_random_initialisation_is_seeded_and_differs_from_the_clone() -> None:
    model = _model()
    cfg = AdaptConfig(method="paper", epochs=1, batch_size=8, init="random")
    a = adapt(model, _frames(8, 1), _frames(1, 2), cfg, seed=5, progress=False).head
    b = adapt(model, _frames(8, 1), _frames(1, 2), cfg, seed=5, progress=False).head
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters(), strict=True))
    c = adapt(
        model,
        _frames(8, 1),
        _frames(1, 2),
        AdaptConfig(method="paper", epochs=1, batch_size=8),
        seed=5,
        progress=False,
    ).head
    assert not all(torch.equal(p, q) for p, q in zip(a.parameters(), c.parameters(), strict=True))


def test_unknown_method_is_refused_by_name() -> None:
    cfg = dataclasses.replace(AdaptConfig(), method="nope")  # a protocol file cannot say this
    with pytest.raises(TemContinualError, match="unknown method 'nope'"):
        adapt(_model(), _frames(4, 1), _frames(1, 2), cfg)


@pytest.mark.parametrize("method", ["paper", "colour", "adversarial"])
def test_frames_the_model_cannot_take_are_refused_naming_what_is_wrong(method) -> None:
    cfg = dataclasses.replace(AdaptConfig(), method=method, epochs=1)
    model, x = _model(), _frames(4, 1)
    cases = [
        (x, _frames(1, 2)[:, :16, :16], r"target observations must be \(n, 32, 32, 3\)"),
        (x, _frames(1, 2).float() / 255, "target observations must be uint8 frames"),
        (x, _frames(0, 2), "needs at least one target observation"),
        (_frames(4, 1)[..., :1], _frames(1, 2), r"source observations must be \(n, 32, 32, 3\)"),
    ]
    for source, target, match in cases:
        with pytest.raises(TemContinualError, match=match):
            adapt(model, source, target, cfg)
    assert adapt(model, x, _frames(1, 2)[0], cfg).target_observations == 1  # one frame, no batch


def test_alignment_of_a_model_with_itself_is_perfect_and_chance_is_worse() -> None:
    model = _model()
    x = _frames(16, 4)
    a = alignment(model, model, x, x)
    assert a["latent"] == 0.0
    assert a["latent_chance"] > 0.0
    assert a["retrieval"] == 1.0 and a["retrieval_chance"] == pytest.approx(1 / 16)
    assert a["translation_identity"] == 0.0
    strip = translation_strip(model, model, x, x, count=4)
    assert strip.shape == (3 * 32, 4 * 32, 3) and strip.dtype.name == "uint8"


def test_retrieval_counts_an_identical_frame_as_the_pair_and_chance_counts_twins() -> None:
    """A pose visited twice gives two identical frames, so identical latents: the lowest index of
    the tie is as right as the pair itself (a perfect encoder must score 1, not the share of
    unique frames)."""
    model = _model()
    x = _frames(8, 4)
    x[5] = x[1]  # a left then a right turn: the same pose, the same frame
    x[6] = x[1]
    a = alignment(model, model, x, x)
    assert a["retrieval"] == 1.0
    assert a["retrieval_chance"] == pytest.approx((3 * 3 + 5) / 64)


def test_non_finite_predictions_are_refused_not_scored_as_black_frames() -> None:
    model = _model()
    with torch.no_grad():
        next(model.parameters()).fill_(float("nan"))
    with pytest.raises(TemContinualError, match="non-finite"):
        model.predict(_frames(1, 2)[0], [0, 1])


@pytest.mark.parametrize("head_input", ["raw", "standardised"])
def test_colour_head_folds_into_a_plain_head_that_predicts_the_same(head_input: str) -> None:
    from tem_continual.training.heads import ColourMappedHead

    torch.manual_seed(0)
    model = TEM.build(dataclasses.replace(TINY, head_input=head_input), 3, 32)
    mapped = ColourMappedHead(model.head)
    with torch.no_grad():
        mapped.c_in.copy_(torch.tensor([[0.9, 0.1, 0.0], [0.0, 1.1, 0.2], [0.3, 0.0, 0.7]]))
        mapped.c_out.copy_(torch.tensor([[1.2, 0.0, 0.1], [0.1, 0.8, 0.0], [0.0, 0.2, 1.0]]))
        mapped.b_out.copy_(torch.tensor([0.1, -0.2, 0.05]))
    y = to_float(_frames(3, 7))
    plain = mapped.materialize()
    with torch.no_grad():
        a = model.decode(model.encode(y, mapped), mapped)
        b = model.decode(model.encode(y, plain), plain)
    assert torch.allclose(a, b, atol=1e-5)
    shapes = {k: v.shape for k, v in model.head.state_dict().items()}
    assert {k: v.shape for k, v in plain.state_dict().items()} == shapes


def test_colour_method_changes_only_the_first_and_last_head_layers() -> None:
    model = _model()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    cfg = AdaptConfig(method="colour", epochs=2, batch_size=8)
    head = adapt(model, _frames(16, 1), _frames(1, 2), cfg, progress=False).head
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    changed = {
        k for k, v in head.state_dict().items() if not torch.equal(v, model.head.state_dict()[k])
    }
    assert changed == {"encoder.net.0.weight", "decoder.net.2.weight", "decoder.net.2.bias"}


def test_dynamics_method_needs_transitions_and_trains_only_the_head() -> None:
    from types import SimpleNamespace

    model = _model()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    frames = _frames(9, 3)
    data = SimpleNamespace(
        obs=frames[:-1], next_obs=frames[1:], actions=torch.tensor([0, 1, 2, 0, 1, 2, 0, 1])
    )
    cfg = AdaptConfig(method="dynamics", transitions=5, epochs=1, batch_size=4)
    result = adapt(model, _frames(8, 1), frames[:1], cfg, progress=False, target_transitions=data)
    assert result.transitions == 5 and result.target_observations == 0
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    with pytest.raises(TemContinualError, match="needs target transitions"):
        adapt(model, _frames(8, 1), frames[:1], cfg, progress=False)


def test_dynamics_refuses_target_data_it_cannot_use_as_asked() -> None:
    """A budget larger than D_T was cut silently while the summary recorded the budget; float
    frames were divided by 255 twice; bad actions gave raw torch errors."""
    from types import SimpleNamespace

    model = _model()
    frames = _frames(9, 3)
    good = torch.tensor([0, 1, 2, 0, 1, 2, 0, 1])
    cfg = AdaptConfig(method="dynamics", transitions=5, epochs=1, batch_size=4)
    cases = [
        ((frames[:-1], frames[1:], good), AdaptConfig(method="dynamics", transitions=50),
         "asked for 50, the target's D_T holds 8"),
        ((frames[:-1].float() / 255, frames[1:], good), cfg, "must be uint8 frames"),
        ((frames[:-1, :16, :16], frames[1:, :16, :16], good), cfg, r"must be \(n, 32, 32, 3\)"),
        ((frames[:-1], frames[1:], good[:3]), cfg, "disagree in length"),
        ((frames[:-1], frames[1:], good + 5), cfg, r"actions must be in \[0, 3\)"),
        ((frames[:-1], frames[1:], good.float()), cfg, "1-d integer array"),
    ]  # fmt: skip
    for (obs, nxt, act), c, match in cases:
        data = SimpleNamespace(obs=obs, next_obs=nxt, actions=act)
        with pytest.raises(TemContinualError, match=match):
            adapt(model, _frames(8, 1), frames[:1], c, progress=False, target_transitions=data)


def test_non_frame_inputs_to_adapt_are_project_errors() -> None:
    model = _model()
    cfg = AdaptConfig(method="paper", epochs=1, batch_size=4)
    for bad, match in [(None, "needs target observations"), ([], "at least one"),
                       (np.array([object()]), "array of uint8 frames")]:  # fmt: skip
        with pytest.raises(TemContinualError, match=match):
            adapt(model, _frames(8, 1), bad, cfg, progress=False)


def test_dynamics_with_a_colour_head_changes_only_the_colour_foldable_layers() -> None:
    from types import SimpleNamespace

    model = _model()
    frames = _frames(7, 4)
    data = SimpleNamespace(
        obs=frames[:-1], next_obs=frames[1:], actions=torch.tensor([0, 1, 2, 0, 1, 2])
    )
    cfg = AdaptConfig(method="dynamics", transitions=6, head="colour", epochs=1, batch_size=4)
    head = adapt(
        model, _frames(8, 1), frames[:1], cfg, progress=False, target_transitions=data
    ).head
    changed = {
        k for k, v in head.state_dict().items() if not torch.equal(v, model.head.state_dict()[k])
    }
    assert changed == {"encoder.net.0.weight", "decoder.net.2.weight", "decoder.net.2.bias"}


@pytest.mark.slow
def test_adversarial_method_trains_only_the_head_and_is_deterministic() -> None:
    model = _model()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    cfg = AdaptConfig(method="adversarial", epochs=1, batch_size=4)
    a = adapt(model, _frames(12, 1), _frames(1, 2), cfg, seed=3, progress=False)
    b = adapt(model, _frames(12, 1), _frames(1, 2), cfg, seed=3, progress=False)
    assert a.method == "adversarial" and a.transitions == 0 and a.target_observations == 1
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    assert all(p.requires_grad for p in model.parameters())
    pairs = list(zip(a.head.parameters(), b.head.parameters(), strict=True))
    assert all(torch.equal(p, q) for p, q in pairs)
    assert {"adv", "disc", "cycle"} <= set(a.history.epochs[-1])
    off = adapt(
        model,
        _frames(12, 1),
        _frames(1, 2),
        dataclasses.replace(cfg, adversarial_weight=0.0),
        seed=3,
        progress=False,
    )
    pairs = list(zip(a.head.parameters(), off.head.parameters(), strict=True))
    assert not all(torch.equal(p, q) for p, q in pairs), "the adversarial term had no effect"


@pytest.mark.slow
def test_adversarial_colour_head_changes_only_the_colour_foldable_layers() -> None:
    model = _model()
    cfg = AdaptConfig(method="adversarial", head="colour", epochs=1, batch_size=4)
    head = adapt(model, _frames(8, 1), _frames(1, 2), cfg, progress=False).head
    changed = {
        k for k, v in head.state_dict().items() if not torch.equal(v, model.head.state_dict()[k])
    }
    assert changed == {"encoder.net.0.weight", "decoder.net.2.weight", "decoder.net.2.bias"}


def test_target_augmentation_only_flips_and_shifts_the_observation() -> None:
    from tem_continual.training.adversarial import augment

    y = to_float(_frames(1, 5))
    out = augment(y, 16, torch.Generator().manual_seed(0), shift=0)
    assert out.shape == (16, 3, 32, 32)
    for img in out:
        assert torch.equal(img, y[0]) or torch.equal(img, y[0].flip(-1))
    shifted = augment(y, 8, torch.Generator().manual_seed(1), shift=4)
    assert shifted.shape == (8, 3, 32, 32)
    assert set(shifted.unique().tolist()) <= set(y.unique().tolist())


def test_auto_picks_the_best_measured_method_for_the_budget(tmp_path) -> None:
    import json

    from tem_continual.training.adapt import AUTO_TABLE, auto_choices, resolve

    assert resolve(AdaptConfig(method="paper")).method == "paper"
    table = json.loads(AUTO_TABLE.read_text())
    assert table["protocol"] and table["commit"] and table["rows"]
    for budget, (method, head) in auto_choices().items():
        got = resolve(AdaptConfig(method="auto", transitions=budget))
        assert (got.method, got.head) == (method, head), budget
        assert got.transitions == budget
        assert (method == "dynamics") == (budget > 0)
    # The choice is read from the rows: make another method win at 0 and auto follows it.
    rows = [r for r in table["rows"] if r["budget"] > 0]
    rows += [{"target": "t", "method": "paper", "budget": 0, "to_oh_full": 0.5},
             {"target": "t", "method": "colour", "budget": 0, "to_oh_full": 0.9}]  # fmt: skip
    other = tmp_path / "auto.json"
    other.write_text(json.dumps({**table, "rows": rows}))
    assert resolve(AdaptConfig(method="auto"), other).method == "paper"
    other.write_text("{not json")
    with pytest.raises(TemContinualError, match=r"auto\.json"):
        resolve(AdaptConfig(method="auto"), other)
    result = adapt(
        _model(), _frames(8, 1), _frames(1, 2), AdaptConfig(epochs=1, batch_size=8), progress=False
    )
    assert result.method == resolve(AdaptConfig()).method
