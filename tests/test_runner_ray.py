"""Algorithm 2 through Ray: the independent pieces as Ray tasks give the serial report."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from tem_continual import load_protocol
from tem_continual.executor import RayExecutor, SerialExecutor
from tem_continual.family import EnvironmentFamily
from tem_continual.runner import ContinualRunner, RunContext
from tem_continual.store import HeadStore
from tem_continual.trainers import OhTrainer, TEMTrainer

pytestmark = pytest.mark.slow
TINY = Path(__file__).parent / "protocols" / "tiny_run.yaml"


def _run(root: Path, executor, progress: bool = False, p=None) -> tuple[dict, HeadStore]:
    p = p or load_protocol(TINY)
    store = HeadStore(root / "store", create=True)
    context = RunContext(p, str((root / "store").resolve()), None, str(root / "out"), progress)
    runner = ContinualRunner(
        p,
        store,
        EnvironmentFamily(p, progress=False),
        TEMTrainer(p, progress=False),
        OhTrainer(p, progress=False),
        root / "out",
        executor=executor,
        context=context,
    )
    runner.write_report(runner.run())
    report = json.loads((root / "out" / "report.json").read_text())
    report.pop("seconds")
    return report, store


def test_a_ray_run_writes_the_report_of_a_serial_run(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    # Serial pieces pinned to one thread, as each Ray task is: kernels may sum in another
    # order with another thread count, and the claim here is bit-identity.
    p = load_protocol(TINY)  # with an unseen look and its from-scratch Oh reference
    p = p.with_changes(
        evaluation=dataclasses.replace(p.evaluation, unseen_looks=1, unseen_oh_full=True)
    )
    serial, serial_store = _run(tmp_path / "serial", SerialExecutor(pin_threads=True), p=p)
    with RayExecutor(workers=2, progress=False) as ray_executor:
        through_ray, ray_store = _run(tmp_path / "ray", ray_executor, progress=True, p=p)
    assert through_ray == serial
    assert through_ray["unseen"]["unseen00"]["tem_to_oh_full"] > 0
    log = (tmp_path / "ray" / "out" / "tasks" / "unseen_reference-0.log").read_text()
    assert "--- unseen_reference-0: done" in log and "oh 1-step" in log
    # each task drew its progress into a log of its own (a task has no terminal)
    log = (tmp_path / "ray" / "out" / "tasks" / "adapt_target-1.log").read_text()
    assert log.startswith("--- adapt_target-1: host ") and "--- adapt_target-1: done" in log
    assert "oh 1-step" in log  # target1's oh_full, trained inside the task
    assert (tmp_path / "ray" / "out" / "tasks" / "retest_step-0.log").exists()
    assert not (tmp_path / "serial" / "out" / "tasks").exists()
    for env in ("source", "target1"):
        a = serial_store.load(env).head.state_dict()
        b = ray_store.load(env).head.state_dict()
        assert all(a[k].equal(b[k]) for k in a), env
    assert ray_store.verify() == []
    assert ray_store.versions("target1") == [1]


def test_a_serial_run_needs_no_context_but_another_executor_does(tmp_path: Path) -> None:
    p = load_protocol(TINY)

    class Elsewhere:
        name = "ray"

    from tem_continual.errors import TemContinualError

    with pytest.raises(TemContinualError, match="RunContext"):
        ContinualRunner(
            p,
            HeadStore(tmp_path / "s", create=True),
            EnvironmentFamily(p, progress=False),
            TEMTrainer(p, progress=False),
            OhTrainer(p, progress=False),
            tmp_path / "out",
            executor=Elsewhere(),
        )


def test_seeds_as_ray_tasks_give_the_serial_reports(tmp_path: Path) -> None:
    """``seeds:`` with --executor ray: each seed's whole run is one task (one thread), and
    every seed's report is the one a serial run at one thread writes."""
    pytest.importorskip("ray")
    import torch
    from click.testing import CliRunner

    from tem_continual.cli import main

    multi = tmp_path / "seeds.yaml"
    multi.write_text(TINY.read_text().replace("seed: 0", "seed: 0\nseeds: [0, 1]"))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as inside a task of num_cpus=1
    try:
        serial = CliRunner().invoke(
            main,
            [
                "run",
                str(multi),
                "--store",
                str(tmp_path / "s1"),
                "--out",
                str(tmp_path / "serial"),
                "--quiet",
            ],
        )
    finally:
        torch.set_num_threads(threads)
    assert serial.exit_code == 0, serial.output
    through_ray = CliRunner().invoke(
        main,
        [
            "run",
            str(multi),
            "--store",
            str(tmp_path / "s2"),
            "--out",
            str(tmp_path / "ray"),
            "--quiet",
            "--executor",
            "ray",
        ],
    )
    assert through_ray.exit_code == 0, through_ray.output
    versions = set()
    for seed in (0, 1):
        a = json.loads((tmp_path / "serial" / f"seed-{seed}" / "report.json").read_text())
        b = json.loads((tmp_path / "ray" / f"seed-{seed}" / "report.json").read_text())
        a.pop("seconds"), b.pop("seconds")
        # the seeds share one store and run at once, so which seed's heads are version 1 and
        # which version 2 depends on who saved first; everything else is the serial report
        heads_a, heads_b = a.pop("heads"), b.pop("heads")
        assert {e: h["params"] for e, h in heads_a.items()} == {
            e: h["params"] for e, h in heads_b.items()
        }
        versions |= {h["version"] for h in heads_b.values()}
        assert a == b, seed
    assert versions == {1, 2}
    summary = json.loads((tmp_path / "ray" / "report.json").read_text())
    assert summary["seeds"] == [0, 1]
    with HeadStore(tmp_path / "s2") as store:
        assert store.verify() == []


def test_a_store_named_by_url_in_the_environment_reaches_the_ray_workers(
    tmp_path: Path, monkeypatch
) -> None:
    """$TEM_CONTINUAL_STORE as a database URL (no --store): the tasks open that database, not
    a folder named after nothing."""
    pytest.importorskip("ray")
    from click.testing import CliRunner

    from tem_continual.cli import main

    url = f"sqlite:///{tmp_path / 'meta' / 'store.db'}"
    (tmp_path / "meta").mkdir()
    monkeypatch.setenv("TEM_CONTINUAL_STORE", url)
    monkeypatch.chdir(tmp_path)
    args = ["run", str(TINY), "--blobs", str(tmp_path / "blobs"), "--out", str(tmp_path / "out")]
    result = CliRunner().invoke(main, [*args, "--quiet", "--executor", "ray"])
    assert result.exit_code == 0, result.output
    assert not (tmp_path / "None").exists()
    with HeadStore(url, blob_dir=tmp_path / "blobs") as store:
        assert store.versions("target1") == [1] and store.verify() == []
