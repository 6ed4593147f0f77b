"""Evaluation: the error normalisation, PSNR/SSIM, the trivial predictors, the K-step unroll."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tem_continual.errors import TemContinualError
from tem_continual.evaluation import CopyLastFrame, MeanImage, evaluate, k_step_errors
from tem_continual.evaluation.metrics import (
    kstep_markdown,
    kstep_table,
    mse_per_frame,
    one_step_errors,
    psnr_per_frame,
    ssim_per_frame,
)
from tem_continual.evaluation.plots import error_curves_png, trajectory_strip_png
from tem_continual.models import TEM
from tem_continual.models.base import EnvironmentModel
from tem_continual.protocol import ModelConfig

S = 16


class Brighten(EnvironmentModel):
    """Adds 10 grey levels to whatever frame it is given: the next frame is its input + 10."""

    n_actions = 3
    frame_size = S

    def rollout(self, x, actions, unroll="pixel", past=None) -> torch.Tensor:
        x = x[:, -1] if x.dim() == 5 else x
        frames = []
        for _ in range(actions.shape[1]):
            x = x + 10 / 255
            frames.append(x)
        return torch.stack(frames, dim=1)


def flat(value: int, *shape: int) -> np.ndarray:
    return np.full((*shape, S, S, 3), value, np.uint8)


def test_mse_is_per_pixel_with_pixels_in_0_1() -> None:
    assert float(mse_per_frame(flat(255, 1), flat(0, 1))[0]) == pytest.approx(1.0)
    half = flat(0, 1)
    half[0, :, : S // 2] = 255  # half the pixels off by 1
    assert float(mse_per_frame(half, flat(0, 1))[0]) == pytest.approx(0.5)


def test_psnr_is_ten_log10_of_one_over_the_mse() -> None:
    pred, truth = flat(0, 1), flat(0, 1)
    pred[0, :, :1] = 255  # one column of S off by 1: mse = 1/S
    expected = 10 * np.log10(S)
    assert float(psnr_per_frame(pred, truth)[0]) == pytest.approx(expected)


def test_ssim_is_one_for_identical_frames_and_matches_the_formula_for_flat_ones() -> None:
    rng = np.random.default_rng(0)
    x = rng.integers(0, 256, (1, S, S, 3), dtype=np.uint8)
    assert float(ssim_per_frame(x, x)[0]) == pytest.approx(1.0)
    a, b = 100 / 255, 200 / 255
    c1 = 0.01**2
    expected = (2 * a * b + c1) / (a * a + b * b + c1)  # no variance: contrast term is 1
    assert float(ssim_per_frame(flat(100, 1), flat(200, 1))[0]) == pytest.approx(expected)


def test_copy_last_frame_repeats_the_input_for_every_step() -> None:
    obs = np.random.default_rng(0).integers(0, 256, (2, S, S, 3), dtype=np.uint8)
    out = CopyLastFrame().predict(obs, np.zeros((2, 4), np.int64))
    assert out.shape == (2, 4, S, S, 3)
    np.testing.assert_array_equal(out[:, 3], obs)


def test_mean_image_predicts_the_mean_training_image() -> None:
    train = np.stack([flat(10, 1)[0], flat(30, 1)[0]])
    out = MeanImage(train).predict(flat(200, 1)[0], [0, 1, 2])
    assert out.shape == (3, S, S, 3) and (out == 20).all()


def test_k_step_error_feeds_the_models_predictions_back_not_the_ground_truth() -> None:
    # Ground truth stays at o_0. Fed its own predictions, Brighten drifts 10 levels per step,
    # so its error grows as (10 k / 255)^2; fed ground truth it would stay at (10 / 255)^2.
    frames = flat(50, 1, 6)
    actions = np.zeros((1, 5), np.int64)
    errors = k_step_errors(Brighten(), frames, actions)["mse"]
    assert errors == pytest.approx([(10 * k / 255) ** 2 for k in range(1, 6)])


def test_k_step_error_of_copy_last_is_the_drift_from_o_0() -> None:
    frames = np.stack([flat(10 * t, 1)[0] for t in range(4)])[None]
    errors = k_step_errors(CopyLastFrame(), frames, np.zeros((1, 3), np.int64))["mse"]
    assert errors == pytest.approx([(10 * k / 255) ** 2 for k in range(1, 4)])


def test_trajectories_of_the_wrong_shape_are_refused() -> None:
    with pytest.raises(TemContinualError, match="trajectories"):
        k_step_errors(CopyLastFrame(), flat(0, 1, 3), np.zeros((1, 3), np.int64))


def test_one_step_error_scores_each_transition() -> None:
    obs = flat(0, 3)
    nxt = flat(0, 3)
    nxt[1] = 255
    scores = one_step_errors(CopyLastFrame(), obs, np.zeros(3, np.int64), nxt)
    assert scores["mse"] == pytest.approx(1 / 3)


def test_the_unroll_is_an_argument_and_the_model_keeps_no_mode() -> None:
    torch.manual_seed(0)
    model = TEM.build(ModelConfig(latent_dim=4, head_channels=4, core_channels=[8]), 3, S)
    assert not hasattr(model, "unroll")
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (2, 5, S, S, 3), dtype=np.uint8)
    actions = rng.integers(0, 3, (2, 4))
    pixel = k_step_errors(model, frames, actions, "pixel")
    latent = k_step_errors(model, frames, actions, "latent")
    assert pixel["mse"][0] == latent["mse"][0]  # same first step, then the unrolls differ
    assert pixel["mse"][1:] != latent["mse"][1:]
    with pytest.raises(TemContinualError, match="unroll"):
        model.predict(frames[0, 0], [0], unroll="sideways")


def test_copy_last_uses_the_last_context_frame() -> None:
    frames = np.stack([flat(10 * t, 1)[0] for t in range(6)])[None]  # o_t is all 10 t
    actions = np.zeros((1, 5), np.int64)
    got = k_step_errors(CopyLastFrame(), frames, actions, context=3)
    assert len(got["mse"]) == 3  # 5 steps, 3 context frames: 3 predictions
    # the prediction is o_2 (20), the truths are 30, 40, 50
    assert got["mse"] == pytest.approx([(10 / 255) ** 2, (20 / 255) ** 2, (30 / 255) ** 2])


def test_trajectories_too_short_for_the_context_are_refused_with_a_message() -> None:
    frames = np.zeros((1, 4, S, S, 3), np.uint8)
    with pytest.raises(TemContinualError, match=r"too short for evaluation\.context 4"):
        k_step_errors(CopyLastFrame(), frames, np.zeros((1, 3), np.int64), context=4)


def test_kstep_table_gives_mse_psnr_ssim_and_both_ratios_at_the_chosen_steps() -> None:
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (2, 13, S, S, 3), dtype=np.uint8)
    actions = rng.integers(0, 3, (2, 12))
    result = evaluate({"brighten": (Brighten(), "pixel")}, frames, actions, frames[:, 0])
    rows = kstep_table(result["models"], ks=(1, 10, 30))
    mine = [r for r in rows if r["model"] == "brighten"]
    assert [r["k"] for r in mine] == [1, 10]  # k = 30 is past the horizon
    m = result["models"]["brighten"]["k_step"]
    c = result["models"]["copy_last_frame"]["k_step"]
    assert mine[1]["mse"] == m["mse"][9] and mine[1]["psnr"] == m["psnr"][9]
    assert mine[1]["to_copy_last"] == pytest.approx(m["mse"][9] / c["mse"][9])
    assert result["ratios"]["brighten"]["mse_to_copy_last"][9] == pytest.approx(
        mine[1]["to_copy_last"]
    )
    assert "brighten" in kstep_markdown(rows)


def test_evaluate_scores_models_and_both_trivial_predictors_as_plain_json() -> None:
    torch.manual_seed(0)
    model = TEM.build(ModelConfig(latent_dim=4, head_channels=4, core_channels=[8]), 3, S)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (3, 5, S, S, 3), dtype=np.uint8)
    actions = rng.integers(0, 3, (3, 4))
    result = evaluate(
        {"tem": (model, "pixel"), "tem_latent": (model, "latent"),
         "brighten": (Brighten(), "pixel")},
        frames, actions, frames[:, 0],
    )  # fmt: skip
    assert set(result["models"]) == {"tem", "tem_latent", "brighten", "copy_last_frame",
                                     "mean_image"}  # fmt: skip
    assert len(result["models"]["tem"]["k_step"]["mse"]) == 4
    assert result["horizon"] == 4 and result["trajectories"] == 3
    assert set(result["ratios"]) == {"tem", "tem_latent", "brighten"}
    json.dumps(result)  # plain floats and lists only


def test_plots_write_png_files(tmp_path) -> None:
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (2, 5, S, S, 3), dtype=np.uint8)
    actions = rng.integers(0, 3, (2, 4))
    scores = evaluate({"brighten": (Brighten(), "pixel")}, frames, actions, frames[:, 0])
    curves = error_curves_png(scores, tmp_path / "curves.png")
    preds = {"brighten": Brighten().predict(frames[:, 0], actions)}
    strip = trajectory_strip_png(frames, preds, tmp_path / "strip.png", steps=3)
    for path in (curves, strip):
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_data_efficiency_band_counts_each_oh_model_once_per_seed() -> None:
    """Every method's row of a (seed, budget) carries the same fine-tuned Oh model: the band is
    a std over seeds, not over copies of them; a report's curve takes one seed's rows."""
    from tem_continual.evaluation.efficiency import oh_points, summarise
    from tem_continual.evaluation.records import Alignment, Curve, OhCurve, SweepRow

    def row(method: str, seed: int, oh: float) -> SweepRow:
        return SweepRow(
            target="t", method=method, budget=10, tem=Curve(0.1, 0.2, 0.3), seed=seed,
            alignment=Alignment(0, 1, 0, 1, 0, 1, 0), seconds=0.0, tem_source_unchanged=True,
            oh_finetuned=OhCurve(0.1, oh, 0.3),
        )  # fmt: skip

    rows = [row(m, s, 0.5 + s) for s in (0, 1) for m in ("dynamics", "dynamics:colour", "x")]
    points = oh_points(rows)
    assert sorted((n, c.mean_kstep) for n, c in points) == [(10, 0.5), (10, 1.5)]
    with pytest.raises(TemContinualError, match=r"rows of seeds \[0, 1\]"):
        summarise(rows)
    assert summarise(rows[:3])["t"].oh_finetuned == {"10": 0.5}


def test_a_null_inside_a_free_form_mapping_survives_the_json_round_trip() -> None:
    """Record fields that are None are left out of the JSON; a None inside a free-form
    mapping (an appearance without a light) is kept, so from_json gives the record back."""
    from tem_continual.evaluation.records import UnseenLook, from_json, to_json

    look = UnseenLook(
        appearance={"textures": {}, "light": None}, method="zero-shot", kstep={"tem": [0.1]},
        mean_kstep={"tem": 0.1}, tem_to_copy_last=0.9, tem_to_oh_unadapted=0.8,
    )  # fmt: skip
    data = json.loads(json.dumps(to_json(look)))
    assert data["appearance"] == {"textures": {}, "light": None}
    assert from_json(UnseenLook, data, "look") == look


def _look(copy: float, unadapted: float, full: float | None):
    from tem_continual.evaluation.records import UnseenLook

    return UnseenLook(
        appearance={"light": 128},
        method="zero-shot",
        kstep={"tem": [0.01]},
        mean_kstep={"tem": 0.01},
        tem_to_copy_last=copy,
        tem_to_oh_unadapted=unadapted,
        tem_to_oh_full=full,
    )


def test_unseen_looks_over_seeds_are_per_seed_means_and_shares() -> None:
    from tem_continual.evaluation.multiseed import SeedSummary, unseen_over_looks
    from tem_continual.evaluation.records import from_json, to_json

    seed0 = {"unseen00": _look(0.5, 0.9, 1.0), "unseen01": _look(1.5, 1.1, 2.0)}
    seed1 = {"unseen00": _look(0.7, 0.8, 1.2), "unseen01": _look(0.9, 0.6, 1.3)}
    got = unseen_over_looks([seed0, seed1])
    assert got["tem_to_copy_last"].per_seed == pytest.approx([1.0, 0.8])
    assert got["below_copy_last"].per_seed == [0.5, 1.0]
    assert got["below_oh_unadapted"].per_seed == [0.5, 1.0]
    assert got["tem_to_oh_full"].per_seed == pytest.approx([1.5, 1.25])
    assert got["within_1.25_oh_full"].per_seed == [0.5, 0.5]
    assert got["below_copy_last"].mean == 0.75
    # a look of one seed without the from-scratch reference: no oh_full figures at all
    seed1["unseen01"] = _look(0.9, 0.6, None)
    assert "tem_to_oh_full" not in unseen_over_looks([seed0, seed1])
    assert unseen_over_looks([seed0, {}]) == {} and unseen_over_looks([]) == {}
    # a summary written before the unseen figures existed still loads
    empty: dict = {}
    old = SeedSummary("p", "m", [0], [], empty, empty, empty, empty, empty)
    data = to_json(old)
    del data["unseen"]
    assert from_json(SeedSummary, data, "report.json") == old
