"""``tem-continual train``: trains both models on one environment; writes curves, strip, JSON."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from tem_continual.cli import main
from tem_continual.models import TEM, OhModel, checkpoint
from tem_continual.seeds import seed_for

SIZE = 16
TINY = {
    "name": "tiny",
    "sequence": [{"name": "source"}, {"name": "other"}],
    "data": {"transitions": 48, "test_trajectories": 2, "horizon": 4, "target_horizon": 3,
             "frame_size": SIZE},
    "model": {"latent_dim": 8, "head_channels": 8, "core_channels": [16], "predictor_hidden": 32,
              "predictor_factors": 32},
    "training": {"phase1": {"epochs": 1, "batch_size": 16},
                 "phase2": {"epochs": 1, "batch_size": 16, "unroll": 2}},
    "baseline": {"channels": [8, 8], "kernels": [4, 4], "hidden": 32, "factors": 32,
                 "curriculum": [{"steps": 1, "epochs": 1, "lr": 0.001, "batch_size": 16},
                                {"steps": 2, "epochs": 1, "lr": 0.001, "batch_size": 16}]},
    "evaluation": {"strips": 2, "strip_steps": 3},
}  # fmt: skip


@pytest.fixture
def fake_data(monkeypatch: pytest.MonkeyPatch) -> list[tuple]:
    """Real ViZDoom datasets, with every dataset request the command makes recorded."""
    import tem_continual.family as family

    calls: list[tuple] = []
    real_transitions = family.load_or_collect_transitions
    real_trajectories = family.load_or_collect_trajectories

    def load_or_collect_transitions(spec, count, seed, explore, **kw):
        calls.append(("transitions", spec.name, count, seed))
        return real_transitions(spec, count, seed, explore, **kw)

    def load_or_collect_trajectories(spec, n, horizon, seed, explore, **kw):
        calls.append(("trajectories", spec.name, n, horizon, seed))
        return real_trajectories(spec, n, horizon, seed, explore, **kw)

    monkeypatch.setattr(family, "load_or_collect_transitions", load_or_collect_transitions)
    monkeypatch.setattr(family, "load_or_collect_trajectories", load_or_collect_trajectories)
    return calls


def _protocol(tmp_path: Path) -> Path:
    f = tmp_path / "tiny.yaml"
    f.write_text(yaml.safe_dump(TINY))
    return f


@pytest.mark.slow
def test_train_writes_curves_strip_metrics_and_both_models(tmp_path: Path, fake_data) -> None:
    out = tmp_path / "out"
    result = CliRunner().invoke(main, ["train", str(_protocol(tmp_path)), "--out", str(out),
                                       "--quiet"])  # fmt: skip
    assert result.exit_code == 0, result.output
    for name in ("metrics.json", "curves.png", "strip.png", "tem.safetensors", "oh.safetensors"):
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["models"]) == {"tem", "tem_latent", "oh", "copy_last_frame", "mean_image"}
    assert len(metrics["models"]["oh"]["k_step"]["mse"]) == 4
    assert metrics["c1_tem_over_oh"] > 0 and metrics["environment"] == "source"
    assert "C1 ratio" in result.output
    assert fake_data[0][:2] == ("transitions", "source")
    assert fake_data[1][0] == "trajectories" and fake_data[1][3] == 4
    obs = np.zeros((SIZE, SIZE, 3), np.uint8)
    oh = checkpoint.load(out / "oh.safetensors", OhModel)
    assert oh.predict(obs, [0, 1]).shape == (2, SIZE, SIZE, 3)


@pytest.mark.slow
def test_reuse_loads_the_models_and_keeps_their_training_times(tmp_path, fake_data) -> None:
    out = tmp_path / "r"
    base = ["train", str(_protocol(tmp_path)), "--out", str(out), "--quiet"]
    assert CliRunner().invoke(main, [*base, "--models", "tem"]).exit_code == 0
    first = json.loads((out / "metrics.json").read_text())
    result = CliRunner().invoke(main, [*base, "--reuse"])
    assert result.exit_code == 0, result.output
    assert "reusing" in result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["wall_seconds"]["tem_phase1_s"] == first["wall_seconds"]["tem_phase1_s"]
    assert "oh_s" in metrics["wall_seconds"] and "c1_tem_over_oh" in metrics
    # --reuse with another protocol's sizes, or the same sizes but other training settings (it
    # used to score such a TEM as this one's), refuses the model, naming file and setting
    for section, key, value, says in (
        ("model", "latent_dim", 4, "model.latent_dim: 8 there, 4"),
        ("training", "phase1", {"epochs": 7, "batch_size": 16}, "training.phase1.epochs: "),
    ):
        other = json.loads(json.dumps(TINY))
        other[section][key] = value
        f = tmp_path / f"other-{section}.yaml"
        f.write_text(yaml.safe_dump(other))
        args = ["train", str(f), "--out", str(out), "--quiet", "--reuse"]
        refused = CliRunner().invoke(main, args)
        assert refused.exit_code == 1 and "Traceback" not in refused.output
        assert f"tem.safetensors: trained for other settings ({says}" in refused.output
    (out / "metrics.json").write_text("{}")
    unknown = CliRunner().invoke(main, [*base, "--reuse"])
    assert unknown.exit_code == 1 and "no record of the settings" in unknown.output
    (out / "metrics.json").write_text("[]")
    broken = CliRunner().invoke(main, [*base, "--reuse"])
    assert broken.exit_code == 1 and "metrics.json: not the metrics train writes" in broken.output


def test_a_bad_out_or_texture_fails_before_any_collection(tmp_path, fake_data) -> None:
    (tmp_path / "afile").write_text("x")
    bad_out = ["train", str(_protocol(tmp_path)), "--out", str(tmp_path / "afile" / "o")]
    result = CliRunner().invoke(main, bad_out)
    assert result.exit_code == 2 and "is a file, not a folder" in result.output
    wrong = json.loads(json.dumps(TINY))
    wrong["sequence"][1]["appearance"] = {"textures": {"BIGBRIK1": "NOSUCHTEX"}}
    f = tmp_path / "wrong.yaml"
    f.write_text(yaml.safe_dump(wrong))
    result = CliRunner().invoke(main, ["train", str(f), "--out", str(tmp_path / "o")])
    assert result.exit_code == 1 and "sequence[1] ('other')" in result.output
    assert fake_data == []  # nothing collected


@pytest.mark.slow
def test_train_on_a_named_target_with_one_model_uses_that_horizon(tmp_path, fake_data) -> None:
    out = tmp_path / "o"
    args = ["train", str(_protocol(tmp_path)), "--env", "other", "--models", "tem", "--out",
            str(out), "--quiet"]  # fmt: skip
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["horizon"] == 3 and "oh" not in metrics["models"]
    explore = seed_for("explore", 0, env=1)  # the runner's stream for sequence position 1
    assert fake_data[0] == ("transitions", "other", 48, explore)


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_train_runs_on_real_vizdoom_frames(tmp_path: Path) -> None:
    pytest.importorskip("vizdoom")
    out = tmp_path / "real"
    cache = tmp_path / "cache"
    args = ["train", str(_protocol(tmp_path)), "--out", str(out), "--cache", str(cache),
            "--quiet"]  # fmt: skip
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    copy_last = metrics["models"]["copy_last_frame"]["one_step"]["mse"]
    assert 0.0 < copy_last < 1.0  # real frames change from step to step
    assert list(cache.rglob("*.safetensors"))


def test_train_with_an_unknown_environment_is_a_one_line_error(tmp_path, fake_data) -> None:
    result = CliRunner().invoke(main, ["train", str(_protocol(tmp_path)), "--env", "nope"])
    assert result.exit_code == 1
    assert "no environment 'nope'" in result.output


def test_train_with_context_and_a_recurrent_core_collects_longer_tests_and_prints_the_table(
    tmp_path: Path, fake_data
) -> None:
    import copy

    cfg = copy.deepcopy(TINY)
    cfg["model"].update(dynamics="recurrent", state_dim=16)
    cfg["evaluation"]["context"] = 3
    cfg["baseline"]["history"] = 2
    cfg["device"] = "cpu"
    f = tmp_path / "ctx.yaml"
    f.write_text(yaml.safe_dump(cfg))
    out = tmp_path / "ctx"
    result = CliRunner().invoke(main, ["train", str(f), "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    assert fake_data[1][0] == "trajectories" and fake_data[1][3] == 4 + 3 - 1
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["horizon"] == 4 and metrics["context"] == 3 and metrics["device"] == "cpu"
    assert {r["k"] for r in metrics["kstep_table"]} == {1}
    assert "per step k" in result.output and "/copy" in result.output
    assert checkpoint.load(out / "tem.safetensors", TEM).arch.model.dynamics == "recurrent"


def test_train_on_cuda_where_there_is_none_is_a_one_line_error(tmp_path, fake_data) -> None:
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    result = CliRunner().invoke(main, ["train", str(_protocol(tmp_path)), "--device", "cuda"])
    assert result.exit_code == 1
    assert "error: device: 'cuda' was asked for" in result.output
    assert "Traceback" not in result.output


@pytest.mark.slow
def test_reuse_rescores_a_pose_core_with_other_candidates_only(tmp_path, fake_data) -> None:
    """pose_candidates and pose_hypotheses decide how a pose core localises, not what it
    learnt: --reuse scores the same weights with other values; a setting it learnt from
    (pose_map) is refused."""
    pose = json.loads(json.dumps(TINY))
    pose["model"].update(dynamics="pose", pose_map=40)
    pose["evaluation"]["context"] = 2
    out = tmp_path / "pose"

    def train(changes: dict, *extra: str):
        d = json.loads(json.dumps(pose))
        d["model"].update(changes)
        f = tmp_path / "pose.yaml"
        f.write_text(yaml.safe_dump(d))
        args = ["train", str(f), "--out", str(out), "--quiet", "--models", "tem", *extra]
        return CliRunner().invoke(main, args)

    assert train({}).exit_code == 0
    metrics = json.loads((out / "metrics.json").read_text())["models"]
    first = metrics["tem"]["k_step"]["mse"]
    # the error budget's last stage is the core's own prediction, as train scored it
    root = Path(__file__).parents[1]
    cmd = [sys.executable, str(root / "benchmarks" / "pose_error_budget.py")]
    cmd += [str(tmp_path / "pose.yaml"), str(out), "--hypotheses", "1", "2", "--threads", "1"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=root)
    assert done.returncode == 0, done.stderr[-2000:]
    budget = json.loads(done.stdout.strip().splitlines()[-1])
    assert list(budget["stages"]) == ["reconstruction", "render", "move", "localised_h1",
                                      "localised_h2"]  # fmt: skip
    own = np.mean(metrics["tem_latent"]["k_step"]["mse"])
    assert abs(budget["stages"]["localised_h1"]["mse"] - own) <= 1e-6 + 1e-4 * own
    assert 0 <= budget["lost_where_the_wrong_path_scores_better"] <= budget["lost"] <= 2
    again = train({"pose_candidates": 1}, "--reuse")
    assert again.exit_code == 0, again.output
    assert "reusing" in again.output
    one = json.loads((out / "metrics.json").read_text())["models"]["tem"]["k_step"]["mse"]
    assert one != first  # one candidate per context frame localises differently
    # 40 map frames near the start hold one hypothesis, so the scores need not move here;
    # tests/test_pose.py shows what H > 1 predicts
    mixed = train({"pose_hypotheses": 3}, "--reuse")
    assert mixed.exit_code == 0 and "reusing" in mixed.output, mixed.output
    refused = train({"pose_map": 20}, "--reuse")
    assert refused.exit_code == 1 and "model.pose_map: 40 there, 20" in refused.output
