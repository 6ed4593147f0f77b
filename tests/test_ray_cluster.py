"""Two Ray nodes as separate processes on this machine, one shared store, a killed worker.

Tasks on both nodes save heads into one HeadStore (PostgreSQL when TEM_CONTINUAL_TEST_DB_URL is
set, else SQLite) with a shared blob directory. One worker is SIGKILLed mid-task and another
kills itself right after its commit: Ray re-runs both, the run completes, ``verify`` is clean
and every piece's head exists exactly once.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from executor_tasks import save_piece
from store_support import DB_URL_VAR, make_location
from store_writer import tiny_model

from tem_continual.executor import RayExecutor

TESTS = str(Path(__file__).parent)
PIECES = 6
START_TIMEOUT_S = 90.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _descendants(pids: list[int]) -> set[int]:
    import psutil

    out: set[int] = set()
    for pid in pids:
        with contextlib.suppress(psutil.Error):
            proc = psutil.Process(pid)
            out.add(pid)
            out.update(c.pid for c in proc.children(recursive=True))
    return out


@contextlib.contextmanager
def two_nodes(tmp: Path) -> Iterator[str]:
    """A head node and a second node (1 CPU each) in their own temp dir; yields the address.

    Both run ``ray start --block`` in a session of their own; on exit every process they
    started, and only those, is killed (never ``ray stop``, which would stop other clusters).
    """
    port = _free_port()
    ray_bin = str(Path(sys.executable).with_name("ray"))
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(filter(None, [TESTS, os.environ.get("PYTHONPATH")])),
        "RAY_USAGE_STATS_ENABLED": "0",
    }
    env.pop("RAY_ADDRESS", None)
    common = ["--num-cpus=1", "--block", "--disable-usage-stats"]
    nodes: list[subprocess.Popen] = []
    seen: set[int] = set()
    logs = []
    try:
        for i, args in enumerate(
            [
                [
                    "--head",
                    f"--port={port}",
                    "--node-ip-address=127.0.0.1",
                    "--include-dashboard=false",
                    f"--temp-dir={tmp}",
                ],
                [f"--address=127.0.0.1:{port}", "--node-ip-address=127.0.0.1"],
            ]
        ):
            log = open(tmp.parent / f"node{i}.log", "wb")  # noqa: SIM115
            logs.append(log)
            nodes.append(
                subprocess.Popen(
                    [ray_bin, "start", *args, *common],
                    env=env,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    start_new_session=True,
                )
            )
            if i == 0:
                _wait_for_port(port, nodes[0], tmp.parent / "node0.log")
        yield f"127.0.0.1:{port}"
    finally:
        seen = _descendants([n.pid for n in nodes])
        for n in reversed(nodes):
            with contextlib.suppress(ProcessLookupError):
                n.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 15
        for n in nodes:
            with contextlib.suppress(subprocess.TimeoutExpired):
                n.wait(timeout=max(0.1, deadline - time.monotonic()))
        for pid in seen | _descendants([n.pid for n in nodes]):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, signal.SIGKILL)
        for n in nodes:
            n.wait(timeout=10)
        for log in logs:
            log.close()


def _wait_for_port(port: int, proc: subprocess.Popen, log: Path) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"ray start --head exited: {log.read_text()[-2000:]}")
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 1):
            return
        time.sleep(0.2)
    raise AssertionError(f"the head node did not listen on {port}: {log.read_text()[-2000:]}")


def _wait_for_nodes(ex: RayExecutor, n: int) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    while ex.cpus() < n:
        assert time.monotonic() < deadline, f"the cluster has {ex.cpus()} of {n} CPUs"
        time.sleep(0.5)


def _kill_when_started(markers: Path, piece: int, timeout: float) -> int:
    """SIGKILL the worker running the first attempt of ``piece`` (its pid names its marker)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = sorted(markers.glob(f"{piece}.*"))
        if found:
            pid = int(found[0].suffix[1:])
            os.kill(pid, signal.SIGKILL)
            return pid
        time.sleep(0.05)
    raise AssertionError(f"piece {piece} never started")


@pytest.mark.slow
def test_two_nodes_share_a_store_and_survive_killed_workers(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    import threading

    import ray

    if ray.is_initialized():
        ray.shutdown()
    backend = "postgresql" if os.environ.get(DB_URL_VAR) else "sqlite"
    locations = make_location(backend, tmp_path)
    where = next(locations)
    try:
        blob_dir = where.blob_dir or str(tmp_path / "store" / "blobs")
        with where.open() as store:
            core_id = store.save_core(tiny_model(0), key="ray-test")
        markers = tmp_path / "markers"
        markers.mkdir()
        jobs = [
            {
                "location": where.location,
                "blob_dir": blob_dir,
                "env": "target1",
                "core_id": core_id,
                "run": "run-a",
                "piece": i,
                "markers": str(markers),
                "slow": 0,
                "crash": 3,
            }
            for i in range(PIECES)
        ]
        with (
            tempfile.TemporaryDirectory(prefix="tr", dir="/tmp") as tmp,
            two_nodes(Path(tmp) / "ray") as address,
        ):
            ex = RayExecutor(address, progress=False)
            try:
                _wait_for_nodes(ex, 2)
                killed: list[int] = []
                killer = threading.Thread(
                    target=lambda: killed.append(_kill_when_started(markers, 0, 60.0))
                )
                killer.start()
                results = ex.map(save_piece, jobs, num_cpus=1, name="save heads")
                killer.join()
            finally:
                ex.close()
        assert [r["piece"] for r in results] == list(range(PIECES))
        assert len({r["node"] for r in results}) == 2  # both nodes did work
        attempts = {i: len(list(markers.glob(f"{i}.*"))) for i in range(PIECES)}
        assert attempts[0] >= 2 and attempts[3] >= 2  # the killed pieces ran again
        with where.open() as store:
            assert store.verify() == []
            versions = store.versions("target1")
            assert sorted(r["version"] for r in results) == versions
            assert len(versions) == PIECES  # every piece exactly once, nothing lost
            for r in results:
                prov = store.show("target1", r["version"]).provenance
                assert (prov["run_key"], prov["piece"]) == ("run-a", r["piece"])
    finally:
        with contextlib.suppress(StopIteration):
            next(locations)
