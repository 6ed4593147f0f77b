"""Algorithm 2 end to end: the report, the store round trip, resuming, and forgetting."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tem_continual import HeadStore, load_protocol
from tem_continual.cli import main
from tem_continual.evaluation.continual import score
from tem_continual.evaluation.metrics import MeanImage
from tem_continual.family import EnvironmentFamily
from tem_continual.models import TEM
from tem_continual.protocol import protocol_from_mapping
from tem_continual.trainers import OhTrainer, TEMTrainer

pytestmark = pytest.mark.slow  # every test here runs Algorithm 2 for real, most in a subprocess

HERE = Path(__file__).parent
TINY = HERE / "protocols" / "tiny_run.yaml"


def _without_seconds(report: dict) -> dict:
    return {k: v for k, v in report.items() if k != "seconds"}


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    root = tmp_path_factory.mktemp("run")
    store, out = root / "store", root / "out"
    result = CliRunner().invoke(
        main, ["run", str(TINY), "--store", str(store), "--out", str(out), "--quiet"]
    )
    assert result.exit_code == 0, result.output
    return store, out, json.loads((out / "report.json").read_text())


def test_report_has_the_documented_schema(finished_run) -> None:
    _, out, report = finished_run
    envs = ["source", "target1"]
    assert report["protocol"] == "tiny_run" and report["envs"] == envs
    for model in ("tem", "finetuned"):
        m = report["one_step"][model]
        assert len(m) == 2 and m[0][1] is None and all(isinstance(v, float) for v in m[1])
    horizons = {"source": 4, "target1": 3}
    for key in ("tem", "finetuned", "oh_full", "oh_unadapted", "copy_last", "mean_image"):
        for env in envs:
            assert len(report["kstep"][key][env]) == horizons[env]
    # the mean image is the mean of the environment's own D_T frames, on its test frames
    family = EnvironmentFamily(load_protocol(TINY), progress=False)
    for env in envs:
        test = family.test(env)
        mean = score(MeanImage(family.transitions(env).obs), test.frames, test.actions)
        assert report["kstep"]["mean_image"][env] == mean.kstep
    assert set(report["forgetting"]["tem"]) == set(envs)
    assert set(report["alignment"]["target1"]) >= {"latent", "translation", "retrieval"}
    assert report["heads"]["target1"]["version"] == 1
    assert 0 < report["heads"]["target1"]["params"] < report["core_params"]
    assert report["seconds"]["tem_source"] > 0
    md = (out / "report.md").read_text()
    for fig in (
        "continual.png",
        "transfer-target1.png",
        "trajectories-source.png",
        "alignment-target1.png",
        "source-source.png",
    ):
        assert fig in md and (out / "figures" / fig).stat().st_size > 0
    tem, refs = np.array(report["kstep"]["tem"]["source"]), report["kstep"]
    below = [int((tem < np.array(refs[r]["source"])).sum()) for r in ("copy_last", "mean_image")]
    assert f"copy-last at {below[0]} of 4 steps" in md and f"mean image at {below[1]} of 4" in md


def test_adaptation_benchmark_shares_a_run_and_adds_the_data_efficiency_curve(
    finished_run, tmp_path: Path
) -> None:
    import shutil

    store, out, _ = finished_run
    run = tmp_path / "run"
    shutil.copytree(out, run)
    bench = Path(__file__).parents[1] / "benchmarks" / "adaptation.py"
    args = [sys.executable, str(bench), str(TINY), "--store", str(store), "--run", str(run)]
    args += ["--out", str(tmp_path / "bench"), "--budgets", "0,8", "--quiet"]
    args += ["--methods", "colour,dynamics:colour"]
    done = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    figures = json.loads(done.stdout.strip().splitlines()[-1])
    assert set(figures["best"]) == {"0", "8"} and figures["tem_source_unchanged"] is True
    report = json.loads((run / "report.json").read_text())
    curve = report["data_efficiency"]["target1"]
    assert set(curve["tem"]) == {"colour", "dynamics:colour"}
    assert set(curve["oh_finetuned"]) == {"8"} and curve["oh_source_after"]["8"] > 0
    assert "## Data efficiency" in (run / "report.md").read_text()
    assert (run / "figures" / "data_efficiency.png").stat().st_size > 0
    rows = sorted(p.name for p in (tmp_path / "bench" / "rows").iterdir())
    assert rows == ["target1-colour-0.json", "target1-dynamics_colour-8.json"]
    assert (tmp_path / "bench" / "strips" / "target1-colour-0.png").stat().st_size > 0


def test_tem_forgets_nothing_and_its_predictions_stay_bit_identical(finished_run) -> None:
    _, _, report = finished_run
    assert report["forgetting"]["tem"] == {"source": 0.0, "target1": 0.0}
    assert all(report["bit_identical"]["tem"].values())


def test_stored_environments_are_listed_and_load_by_name(finished_run, monkeypatch) -> None:
    store, _, _ = finished_run
    result = CliRunner().invoke(main, ["ls", "--store", str(store), "--json"])
    assert result.exit_code == 0, result.output
    assert {e["name"] for e in json.loads(result.output)} >= {"source", "target1"}
    monkeypatch.setenv("TEM_CONTINUAL_STORE", str(store))
    model = HeadStore.load("target1")
    assert isinstance(model, TEM) and not model.training
    obs = np.zeros((32, 32, 3), dtype=np.uint8)
    assert model.predict(obs, [0, 1, 2]).shape == (3, 32, 32, 3)


def test_a_run_killed_mid_way_resumes_to_the_same_report(finished_run, tmp_path: Path) -> None:
    _, _, expected = finished_run
    store, out = tmp_path / "store", tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "tem_continual.cli",
        "run",
        str(TINY),
        "--store",
        str(store),
        "--out",
        str(out),
        "--quiet",
    ]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not (out / "baseline" / "finetuned-0.safetensors").exists():
        assert proc.poll() is None, "the run ended before it could be interrupted"
        assert time.monotonic() < deadline
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "report.json").exists()
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    resumed = json.loads((out / "report.json").read_text())
    assert _without_seconds(resumed) == _without_seconds(expected)
    assert HeadStore(store).versions("target1") == [1], "a resumed step must not add a version"


def test_another_seed_gives_another_report(finished_run, tmp_path: Path) -> None:
    """Same protocol, same report (the resume test above); another ``seed:``, other numbers."""
    _, _, expected = finished_run
    other = tmp_path / "seed1.yaml"
    other.write_text(TINY.read_text().replace("seed: 0", "seed: 1"))
    store, out = tmp_path / "store", tmp_path / "out"
    args = ["run", str(other), "--store", str(store), "--out", str(out), "--quiet"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    report = json.loads((out / "report.json").read_text())
    assert report["envs"] == expected["envs"]
    for model in ("tem", "finetuned", "oh_full", "copy_last"):
        assert report["kstep"][model] != expected["kstep"][model], model
    assert report["forgetting"]["tem"] == {"source": 0.0, "target1": 0.0}


def test_a_pose_core_runs_algorithm_2_with_context_and_forgets_nothing(tmp_path: Path) -> None:
    """The whole run on a pose core (model.dynamics: pose, 4 context frames): it trains on the
    source's recorded poses, is stored with its map, adapts a head and forgets nothing."""
    raw = yaml.safe_load(TINY.read_text())
    raw["model"].update(dynamics="pose", pose_map=64, pose_candidates=8)
    raw["evaluation"]["context"] = 4
    f = tmp_path / "pose.yaml"
    f.write_text(yaml.safe_dump(raw))
    store, out = tmp_path / "store", tmp_path / "out"
    result = CliRunner().invoke(
        main, ["run", str(f), "--store", str(store), "--out", str(out), "--quiet"]
    )
    assert result.exit_code == 0, result.output
    report = json.loads((out / "report.json").read_text())
    assert report["forgetting"]["tem"] == {"source": 0.0, "target1": 0.0}
    assert all(report["bit_identical"]["tem"].values())
    loaded = HeadStore(store).load("target1")
    assert loaded.arch.model.dynamics == "pose"
    assert loaded.core.predictor.map_z.shape == (64, 8) and bool(loaded.core.predictor.mapped)
    # the error budget of a stored target: its last stage is what the run scored there (a pose
    # core's frames do not depend on re-encoding, so the latent unroll gives the pixel one's)
    root = Path(__file__).parents[1]
    cmd = [sys.executable, str(root / "benchmarks" / "pose_error_budget.py"), str(f)]
    cmd += ["--store", str(store), "--env", "target1", "--hypotheses", "1", "--threads", "1"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=root)
    assert done.returncode == 0, done.stderr[-2000:]
    budget = json.loads(done.stdout.strip().splitlines()[-1])
    scored = report["transfer"]["target1"]["mean_kstep"]["tem"]
    assert abs(budget["stages"]["localised_h1"]["mse"] - scored) <= 1e-6 + 1e-4 * scored
    two = [*cmd[:3], str(out), *cmd[3:]]  # a train folder and a store: which one is meant?
    both = subprocess.run(two, capture_output=True, text=True, timeout=300, cwd=root)
    assert both.returncode == 2 and "not both" in both.stderr
    # cross-look localisation on the same store: the source as its own control, then target1
    cross = [sys.executable, str(root / "benchmarks" / "cross_look.py"), str(f)]
    done = subprocess.run(
        [*cross, "--store", str(store), "--map", "32"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=root,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    line = json.loads(done.stdout.strip().splitlines()[-1])
    assert list(line["rows"]) == ["source", "target1"] and line["map"] == 32
    matchers = {"latent", "pixels", "grey", "edges", "chance", "own look"}
    assert set(line["rows"]["target1"]) == matchers
    assert line["heads"]["target1"]["version"] == 1
    missing = subprocess.run(
        [*cross, "--store", str(tmp_path / "none")],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=root,
    )
    assert missing.returncode != 0 and "error:" in missing.stderr


def test_several_seeds_give_a_report_per_seed_and_their_mean_and_std(
    finished_run, tmp_path: Path
) -> None:
    _, _, seed0 = finished_run
    multi = tmp_path / "seeds.yaml"
    multi.write_text(TINY.read_text().replace("seed: 0", "seed: 0\nseeds: [0, 1]"))
    store, out = tmp_path / "store", tmp_path / "out"
    args = ["run", str(multi), "--store", str(store), "--out", str(out), "--quiet"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    per_seed = {s: json.loads((out / f"seed-{s}" / "report.json").read_text()) for s in (0, 1)}
    assert _without_seconds(per_seed[0]) == _without_seconds(seed0), "seed 0 is the plain run"
    summary = json.loads((out / "report.json").read_text())
    assert summary["seeds"] == [0, 1] and summary["envs"] == ["source", "target1"]
    tem = summary["transfer"]["target1"]["tem"]
    values = [per_seed[s]["transfer"]["target1"]["mean_kstep"]["tem"] for s in (0, 1)]
    assert tem["per_seed"] == values
    assert tem["mean"] == pytest.approx(np.mean(values))
    assert tem["std"] == pytest.approx(np.std(values, ddof=1))
    assert summary["forgetting"]["tem"]["target1"]["mean"] == 0.0
    assert all(summary["bit_identical"].values())
    assert len(summary["kstep"]["tem"]["source"]) == 4
    md = (out / "report.md").read_text()
    assert "±" in md and (out / "figures" / "kstep-target1.png").stat().st_size > 0


def test_a_one_seed_list_runs_that_seed(tmp_path: Path) -> None:
    """``seeds: [1]`` (no ``seed:``) is the run of seed 1, not of the default seed 0."""
    reports = {}
    for name, text in (("plain", "seed: 1"), ("listed", "seeds: [1]")):
        f = tmp_path / f"{name}.yaml"
        f.write_text(TINY.read_text().replace("seed: 0", text))
        out = tmp_path / name
        args = ["run", str(f), "--store", str(tmp_path / f"s-{name}"), "--out", str(out)]
        result = CliRunner().invoke(main, [*args, "--quiet"])
        assert result.exit_code == 0, result.output
        reports[name] = _without_seconds(json.loads((out / "report.json").read_text()))
    assert reports["listed"] == reports["plain"]


def test_an_unusable_output_folder_fails_before_the_store_is_made(tmp_path: Path) -> None:
    (tmp_path / "afile").write_text("not a folder")
    store = tmp_path / "store"
    args = ["run", str(TINY), "--store", str(store), "--out", str(tmp_path / "afile" / "run")]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 2, result.output
    assert "--out" in result.output and "is a file, not a folder" in result.output
    assert "Traceback" not in result.output and not store.exists()


def test_duplicate_seeds_are_refused() -> None:
    from tem_continual.errors import ProtocolError

    raw = yaml.safe_load(TINY.read_text()) | {"seeds": [0, 1, 0]}
    with pytest.raises(ProtocolError, match=r"seeds\[2\]: duplicate seed 0"):
        protocol_from_mapping(raw, "dup.yaml")


def test_an_output_folder_of_another_protocol_is_refused(finished_run, tmp_path: Path) -> None:
    store, out, _ = finished_run
    other = tmp_path / "other.yaml"
    other.write_text(TINY.read_text().replace("seed: 0", "seed: 1"))
    result = CliRunner().invoke(main, ["run", str(other), "--store", str(store), "--out", str(out)])
    assert result.exit_code == 1
    assert "different protocol settings" in result.output


def test_the_finetuned_baseline_forgets_the_source() -> None:
    """A case built to show forgetting: the Oh model trained on the source, then fine-tuned on a
    target whose walls are all white under full light; its one-step error on the source rises."""
    raw = load_protocol(TINY).to_dict()
    white = {
        t: "PWHITE"
        for t in (
            "BIGBRIK1",
            "BIGDOOR2",
            "CEIL4_2",
            "CRATE2",
            "COMP01",
            "TLITE6_1",
            "FLOOR1_6",
            "SILVER2",
            "SFALL2",
        )
    }
    raw["sequence"] = [
        {"name": "source"},
        {"name": "white", "appearance": {"textures": white, "light": 255}},
    ]
    raw["baseline"].update(channels=[16, 32], hidden=64, factors=64)
    raw["baseline"]["curriculum"] = [
        {"steps": 1, "epochs": 8, "lr": 1e-3, "batch_size": 16, "schedule": "onecycle"}
    ]
    keep = ("name", "seed", "sequence", "data", "model", "training", "baseline", "adapt")
    p = protocol_from_mapping({k: raw[k] for k in keep}, "built")
    family = EnvironmentFamily(p, progress=False)
    trainer = OhTrainer(p, progress=False)
    test = family.test("source")
    oh = trainer.train(family.transitions("source"), seed=1)
    before = score(oh, test.frames, test.actions).one_step
    trainer.finetune(oh, family.transitions("white"), seed=2)
    after = score(oh, test.frames, test.actions).one_step
    assert after > 1.5 * before, (before, after)


def test_predict_recreates_a_stored_environment_and_draws_a_strip(finished_run, tmp_path) -> None:
    store, _, _ = finished_run
    png = tmp_path / "strip.png"
    args = ["predict", "target1", "--store", str(store), "--steps", "3", "--out", str(png)]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "target1 v1" in result.output and png.stat().st_size > 0
    missing = CliRunner().invoke(
        main, ["predict", "nope", "--store", str(store), "--out", str(png)]
    )
    assert missing.exit_code == 1 and "source, target1" in missing.output


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    env=st.text(max_size=20),
    version=st.one_of(st.none(), st.integers(-3, 5).map(str), st.text(max_size=4)),
    steps=st.one_of(st.none(), st.integers(-2, 4).map(str), st.text(max_size=3)),
)
def test_any_predict_options_either_work_or_fail_with_a_message(
    finished_run, env, version, steps
) -> None:
    store, _, _ = finished_run
    args = ["predict", env, "--store", str(store), "--out", str(store.parent / "p.png")]
    if version is not None:
        args += ["--version", version]
    if steps is not None:
        args += ["--steps", steps]
    result = CliRunner().invoke(main, args)
    assert result.exit_code in (0, 1, 2), result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    if result.exit_code:
        assert result.output.strip(), "a failure must say why"


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(text=st.text(max_size=120))
def test_run_with_any_protocol_text_starts_or_fails_with_a_message(tmp_path_factory, text) -> None:
    folder = tmp_path_factory.mktemp("fuzz")
    f = folder / "p.yaml"
    f.write_text(text, encoding="utf-8")
    result = CliRunner().invoke(
        main, ["run", str(f), "--store", str(folder / "s"), "--out", str(folder / "o"), "--quiet"]
    )
    # Random text is never a complete valid protocol with a sequence, so it must be refused.
    assert result.exit_code == 1, result.output
    assert result.output.startswith("error: ") and str(f) in result.output
    assert not (folder / "s").exists() or not any((folder / "s").rglob("*.safetensors"))


def test_an_auto_run_is_keyed_by_the_method_auto_resolves_to() -> None:
    """A head stored under `auto` must not be found again once the table picks another method."""
    import dataclasses

    from tem_continual.runner import run_key
    from tem_continual.training.adapt import resolve

    p = load_protocol(Path(__file__).parent / "protocols" / "tiny_run.yaml")
    auto = p.with_changes(adapt=dataclasses.replace(p.adapt, method="auto"))
    chosen = resolve(auto.adapt)
    assert run_key(auto) == run_key(p.with_changes(adapt=chosen))
    other = "paper" if chosen.method != "paper" else "colour"
    assert run_key(auto) != run_key(p.with_changes(adapt=dataclasses.replace(chosen, method=other)))


def test_a_run_folder_resumed_with_another_store_is_refused(finished_run, tmp_path: Path) -> None:
    """Its step records name heads of the store it was made with: with another store the
    report would give one store's scores beside the other's models."""
    import shutil

    _, out, _ = finished_run
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    other = tmp_path / "other-store"
    args = ["run", str(TINY), "--store", str(other), "--out", str(copy), "--quiet"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "step-0.json: names source v1, which this store cannot give" in result.output
    assert (copy / "report.json").read_text() == (out / "report.json").read_text()


def test_a_several_seeds_folder_and_a_single_run_folder_are_not_mixed(
    finished_run, tmp_path: Path
) -> None:
    import dataclasses

    from tem_continual.errors import TemContinualError
    from tem_continual.runner import RunState, claim_seeds_folder, run_key

    _, single, _ = finished_run
    p = load_protocol(TINY)
    with pytest.raises(TemContinualError, match=r"holds a single run \(run\.json\)"):
        claim_seeds_folder(single, p, (0, 1))
    multi = tmp_path / "multi"
    claim_seeds_folder(multi, p, (0, 1))
    claim_seeds_folder(multi, p, (0, 1))  # the same run again: resumed
    with pytest.raises(TemContinualError, match=r"holds a run of seeds \[0, 1\]"):
        claim_seeds_folder(multi, p, (0, 2))
    changed = p.with_changes(evaluation=dataclasses.replace(p.evaluation, unroll="latent"))
    with pytest.raises(TemContinualError, match="other settings or seeds"):
        claim_seeds_folder(multi, changed, (0, 1))
    with pytest.raises(TemContinualError, match=r"holds a run of several seeds \(seeds\.json\)"):
        RunState(multi, run_key(p), p.name)


def test_each_retest_keeps_its_record_and_runs_pinned_like_a_task(tmp_path: Path) -> None:
    """A failing re-test loses only its own step; pinned serial pieces (the executor's bit-
    identity with Ray) include the re-tests, which ran at the process's thread count."""
    import torch

    from tem_continual.errors import TemContinualError
    from tem_continual.executor import SerialExecutor
    from tem_continual.runner import ContinualRunner

    p = load_protocol(TINY)
    threads: dict[int, int] = {}
    original = ContinualRunner.score_step

    def retest(self, i, steps):
        threads[i] = torch.get_num_threads()
        if i == 1:
            raise TemContinualError("injected: step 1's re-test fails")
        return original(self, i, steps)

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        runner = ContinualRunner(
            p,
            HeadStore(tmp_path / "store", create=True),
            EnvironmentFamily(p, progress=False),
            TEMTrainer(p, progress=False),
            OhTrainer(p, progress=False),
            tmp_path / "out",
            executor=SerialExecutor(pin_threads=True, progress=False),
        )
        runner.score_step = retest.__get__(runner)
        with pytest.raises(TemContinualError, match="injected"):
            runner.run()
    finally:
        torch.set_num_threads(before)
    assert threads == {0: 1, 1: 1}
    assert (tmp_path / "out" / "steps" / "step-0.json").exists()
    assert not (tmp_path / "out" / "steps" / "step-1.json").exists()


def test_the_run_key_of_a_recorded_run_stays_the_same() -> None:
    """A run key changes only when what decides the stored heads and steps does: this is the
    key the paper-scale family run recorded (docs/results.md section 12). A new protocol key
    that decides nothing stored must leave it alone (settings_hash's ``omit``)."""
    from tem_continual import load_protocol
    from tem_continual.runner import run_key

    p = load_protocol(Path(__file__).resolve().parents[1] / "protocols" / "family.yaml")
    assert run_key(p) == "f4e34fd2093ebe8fc5f871d126d56344d342d5d87ae8a45c03c84c1c0c55ce9f"
