"""Training: losses against hand-computed values, the one loop, phase I/II, the Oh curriculum."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tem_continual.errors import DatasetError, ProtocolError, TemContinualError
from tem_continual.models import TEM, OhModel
from tem_continual.models.base import quantize
from tem_continual.protocol import (
    BaselineConfig,
    CurriculumStage,
    ModelConfig,
    Phase1Config,
    Phase2Config,
    load_protocol,
    protocol_from_mapping,
)
from tem_continual.training import (
    finetune,
    train,
    train_oh,
    train_phase1,
    train_phase2,
    windows_from_trajectories,
    windows_from_transitions,
)
from tem_continual.training.baseline import multistep_loss
from tem_continual.training.loop import SYNC_EVERY, adam, only_trainable
from tem_continual.training.phases import abstractor_loss, predictor_loss

ROOT = Path(__file__).resolve().parents[1]
SIZE = 16
TINY_TEM = ModelConfig(
    latent_dim=8, head_channels=8, core_channels=[16], predictor_hidden=32, predictor_factors=32
)
TINY_OH = BaselineConfig(
    channels=[8, 8], kernels=[4, 4], hidden=32, factors=32,
    curriculum=[
        CurriculumStage(steps=1, epochs=3, lr=3e-3, batch_size=16),
        CurriculumStage(steps=3, epochs=1, lr=1e-3, batch_size=16),
    ],
)  # fmt: skip


def episodes(n_episodes: int = 4, length: int = 24, seed: int = 0) -> SimpleNamespace:
    """Synthetic D_T with learnable dynamics: a bright bar moves left/right/stays per action."""
    rng = np.random.default_rng(seed)
    obs, actions, nxt, ep = [], [], [], []
    for e in range(n_episodes):
        pos = int(rng.integers(0, SIZE))
        for _ in range(length):
            a = int(rng.integers(0, 3))
            frame = np.full((SIZE, SIZE, 3), 40, np.uint8)
            frame[:, pos] = (220, 180, 60)
            pos = (pos + (0, -1, 1)[a]) % SIZE
            after = np.full((SIZE, SIZE, 3), 40, np.uint8)
            after[:, pos] = (220, 180, 60)
            obs.append(frame)
            actions.append(a)
            nxt.append(after)
            ep.append(e)
    return SimpleNamespace(
        obs=np.stack(obs), actions=np.array(actions), next_obs=np.stack(nxt), meta={}
    )


def tiny_tem() -> TEM:
    torch.manual_seed(0)
    return TEM.build(TINY_TEM, 3, SIZE)


def state(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


# -- the losses, by hand ------------------------------------------------------------------


def test_abstractor_loss_is_summed_squared_error_plus_weighted_kl() -> None:
    o = torch.tensor([[0.0, 1.0]])
    recon = torch.tensor([[0.5, 0.5]])  # ||ô - o||² = 0.25 + 0.25 = 0.5
    mean = torch.tensor([[1.0, 0.0]])
    logvar = torch.zeros(1, 2)  # KL = 0.5 * (1 + 1 - 1 - 0) + 0.5 * (0 + 1 - 1 - 0) = 0.5
    loss, terms = abstractor_loss(o, recon, mean, logvar, kl_weight=0.1)
    assert float(loss) == pytest.approx(0.5 + 0.1 * 0.5)
    assert {k: float(v) for k, v in terms.items()} == pytest.approx({"recon_mse": 0.25, "kl": 0.5})
    assert float(abstractor_loss(o, recon, mean, logvar)[0]) == pytest.approx(1.0)  # eq. 4


def test_abstractor_loss_free_nats_floor_the_kl_term_per_image() -> None:
    o = torch.zeros(2, 1)
    mean = torch.tensor([[1.0], [3.0]])  # KL 0.5 and 4.5
    loss, _ = abstractor_loss(o, o, mean, torch.zeros(2, 1), kl_weight=1.0, free_nats=2.0)
    assert float(loss) == pytest.approx((2.0 + 4.5) / 2)


def test_predictor_loss_is_latent_error_plus_beta_raw_error() -> None:
    z_hat, z = torch.tensor([[1.0, 2.0]]), torch.zeros(1, 2)  # 1 + 4 = 5
    o_hat, o = torch.ones(1, 3), torch.zeros(1, 3)  # 3
    loss, terms = predictor_loss(z_hat, z, o_hat, o, beta=0.1)
    assert float(loss) == pytest.approx(5.0 + 0.1 * 3.0)
    assert {k: float(v) for k, v in terms.items()} == pytest.approx({"latent": 5.0, "raw_mse": 1.0})


def test_multistep_loss_averages_summed_errors_over_batch_and_steps() -> None:
    pred = torch.zeros(1, 2, 1, 1, 2)
    target = torch.tensor([[[[[1.0, 1.0]]], [[[2.0, 0.0]]]]])  # step errors 2 and 4
    assert float(multistep_loss(pred, target)) == pytest.approx(3.0)


# -- the loop -------------------------------------------------------------------------------


def test_loop_with_no_epochs_does_nothing_and_without_parameters_refuses() -> None:
    p = torch.nn.Parameter(torch.ones(1))
    h = train(lambda idx: ((p**2).sum(), {}), [p], 8, epochs=0, batch_size=4, lr=0.1)
    assert h.steps == [] and float(p.detach()) == 1.0
    with pytest.raises(TemContinualError, match="no trainable"):
        train(lambda idx: (p.sum(), {}), [], 8, epochs=1, batch_size=4, lr=0.1)


def test_loop_minimises_a_quadratic_and_logs_every_step_and_epoch() -> None:
    p = torch.nn.Parameter(torch.tensor([3.0]))
    h = train(
        lambda idx: ((p**2).sum(), {"p": float(p.detach())}), [p], 10, epochs=20, batch_size=5,
        lr=0.3, progress=False,
    )  # fmt: skip
    assert len(h.steps) == 40 and len(h.epochs) == 20 and h.samples == 200
    assert abs(float(p.detach())) < 1.0 and h.epochs[-1]["loss"] < h.epochs[0]["loss"]


def test_adam_is_fused_on_cpu_and_takes_the_same_steps_as_the_reference_update() -> None:
    """The loop's optimiser uses the fused kernel on CPU; its steps are Adam's (to rounding)."""
    torch.manual_seed(0)
    w = torch.randn(257, 33)
    grads = [torch.randn(257, 33) for _ in range(5)]
    fused, plain = torch.nn.Parameter(w.clone()), torch.nn.Parameter(w.clone())
    opt = adam([fused], 1e-2)
    ref = torch.optim.Adam([plain], lr=1e-2, foreach=False)
    assert opt.defaults["fused"] is True
    for g in grads:
        fused.grad, plain.grad = g.clone(), g.clone()
        opt.step()
        ref.step()
    assert not torch.equal(fused.detach(), w)
    torch.testing.assert_close(fused.detach(), plain.detach(), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_loop_reads_tensor_terms_back_in_batches_exactly_as_one_by_one(dtype) -> None:
    """Terms may stay on the device as 0-d tensors; the loop reads them SYNC_EVERY updates at a
    time (and at each epoch's end) and logs exactly the values a per-update read would give."""
    p = torch.nn.Parameter(torch.tensor([3.0, -1.0], dtype=dtype))
    seen: list[tuple[float, float]] = []

    def loss_fn(idx: torch.Tensor) -> tuple[torch.Tensor, dict]:
        loss = (p**2).sum() * len(idx)
        seen.append((float(loss.detach()), float(p[0].detach())))
        return loss, {"p0": p[0].detach().clone(), "const": 2}

    updates = 2 * SYNC_EVERY + 3  # two full reads and a partial one per epoch
    h = train(loss_fn, [p], updates, epochs=2, batch_size=1, lr=0.01, progress=False)
    assert h.steps == [loss for loss, _ in seen]
    first = seen[:updates]
    assert h.epochs[0]["loss"] == pytest.approx(sum(x for x, _ in first) / updates, rel=1e-12)
    assert h.epochs[0]["p0"] == pytest.approx(sum(x for _, x in first) / updates, rel=1e-12)
    assert h.epochs[1]["const"] == 2.0 and h.samples == 2 * updates


def test_a_loss_that_becomes_nan_is_refused_with_its_update() -> None:
    p = torch.nn.Parameter(torch.tensor([1.0]))
    calls = [0]

    def loss_fn(idx: torch.Tensor) -> tuple[torch.Tensor, dict]:
        calls[0] += 1
        bad = calls[0] == SYNC_EVERY + 4
        return (p**2).sum() * (float("nan") if bad else 1.0), {}

    with pytest.raises(
        TemContinualError,
        match=rf"^probe: loss became nan at update {SYNC_EVERY + 4} \(a diverging",
    ):
        train(loss_fn, [p], 100, epochs=1, batch_size=1, lr=0.1, desc="probe", progress=False)


def test_only_trainable_freezes_the_rest_and_restores_the_flags() -> None:
    model = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.Linear(2, 2))
    model[1].bias.requires_grad_(False)
    before = [p.requires_grad for p in model.parameters()]
    with only_trainable(model, list(model[0].parameters())):
        assert [p.requires_grad for p in model.parameters()] == [True, True, False, False]
    assert [p.requires_grad for p in model.parameters()] == before


def test_training_leaves_weights_contiguous_for_storage() -> None:
    model = tiny_tem()
    train_phase1(model, episodes(1, 8).obs, Phase1Config(epochs=1, batch_size=4), progress=False)
    assert all(p.is_contiguous() for p in model.parameters())


# -- phase I, phase II ----------------------------------------------------------------------


@pytest.mark.slow
def test_phase1_lowers_the_abstractor_loss() -> None:
    model = tiny_tem()
    cfg = Phase1Config(epochs=8, batch_size=16, lr=3e-3)
    h = train_phase1(model, episodes().obs, cfg, seed=1, progress=False)
    assert h.epochs[-1]["recon_mse"] < 0.5 * h.epochs[0]["recon_mse"]


@pytest.mark.slow
def test_phase1_trains_the_abstractor_and_not_the_predictor() -> None:
    model = tiny_tem()
    pred0, head0 = state(model.core.predictor), state(model.head)
    train_phase1(model, episodes(1).obs, Phase1Config(epochs=1, batch_size=8), progress=False)
    assert all(torch.equal(v, state(model.core.predictor)[k]) for k, v in pred0.items())
    assert not all(torch.equal(v, state(model.head)[k]) for k, v in head0.items())


@pytest.mark.slow
@pytest.mark.parametrize("unroll", [1, 3])
def test_phase2_keeps_the_abstractor_bit_identical_and_trains_the_predictor(unroll: int) -> None:
    model = tiny_tem()
    data = episodes()
    train_phase1(model, data.obs, Phase1Config(epochs=2, batch_size=16), progress=False)
    frozen = [model.head, model.core.encoder, model.core.decoder]
    before = [state(m) for m in frozen]
    pred0 = state(model.core.predictor)
    cfg = Phase2Config(epochs=2, batch_size=16, unroll=unroll, lr=3e-3)
    train_phase2(model, data, cfg, progress=False)
    for m, b in zip(frozen, before, strict=True):
        after = state(m)
        assert all(torch.equal(b[k], after[k]) for k in b)
    assert not all(torch.equal(v, state(model.core.predictor)[k]) for k, v in pred0.items())
    assert all(p.requires_grad for p in model.parameters())  # flags restored


@pytest.mark.slow
def test_phase2_lowers_the_prediction_loss() -> None:
    model = tiny_tem()
    data = episodes()
    train_phase1(model, data.obs, Phase1Config(epochs=8, batch_size=16, lr=3e-3), progress=False)
    h = train_phase2(
        model, data, Phase2Config(epochs=8, batch_size=16, lr=3e-3, unroll=2), progress=False
    )
    assert h.epochs[-1]["loss"] < h.epochs[0]["loss"]


@pytest.mark.slow
def test_training_is_deterministic_for_a_seed() -> None:
    data = episodes(2)
    runs = []
    for seed in (5, 5, 6):
        model = tiny_tem()
        h = train_phase1(model, data.obs, Phase1Config(epochs=2, batch_size=8), seed=seed,
                         progress=False)  # fmt: skip
        runs.append((h.steps, state(model)))
    assert runs[0][0] == runs[1][0]
    assert all(torch.equal(v, runs[1][1][k]) for k, v in runs[0][1].items())
    assert runs[0][0] != runs[2][0]


# -- the Oh baseline ------------------------------------------------------------------------


def test_oh_multistep_feeds_its_own_predictions_back() -> None:
    torch.manual_seed(0)
    model = OhModel.build(TINY_OH, 3, SIZE)
    x = torch.rand(2, 3, SIZE, SIZE)
    a = torch.tensor([[0, 1, 2], [2, 1, 0]])
    out = model.multistep(x, a)
    first = model.step(x, a[:, 0])
    torch.testing.assert_close(out[:, 1], model.step(first, a[:, 1]))
    torch.testing.assert_close(out[:, 2], model.step(out[:, 1], a[:, 2]))


def test_oh_rollout_feeds_back_quantised_predictions() -> None:
    torch.manual_seed(0)
    model = OhModel.build(TINY_OH, 3, SIZE)
    x = torch.rand(1, 3, SIZE, SIZE)
    a = torch.tensor([[0, 2]])
    with torch.no_grad():
        out = model.rollout(x, a)
        first = quantize(model.step(x, a[:, 0]))
        torch.testing.assert_close(out[:, 1], quantize(model.step(first, a[:, 1])))


@pytest.mark.slow
def test_oh_curriculum_runs_every_stage_and_lowers_the_loss() -> None:
    torch.manual_seed(0)
    model = OhModel.build(TINY_OH, 3, SIZE)
    hs = train_oh(model, episodes(), TINY_OH, progress=False)
    assert [h.desc for h in hs] == ["oh 1-step", "oh 3-step"]
    assert hs[0].epochs[-1]["loss"] < hs[0].epochs[0]["loss"]


@pytest.mark.slow
def test_finetune_continues_from_the_given_model_with_the_finetune_stages() -> None:
    torch.manual_seed(0)
    model = OhModel.build(TINY_OH, 3, SIZE)
    train_oh(model, episodes(seed=1), TINY_OH, progress=False)
    before = state(model)
    stages = [CurriculumStage(steps=2, epochs=1, lr=1e-3, batch_size=8)]
    hs = finetune(model, episodes(seed=2), stages, progress=False)
    assert [h.desc for h in hs] == ["oh finetune 2-step"]
    assert not all(torch.equal(v, state(model)[k]) for k, v in before.items())


@pytest.mark.slow
def test_a_small_finetune_budget_cycles_its_data_for_as_many_updates_as_a_large_one() -> None:
    torch.manual_seed(0)
    model = OhModel.build(TINY_OH, 3, SIZE)
    small = episodes(n_episodes=1, length=6)
    stages = [CurriculumStage(steps=1, epochs=2, lr=1e-3, batch_size=8)]
    plain = finetune(model, small, stages, progress=False)[0]
    matched = finetune(model, small, stages, progress=False, samples_per_epoch=40)[0]
    assert plain.samples == 2 * 6
    assert matched.samples == 2 * 40 and len(matched.steps) == 2 * 5


# -- windows of consecutive transitions -----------------------------------------------------


def test_windows_never_cross_an_episode_boundary() -> None:
    data = episodes(n_episodes=3, length=5)
    w = windows_from_transitions(data, 3)
    assert len(w) == 3 * (5 - 3 + 1)
    starts = w.index[:, 0]
    assert all(int(s) % 5 <= 2 for s in starts)
    for row, acts in zip(w.index, w.actions, strict=True):
        s = int(row[0])
        assert acts.tolist() == data.actions[s : s + 3].tolist()
        np.testing.assert_array_equal(w.pool[row[1]].numpy(), data.next_obs[s])
        np.testing.assert_array_equal(w.pool[row[3]].numpy(), data.next_obs[s + 2])


def test_windows_use_the_episode_index_when_the_dataset_has_one() -> None:
    data = episodes(n_episodes=1, length=6)
    data.meta = {"episode": np.array([0, 0, 0, 1, 1, 1])}
    assert len(windows_from_transitions(data, 2)) == 4  # 5 by frame equality alone
    with pytest.raises(DatasetError):
        windows_from_transitions(data, 4)


def test_windows_longer_than_any_episode_are_refused() -> None:
    with pytest.raises(DatasetError, match="consecutive"):
        windows_from_transitions(episodes(n_episodes=2, length=3), 4)


def test_windows_from_trajectories_cover_every_start() -> None:
    frames = np.arange(2 * 5 * 2 * 2 * 3, dtype=np.uint8).reshape(2, 5, 2, 2, 3)
    actions = np.array([[0, 1, 2, 0], [1, 1, 1, 2]])
    w = windows_from_trajectories(frames, actions, 2)
    assert len(w) == 2 * 3
    np.testing.assert_array_equal(w.pool[w.index[4]].numpy(), frames[1, 1:4])
    assert w.actions[4].tolist() == [1, 1]


# -- the model, training, baseline and evaluation sections of the protocol ------------------

section_keys = st.sampled_from(
    [
        "latent_dim", "head_channels", "core_channels", "predictor_hidden", "predictor_factors",
        "phase1", "phase2", "epochs", "batch_size", "lr", "schedule", "kl_weight", "free_nats",
        "beta", "unroll", "channels", "kernels", "hidden", "factors", "curriculum", "finetune",
        "steps", "strips", "strip_steps", "dynamics", "state_dim", "unroll_max", "feed",
        "context", "noise", "pixel_feedback", "history",
    ]
)  # fmt: skip
section_values = st.recursive(
    st.one_of(
        st.none(), st.booleans(), st.integers(-3, 3000), st.floats(allow_nan=True),
        st.sampled_from(
            ["onecycle", "constant", "pixel", "latent", "x", "markov", "recurrent", "own",
             "teacher"]
        ),
    ),
    lambda kids: st.one_of(
        st.lists(kids, max_size=4), st.dictionaries(section_keys, kids, max_size=5)
    ),
    max_leaves=20,
)  # fmt: skip


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(["model", "training", "baseline", "evaluation", "device"]), section_values)
def test_any_model_training_baseline_or_evaluation_section_loads_or_names_its_error(
    section: str, value: object
) -> None:
    try:
        p = protocol_from_mapping({"name": "t", "sequence": [{"name": "s"}], section: value}, "f.y")
    except ProtocolError as exc:
        assert str(exc).startswith("f.y: ")
    else:
        assert p.to_dict()[section] is not None


def test_baseline_kernels_must_be_even_and_one_per_layer() -> None:
    base = {"name": "t", "sequence": [{"name": "s"}]}
    with pytest.raises(ProtocolError, match=r"baseline.*kernels"):
        protocol_from_mapping({**base, "baseline": {"channels": [4, 4], "kernels": [4]}}, "f")
    with pytest.raises(ProtocolError, match=r"kernels\[0\]: expected an even size"):
        protocol_from_mapping({**base, "baseline": {"channels": [4], "kernels": [5]}}, "f")


def test_shipped_protocols_build_both_models() -> None:
    for name in ("paper", "quick", "quick-markov"):
        p = load_protocol(ROOT / "protocols" / f"{name}.yaml")
        tem = TEM.build(p.model, 3, p.data.frame_size)
        assert tem.parameter_split()["head"] <= 0.1 * tem.parameter_split()["total"]
        OhModel.build(p.baseline, 3, p.data.frame_size)
    paper = load_protocol(ROOT / "protocols" / "paper.yaml").baseline
    assert (paper.channels, paper.kernels, paper.factors) == ([64, 128, 128, 128], [8, 6, 6, 4],
                                                               2048)  # fmt: skip
    assert [s.steps for s in paper.curriculum] == [1, 3, 5]


# -- phase II for long rollouts ------------------------------------------------------------


def _paper_phase2_loss(model: TEM, windows, latents, beta: float, idx: torch.Tensor):
    """Phase II's loss as the paper's recipe writes it (eq. 5-7, k latent steps)."""
    w, a = windows.index[idx], windows.actions[idx]
    k = windows.steps
    z = latents[w[:, 0]]
    latent, raw = 0.0, 0.0
    for j in range(1, k + 1):
        z = model.step_latent(z, a[:, j - 1])
        latent = latent + (z - latents[w[:, j]]).pow(2).sum(dim=1).mean()
        if j in {1, k}:
            o = windows.frames(idx, j)
            raw = raw + (model.decode(z) - o).pow(2).flatten(1).sum(dim=1).mean()
    return latent / k + beta * raw / len({1, k})


def test_phase2_defaults_compute_the_papers_loss_exactly() -> None:
    from tem_continual.training.phases import encode_frames, phase2_loss_fn

    model = tiny_tem()
    windows = windows_from_transitions(episodes(), 3)
    latents = encode_frames(model, windows.pool)
    cfg = Phase2Config(unroll=3, beta=0.1)
    idx = torch.arange(0, 40, 3)
    with torch.no_grad():
        got, _ = phase2_loss_fn(model, windows, latents, cfg)(idx)
        want = _paper_phase2_loss(model, windows, latents, 0.1, idx)
    assert torch.equal(got, want)


@pytest.mark.parametrize(
    "changes",
    [
        {"feed": "teacher", "unroll": 4},
        {"noise": 0.1, "unroll": 2},
        {"pixel_feedback": True, "unroll": 3},
        {"unroll": 1, "unroll_max": 4},
    ],
)
def test_a_recurrent_core_trains_on_long_unrolls_with_the_abstractor_frozen(changes) -> None:
    torch.manual_seed(0)
    model = TEM.build(
        ModelConfig(**{**TINY_TEM.__dict__, "dynamics": "recurrent", "state_dim": 16}), 3, SIZE
    )
    data = episodes()
    train_phase1(model, data.obs, Phase1Config(epochs=1, batch_size=16), progress=False)
    frozen = [model.head, model.core.encoder, model.core.decoder]
    before = [state(m) for m in frozen]
    pred0 = state(model.core.predictor)
    cfg = Phase2Config(epochs=2, batch_size=16, lr=3e-3, **changes)
    train_phase2(model, data, cfg, progress=False, context=3)
    for m, b in zip(frozen, before, strict=True):
        assert all(torch.equal(b[k], v) for k, v in state(m).items())
    assert not all(torch.equal(v, state(model.core.predictor)[k]) for k, v in pred0.items())


def test_the_unroll_schedule_grows_from_short_to_long_then_holds() -> None:
    from tem_continual.training.phases import unroll_schedule

    length = unroll_schedule(Phase2Config(unroll=2, unroll_max=10), total_updates=100)
    got = [length(u) for u in range(100)]
    assert got[0] == 2 and got[25] == 6 and got[50:] == [10] * 50
    assert got == sorted(got)
    assert {unroll_schedule(Phase2Config(unroll=3), 100)(u) for u in range(100)} == {3}


def test_teacher_and_own_feeds_differ_and_agree_on_one_step() -> None:
    from tem_continual.training.phases import encode_frames, phase2_loss_fn

    model = tiny_tem()
    for p in model.core.predictor.parameters():
        torch.nn.init.normal_(p, std=0.2)
    idx = torch.arange(16)
    losses = {}
    for k in (1, 3):
        windows = windows_from_transitions(episodes(), k)
        latents = encode_frames(model, windows.pool)
        for feed in ("own", "teacher"):
            fn = phase2_loss_fn(model, windows, latents, Phase2Config(unroll=k, feed=feed))
            with torch.no_grad():
                losses[(k, feed)] = float(fn(idx)[0])
    assert losses[(1, "own")] == losses[(1, "teacher")]
    assert losses[(3, "own")] != losses[(3, "teacher")]


def test_cached_latents_of_the_wrong_length_are_refused() -> None:
    model = tiny_tem()
    with pytest.raises(DatasetError, match="cached latents"):
        train_phase2(
            model, episodes(), Phase2Config(epochs=1), progress=False, latents=torch.zeros(3, 8)
        )


def test_the_oh_baseline_trains_with_a_history_of_four_frames() -> None:
    torch.manual_seed(0)
    cfg = BaselineConfig(**{**TINY_OH.__dict__, "history": 4})
    model = OhModel.build(cfg, 3, SIZE)
    hs = train_oh(model, episodes(), cfg, progress=False)
    assert hs[0].epochs[-1]["loss"] < hs[0].epochs[0]["loss"]


@pytest.mark.slow
def test_source_training_benchmark_puts_the_trivial_predictors_beside_tem(tmp_path: Path) -> None:
    """benchmarks/source_training.py ends with one JSON line whose ratios are TEM's MSE over the
    mean image's and copy-last's on the same frames; --references-only trains nothing."""
    import json
    import subprocess
    import sys

    root = Path(__file__).parents[1]
    cmd = [sys.executable, str(root / "benchmarks" / "source_training.py")]
    cmd += [str(root / "tests" / "protocols" / "tiny_run.yaml"), "--quiet", "--threads", "1"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=root)
    assert done.returncode == 0, done.stderr[-2000:]
    line = json.loads(done.stdout.strip().splitlines()[-1])
    assert line["benchmark"] == "source_training" and line["tem_source_s"] > 0
    refs, mine = line["references"], line["source"]
    for name in ("mean_image", "copy_last"):
        want = mine["mean_kstep"] / refs[name]["mean_kstep"]
        assert line["ratios"][name]["mean_kstep"] == pytest.approx(want, abs=2e-3)
        assert set(line["ratios"][name]) == {"k1", "mean_kstep"}  # the tiny horizon is 4
    only = subprocess.run([*cmd, "--references-only"], capture_output=True, text=True, timeout=300)
    assert only.returncode == 0, only.stderr[-2000:]
    again = json.loads(only.stdout.strip().splitlines()[-1])
    assert again["references"] == refs and "source" not in again
    strip = tmp_path / "strips" / "oh.png"
    oh = subprocess.run(
        [*cmd, "--model", "oh", "--history", "2", "--context", "2", "--strip", str(strip)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert oh.returncode == 0, oh.stderr[-2000:]
    line = json.loads(oh.stdout.strip().splitlines()[-1])
    assert (line["model"], line["history"], line["context"]) == ("oh", 2, 2)
    assert "dynamics" not in line and set(line["ratios"]) == {"mean_image", "copy_last"}
    assert strip.stat().st_size > 0
    bad = subprocess.run([*cmd, "--history", "0"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "--history must be >= 1" in bad.stderr


@pytest.mark.slow
def test_source_training_rescores_a_saved_pose_core_with_other_hypotheses(tmp_path: Path) -> None:
    """--load with --hypotheses scores the same weights with another number of localisations
    (how a pose core is used, not what it learnt); a flag it learnt from is refused."""
    import json
    import subprocess
    import sys

    root = Path(__file__).parents[1]
    saved = tmp_path / "pose.safetensors"
    cmd = [sys.executable, str(root / "benchmarks" / "source_training.py")]
    cmd += [str(root / "tests" / "protocols" / "tiny_run.yaml"), "--quiet", "--threads", "1"]
    cmd += ["--dynamics", "pose", "--context", "2"]

    def run(*extra: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([*cmd, *extra], capture_output=True, text=True, timeout=300)

    trained = run("--save", str(saved))
    assert trained.returncode == 0, trained.stderr[-2000:]
    first = json.loads(trained.stdout.strip().splitlines()[-1])
    assert first["hypotheses"] == 1
    same = json.loads(run("--load", str(saved)).stdout.strip().splitlines()[-1])
    assert same["source"] == first["source"] and same["loaded"] == str(saved)
    three = run("--load", str(saved), "--hypotheses", "3")
    assert three.returncode == 0, three.stderr[-2000:]
    assert json.loads(three.stdout.strip().splitlines()[-1])["hypotheses"] == 3
    other = run("--load", str(saved), "--phase2-epochs", "1", "--transitions", "48")
    assert other.returncode != 0 and "is not the protocol's with these flags" in other.stderr
    bad = run("--hypotheses", "0")
    assert bad.returncode == 2 and "--hypotheses must be >= 1" in bad.stderr


def test_training_trajectories_for_the_fit_check_are_cut_from_whole_episodes() -> None:
    """benchmarks/source_quality.py --score-train scores a cell on the starts of its D_T's own
    exploring episodes: each cut is consecutive frames of one episode, none crosses a spawn."""
    import importlib.util

    from tem_continual.data.datasets import Transitions

    root = Path(__file__).parents[1]
    spec = importlib.util.spec_from_file_location("sq", root / "benchmarks" / "source_quality.py")
    assert spec is not None and spec.loader is not None
    sq = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(sq)
    # three episodes of 5, 8 and 7 transitions; frame value = its index along the D_T's frames
    lengths, frames, actions = [5, 8, 7], [], []
    value = 0
    for n in lengths:
        frames.append(torch.arange(value, value + n + 1))
        actions.append(torch.arange(value, value + n) % 3)
        value += n + 1
    obs = torch.cat([f[:-1] for f in frames]).to(torch.uint8)
    nxt = torch.cat([f[1:] for f in frames]).to(torch.uint8)
    image = lambda v: v.view(-1, 1, 1, 1).expand(-1, 2, 2, 3).contiguous()  # noqa: E731
    data = Transitions(image(obs), torch.cat(actions), image(nxt), torch.zeros(len(obs), 3))
    got_frames, got_actions = sq.train_trajectories(data, 2, 6)
    assert got_frames.shape == (2, 7, 2, 2, 3) and got_actions.shape == (2, 6)
    # the 5-step episode is too short; the cuts are the starts of the other two
    assert got_frames[:, :, 0, 0, 0].tolist() == [list(range(6, 13)), list(range(15, 22))]
    assert got_actions.tolist() == [[v % 3 for v in range(6, 12)], [v % 3 for v in range(15, 21)]]
    with pytest.raises(SystemExit, match="fewer than 3 episodes of 6 steps"):
        sq.train_trajectories(data, 3, 6)


@pytest.mark.slow
def test_the_pose_oracle_benchmark_scores_true_poses_through_the_ablations_abstractor(
    tmp_path: Path,
) -> None:
    """benchmarks/pose_oracle.py on source_quality.py's abstractor: a JSON line whose ratios
    are its MSE over the mean image's, on the test frames and on D_T's cuts."""
    import json
    import subprocess
    import sys

    root = Path(__file__).parents[1]
    tiny = str(root / "tests" / "protocols" / "tiny_run.yaml")
    grid = ["--horizon", "4", "--test", "2", "--align", "2", "--transitions", "64"]
    made = subprocess.run(
        [sys.executable, str(root / "benchmarks" / "source_quality.py"), tiny, *grid,
         "--seeds", "0", "--dynamics", "markov", "--context", "1", "--training", "own",
         "--unroll", "2", "--updates", "2", "--phase1-images", "64", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=300, cwd=root,
    )  # fmt: skip
    assert made.returncode == 0, made.stderr[-2000:]
    cmd = [sys.executable, str(root / "benchmarks" / "pose_oracle.py"), tiny, *grid]
    cmd += ["--abstractors", str(tmp_path / "abstractors"), "--updates", "20", "--width", "16"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=root)
    assert done.returncode == 0, done.stderr[-2000:]
    line = json.loads(done.stdout.strip().splitlines()[-1])
    (row,) = line["rows"]
    assert row["test_over_mean_image"] == pytest.approx(
        row["test_mean_mse"] / line["mean_image_mse"]["test"]
    )
    assert row["cuts_mean_mse"] > 0 and row["ceiling_over_mean_image"] > 0
    missing = subprocess.run([*cmd, "--seeds", "3"], capture_output=True, text=True, timeout=300)
    assert missing.returncode != 0 and "T64-s3.safetensors: no abstractor" in missing.stderr


def test_throughput_benchmark_judges_every_slice_by_its_own_samples():
    """benchmarks/train_throughput.py samples the matmul rate around every slice of every phase,
    and its utilisation is the slices' FLOPs over their time at those rates."""
    import json
    import subprocess
    import sys

    root = Path(__file__).parents[1]
    cmd = [sys.executable, str(root / "benchmarks" / "train_throughput.py")]
    cmd += ["--protocol", str(root / "tests" / "protocols" / "tiny_run.yaml"), "--threads", "1"]
    cmd += ["--seconds", "0.3", "--slices", "2", "--matmul-repeats", "1"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=root)
    assert done.returncode == 0, done.stderr[-2000:]
    line = json.loads(done.stdout.strip().splitlines()[-1])
    phases = line["utilisation_per_phase"]
    assert set(phases) == {"phase1", "phase2", "phase2_recurrent", "oh"}
    assert line["slices"] == 2 and len(line["matmul_gflops_samples"]) == 1 + 2 * len(phases)
    assert line["utilisation"] > 0 and 0 <= line["slice_ratio_spread"] < 1
    # the whole-run figure lies between the phases' own
    assert min(phases.values()) - 1e-3 <= line["utilisation"] <= max(phases.values()) + 1e-3
