"""The adaptation sweep: rows per (target, method, budget), through Ray as through serial, over
several seeds, resumed from what it kept, and the ``auto`` table chosen from the mean over seeds."""

from __future__ import annotations

import json
import statistics
from pathlib import Path

import pytest
import torch

from tem_continual import load_protocol
from tem_continual.errors import TemContinualError
from tem_continual.evaluation.records import to_json
from tem_continual.executor import RayExecutor
from tem_continual.sweep import (
    AdaptationSweep,
    SweepPlan,
    auto_table,
    best_per_budget,
    has_row,
    sweep_seeds,
)
from tem_continual.training.adapt import auto_choices

pytestmark = pytest.mark.slow
TINY = Path(__file__).parent / "protocols" / "tiny_run.yaml"
PLAN = SweepPlan(["target1"], [0, 16], ["paper", "colour", "dynamics"], {"target1"})


def _rows(rows) -> list[dict]:
    out = []
    for r in rows:
        data = to_json(r)
        data.pop("seconds")
        out.append(data)
    return out


def _serial(root: Path, seeds: tuple[int, ...] = (0,), executor=None, phase="all"):
    """The sweep with this process at one thread, as inside a Ray task of num_cpus=1 (the
    claim is bit-identity; the source is trained here, in the driver, whatever the executor)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return sweep_seeds(
            load_protocol(TINY), PLAN, root / "out", str(root / "store"), seeds=seeds,
            executor=executor, progress=False, log=lambda _: None, phase=phase,
        )  # fmt: skip
    finally:
        torch.set_num_threads(threads)


def test_a_sweep_over_two_seeds_tags_its_rows_and_auto_chooses_by_their_mean(
    tmp_path: Path,
) -> None:
    rows = _serial(tmp_path, (0, 1))
    assert sorted((r.seed, r.method, r.budget) for r in rows) == sorted(
        (s, m, b) for s in (0, 1) for m, b in (("paper", 0), ("colour", 0), ("dynamics", 16))
    )
    assert all(r.tem_source_unchanged and r.oh_full is not None for r in rows)
    for seed in (0, 1):  # each seed is a run of its own, kept in its own folder
        kept = json.loads((tmp_path / "out" / f"seed-{seed}" / "rows.json").read_text())
        assert {r["seed"] for r in kept} == {seed}
        assert (tmp_path / "out" / f"seed-{seed}" / "data_efficiency.png").stat().st_size > 0
    # different seeds give different heads
    by_seed = {r.seed: r.tem.mean_kstep for r in rows if r.method == "colour"}
    assert by_seed[0] != by_seed[1]

    table = auto_table(rows, "tiny_run", "test", "test")
    assert table["seeds"] == [0, 1]
    path = tmp_path / "auto.json"
    path.write_text(json.dumps(table))
    mean = {
        m: statistics.fmean(r.to_oh_full() for r in rows if r.method == m)
        for m in ("paper", "colour")
    }
    assert auto_choices(path)[0] == (min(mean, key=mean.get), "full")
    assert auto_choices(path)[16] == ("dynamics", "full")

    best = best_per_budget(rows)["0"]["target1"]
    values = [r.tem.mean_kstep for r in rows if r.method == best["method"] and r.budget == 0]
    assert best["seeds"] == [0, 1]
    assert best["mean_kstep"] == round(statistics.fmean(values), 6)
    assert best["std"] == round(statistics.stdev(values), 6)


def test_a_sweep_resumes_from_its_rows_and_trains_nothing_again(tmp_path: Path) -> None:
    first = _serial(tmp_path)
    kept = sorted((tmp_path / "out").glob("rows/*.json")) + sorted(
        (tmp_path / "out").glob("oh/*.safetensors")
    )
    assert len(kept) == 4  # three rows, one Oh model fine-tuned on 16
    stamps = {p: p.stat().st_mtime_ns for p in kept}
    again = _serial(tmp_path)
    assert _rows(again) == _rows(first)
    assert {p: p.stat().st_mtime_ns for p in kept} == stamps


def test_a_sweep_in_phases_gives_the_rows_of_one_go(tmp_path: Path) -> None:
    """--phase tem, then oh (which trains the oh_full references too), then assemble."""
    whole = _serial(tmp_path / "whole")
    tem = _serial(tmp_path / "split", phase="tem")  # the heads, no references yet
    assert len(tem) == 3 and all(r.oh_full is None for r in tem)
    _serial(tmp_path / "split", phase="oh")
    assert _rows(_serial(tmp_path / "split", phase="assemble")) == _rows(whole)


def test_zero_interaction_methods_have_rows_at_budget_zero_only() -> None:
    for method in ("paper", "colour", "adversarial", "zero-shot", "colour:maps"):
        assert has_row(method, 0) and not has_row(method, 10), method
    for method in ("dynamics", "dynamics:colour"):
        assert has_row(method, 10) and not has_row(method, 0), method


def test_a_sweep_through_ray_gives_the_serial_rows(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    serial = _serial(tmp_path / "serial")
    with RayExecutor(workers=2, progress=False) as ray_executor:
        through_ray = _serial(tmp_path / "ray", executor=ray_executor)
    assert _rows(through_ray) == _rows(serial)
    assert len(list((tmp_path / "ray" / "out" / "rows").glob("*.json"))) == 3
    assert (tmp_path / "ray" / "out" / "rows.json").exists()


def test_a_sweep_elsewhere_needs_a_context(tmp_path: Path) -> None:
    class Elsewhere:
        name = "ray"

    from tem_continual.family import EnvironmentFamily
    from tem_continual.runner import ContinualRunner
    from tem_continual.store import HeadStore
    from tem_continual.trainers import OhTrainer, TEMTrainer

    p = load_protocol(TINY)
    with HeadStore(tmp_path / "s", create=True) as store:
        runner = ContinualRunner(
            p, store, EnvironmentFamily(p, progress=False), TEMTrainer(p, progress=False),
            OhTrainer(p, progress=False), tmp_path / "run",
        )  # fmt: skip
        with pytest.raises(TemContinualError, match="RunContext"):
            AdaptationSweep(runner, tmp_path / "out", executor=Elsewhere())
