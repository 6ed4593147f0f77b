"""The executors: serial and Ray give the same results in input order; Ray is optional."""

from __future__ import annotations

import builtins
import os
import socket
import sys
from pathlib import Path

import click
import pytest
from click.testing import CliRunner
from executor_tasks import die, env, gpus_seen, refuse, threads, train_tiny
from hypothesis import given
from hypothesis import strategies as st

from tem_continual.cli.options import executor_options
from tem_continual.errors import StoreError, TemContinualError
from tem_continual.executor import (
    Executor,
    RayExecutor,
    SerialExecutor,
    gpu_share,
    make_executor,
)

TESTS = str(Path(__file__).parent)


def _square(x: int) -> int:
    return x * x


def test_serial_returns_results_in_input_order() -> None:
    ex = SerialExecutor(progress=False)
    assert isinstance(ex, Executor)
    assert ex.map(_square, [3, 1, 2], num_cpus=2) == [9, 1, 4]
    assert ex.map(_square, []) == []


def test_serial_pins_threads_only_when_asked_and_restores_them() -> None:
    import torch

    before = torch.get_num_threads()
    assert SerialExecutor(progress=False).map(threads, [0], num_cpus=1)[0]["torch"] == before
    pinned = SerialExecutor(pin_threads=True, progress=False).map(threads, [0], num_cpus=1)
    assert pinned == [{"torch": 1, "omp": "1"}]
    assert torch.get_num_threads() == before


def test_serial_passes_the_pieces_own_error_through() -> None:
    with pytest.raises(StoreError, match="piece 2: refused on purpose"):
        SerialExecutor(progress=False).map(refuse, [1, 2, 3])


@pytest.mark.parametrize("bad", [0, -1, "2"])
def test_bad_resources_are_refused(bad: object) -> None:
    with pytest.raises(TemContinualError, match="num_cpus"):
        SerialExecutor(progress=False).map(_square, [1], num_cpus=bad)  # type: ignore[arg-type]


@given(st.text(max_size=20), st.one_of(st.none(), st.text(max_size=20)))
def test_make_executor_builds_one_or_says_what_is_wrong(name: str, address: str | None) -> None:
    try:
        ex = make_executor(name, address, progress=False)
    except TemContinualError as exc:
        assert str(exc) and "\n" not in str(exc)
    else:
        assert ex.name == name
        assert name == "serial" or name == "ray"
        ex.close()


@pytest.fixture
def no_ray(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make ``import ray`` fail as it does where Ray is not installed."""
    real = builtins.__import__

    def fake(name: str, *args, **kwargs):
        if name == "ray" or name.startswith("ray."):
            raise ModuleNotFoundError("No module named 'ray'", name="ray")
        return real(name, *args, **kwargs)

    for mod in [m for m in sys.modules if m == "ray" or m.startswith("ray.")]:
        monkeypatch.delitem(sys.modules, mod)
    monkeypatch.setattr(builtins, "__import__", fake)


def test_ray_executor_without_ray_says_how_to_install_it(no_ray: None) -> None:
    with pytest.raises(TemContinualError, match=r"pip install 'tem-continual\[ray\]'"):
        make_executor("ray")
    assert make_executor("serial").map(_square, [2]) == [4]  # serial needs no Ray


@click.group()
def _cli() -> None:
    pass


@_cli.command("work")
@executor_options
@click.option("--quiet", is_flag=True)
def _work(executor: Executor, quiet: bool) -> None:
    click.echo(f"{executor.name} {executor.map(_square, [1, 2, 3])}")


def _invoke(*args: str):
    # The CLI group turns TemContinualError into one line; this stand-alone group does the same.
    try:
        return CliRunner().invoke(_cli, list(args), catch_exceptions=False)
    except TemContinualError as exc:
        return exc


def test_executor_options_default_to_serial() -> None:
    result = _invoke("work", "--quiet")
    assert result.exit_code == 0 and result.output == "serial [1, 4, 9]\n"


def test_executor_options_refuse_an_address_without_ray() -> None:
    err = _invoke("work", "--ray-address", "127.0.0.1:1")
    assert isinstance(err, TemContinualError) and "only used with --executor ray" in str(err)
    result = CliRunner().invoke(_cli, ["work", "--executor", "dask"])
    assert result.exit_code == 2 and "'dask' is not one of" in result.output


def test_executor_options_without_ray_say_how_to_install_it(no_ray: None) -> None:
    err = _invoke("work", "--executor", "ray")
    assert isinstance(err, TemContinualError) and "pip install" in str(err)


def test_ray_executor_refuses_an_address_nobody_answers_on() -> None:
    pytest.importorskip("ray")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nothing listens there
    with pytest.raises(TemContinualError, match=f"127.0.0.1:{port}: no Ray cluster answers"):
        RayExecutor(f"127.0.0.1:{port}", progress=False).map(_square, [1])
    with pytest.raises(TemContinualError, match="expected HOST:PORT"):
        RayExecutor("nowhere", progress=False).map(_square, [1])


# A local Ray cluster with 2 CPUs -------------------------------------------------------


@pytest.fixture(scope="module")
def ray_executor():
    pytest.importorskip("ray")
    import ray

    if ray.is_initialized():
        ray.shutdown()
    old = os.environ.get("PYTHONPATH")
    # The workers import the pieces from this folder; a local cluster inherits this env.
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (TESTS, old) if p)
    # One GPU declared, none present: Ray hands it out like a real one, torch never sees it.
    ex = RayExecutor(workers=2, gpus=1, progress=False)
    try:
        assert ex.cpus() == 2
        yield ex
    finally:
        ex.close()
        if old is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = old
    assert not ray.is_initialized()  # close shut the cluster it started down


@pytest.mark.slow
def test_ray_and_serial_train_bit_identical_models(ray_executor: RayExecutor) -> None:
    seeds = [3, 0, 2, 1]
    on_ray = ray_executor.map(train_tiny, seeds, num_cpus=1, name="train")
    serial = SerialExecutor(pin_threads=True, progress=False).map(train_tiny, seeds, num_cpus=1)
    assert on_ray == serial
    assert len(set(on_ray)) == len(seeds)  # in input order: each seed its own model


@pytest.mark.slow
def test_ray_tasks_pin_their_thread_count(ray_executor: RayExecutor) -> None:
    assert ray_executor.map(threads, [0, 1], num_cpus=1) == [{"torch": 1, "omp": "1"}] * 2
    assert ray_executor.map(threads, [0], num_cpus=2) == [{"torch": 2, "omp": "2"}]


@pytest.mark.slow
def test_gpu_work_reserves_a_share_of_the_clusters_gpus(ray_executor: RayExecutor) -> None:
    assert ray_executor.gpus_per_task("cpu") == 0
    share = ray_executor.gpus_per_task("auto")
    assert share == ray_executor.gpus_per_task("cuda") == 0.5  # 1 GPU over 2 CPU slots
    seen = ray_executor.map(gpus_seen, [0, 1], num_cpus=1, num_gpus=share)
    assert seen == [{"ids": [0], "visible": "0"}] * 2  # both tasks got the GPU, together
    with pytest.raises(TemContinualError, match="each task needs 2 GPU, the Ray cluster has 1"):
        ray_executor.map(gpus_seen, [0], num_gpus=2)


def test_serial_reserves_no_gpu_and_gpu_shares_never_overbook() -> None:
    assert SerialExecutor().gpus_per_task("cuda") == 0
    with pytest.raises(TemContinualError, match="'cuda' was asked for, but the Ray cluster has no"):
        gpu_share("cuda", 0, 16)
    with pytest.raises(TemContinualError, match="expected auto, cpu or cuda, got 'gpu'"):
        gpu_share("gpu", 1, 16)
    assert gpu_share("auto", 0, 16) == gpu_share("cpu", 8, 16) == 0
    assert gpu_share("cuda", 1, 16) == 0.0625
    assert gpu_share("auto", 8, 4) == 1.0  # one task never reserves more than one GPU
    with pytest.raises(TemContinualError, match="gpus=-1 must be an int >= 0"):
        RayExecutor(gpus=-1)


@given(st.integers(1, 64), st.integers(1, 512))
def test_gpu_shares_of_every_cpu_slot_fit_the_cluster(gpus: int, cpus: int) -> None:
    share = gpu_share("auto", gpus, cpus)
    assert 0 < share <= 1
    assert share * cpus <= gpus + 1e-9


@pytest.mark.slow
def test_ray_passes_the_pieces_own_error_through(ray_executor: RayExecutor) -> None:
    with pytest.raises(StoreError, match=r"^piece 2: refused on purpose$"):
        ray_executor.map(refuse, [1, 2, 3])
    with pytest.raises(TemContinualError, match="each task needs 3 CPU, the Ray cluster has 2"):
        ray_executor.map(_square, [1], num_cpus=3)
    assert ray_executor.map(refuse, [1, 3]) == [1, 3]


@pytest.mark.slow
def test_ray_tasks_see_the_env_vars_they_are_given(ray_executor: RayExecutor) -> None:
    ex = RayExecutor(env_vars={"TEM_CONTINUAL_X": "shared"}, progress=False)
    try:
        assert ex.map(env, ["TEM_CONTINUAL_X"]) == ["shared"]  # joins this process's cluster
    finally:
        ex.close()
    assert ray_executor.map(env, ["TEM_CONTINUAL_X"]) == [None]
    with pytest.raises(TemContinualError, match="env_vars must map str to str"):
        RayExecutor(env_vars={"A": 1})  # type: ignore[dict-item]


@pytest.mark.slow
def test_a_worker_dying_past_its_retries_is_one_line_error(ray_executor: RayExecutor) -> None:
    ex = RayExecutor(max_retries=0, progress=False)
    try:
        with pytest.raises(TemContinualError, match=r"^die: task 0 of 1 failed after 0 retries"):
            ex.map(die, [0])
    finally:
        ex.close()


def test_a_retried_attempts_log_header_starts_its_own_line(tmp_path) -> None:
    """A killed attempt leaves tqdm's last line ended by a carriage return, not a newline."""
    import sys

    from tem_continual.executor import task_log, task_log_path

    with task_log(tmp_path, "piece-1") as on:
        assert on
        sys.stderr.write("progress:  50%|#####     | 1/2\r")
    path = task_log_path(tmp_path, "piece-1")
    path.write_text(path.read_text().split("\n--- piece-1: done")[0])  # as if killed there
    with task_log(tmp_path, "piece-1"):
        pass
    lines = path.read_text().splitlines()
    headers = [line for line in lines if line.startswith("--- piece-1: host ")]
    assert len(headers) == 2 and lines[0].startswith("--- piece-1: host ")
