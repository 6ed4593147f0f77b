"""Epoch checkpoints (training/resume.py): a training run killed mid-phase resumes bit for bit."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from tem_continual.errors import TemContinualError
from tem_continual.training.loop import train
from tem_continual.training.resume import resumable

SCRIPT = """
import sys, time, torch
from safetensors.torch import save_file
from tem_continual.training.loop import train
from tem_continual.training.resume import resumable
torch.set_num_threads(1)
torch.manual_seed(0)
net = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.SiLU(), torch.nn.Flatten(),
                          torch.nn.Linear(4 * 6 * 6, 2))
x, y = torch.randn(64, 3, 8, 8), torch.randn(64, 2)
slow = float(sys.argv[3])
def loss_fn(idx):
    time.sleep(slow)
    noise = torch.randn(len(idx), 2) * 0.01  # the global generator, as phase I's sampling
    return ((net(x[idx]) - y[idx] - noise) ** 2).mean(), {}
with resumable(sys.argv[1]):
    train(loss_fn, list(net.parameters()), 64, epochs=6, batch_size=8, lr=0.01, model=net,
          progress=False, desc="probe")
save_file({k: v.contiguous() for k, v in net.state_dict().items()}, sys.argv[2])
"""


def _net() -> tuple[torch.nn.Module, torch.Tensor, torch.Tensor]:
    torch.manual_seed(0)
    net = torch.nn.Sequential(
        torch.nn.Conv2d(3, 4, 3), torch.nn.SiLU(), torch.nn.Flatten(), torch.nn.Linear(144, 2)
    )
    return net, torch.randn(32, 3, 8, 8), torch.randn(32, 2)


def _train(net, x, y, stop_after: int | None = None, epochs: int = 5, lr: float = 0.01):
    calls = {"n": 0}

    def loss_fn(idx):
        calls["n"] += 1
        if stop_after is not None and calls["n"] > stop_after:
            raise KeyboardInterrupt  # a kill, as far as the loop can tell
        noise = torch.randn(len(idx), 2) * 0.01  # draws from the global generator
        return ((net(x[idx]) - y[idx] - noise) ** 2).mean(), {"n": float(calls["n"])}

    return train(
        loss_fn, list(net.parameters()), 32, epochs=epochs, batch_size=8, lr=lr, model=net,
        progress=False, desc="phase (probe)",
    )  # fmt: skip


def test_an_interrupted_run_resumes_to_the_uninterrupted_result_bit_for_bit(tmp_path) -> None:
    clean, x, y = _net()
    whole = _train(clean, x, y)
    folder = tmp_path / "resume"
    net, x, y = _net()
    with pytest.raises(KeyboardInterrupt), resumable(folder):
        _train(net, x, y, stop_after=10)  # dies in epoch 3 of 5 (4 updates an epoch)
    kept = sorted(p.name for p in folder.iterdir())
    assert kept == ["00-phase-probe.safetensors"]  # kept for the rerun, epoch 2 in it
    net, x, y = _net()  # a new process would rebuild the model from its seed
    with resumable(folder):
        again = _train(net, x, y)
    assert not folder.exists()  # done: the result lives elsewhere
    for a, b in zip(clean.parameters(), net.parameters(), strict=True):
        assert torch.equal(a, b)
    assert again.steps == whole.steps and len(again.epochs) == 5
    assert [e["loss"] for e in again.epochs] == [e["loss"] for e in whole.epochs]
    assert again.samples == whole.samples


def test_a_checkpoint_of_other_settings_or_unreadable_is_refused_with_its_path(tmp_path) -> None:
    folder = tmp_path / "resume"
    net, x, y = _net()
    with pytest.raises(KeyboardInterrupt), resumable(folder):
        _train(net, x, y, stop_after=5)
    path = folder / "00-phase-probe.safetensors"
    net, x, y = _net()
    with pytest.raises(TemContinualError, match="another training run") as err, resumable(folder):
        _train(net, x, y, lr=0.02)
    assert str(folder) in str(err.value)
    path.write_bytes(path.read_bytes()[:100])  # a torn file (writes are atomic; disks fail)
    with (
        pytest.raises(TemContinualError, match="unreadable training checkpoint"),
        resumable(folder),
    ):
        _train(*_net())
    assert path.exists()  # nothing removed on an error


def test_outside_a_resumable_block_nothing_is_written(tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    _train(*_net(), epochs=2)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_a_training_process_killed_mid_run_resumes_to_the_same_weights(tmp_path: Path) -> None:
    """A real process, SIGKILLed once its first checkpoints are on disk, then run again."""
    from safetensors.torch import load_file

    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    folder, killed_out, clean_out = tmp_path / "resume", tmp_path / "a.st", tmp_path / "b.st"
    cmd = [sys.executable, "-c", SCRIPT]
    proc = subprocess.Popen([*cmd, str(folder), str(killed_out), "0.05"], env=env)
    deadline = time.monotonic() + 120
    path = folder / "00-probe.safetensors"
    while time.monotonic() < deadline and proc.poll() is None:
        if path.exists() and path.stat().st_size > 0:
            time.sleep(0.6)  # into the next epochs, mid-write of some
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert path.exists() and not killed_out.exists()
    done = subprocess.run([*cmd, str(folder), str(killed_out), "0"], env=env, timeout=120)
    assert done.returncode == 0 and not folder.exists()
    clean = subprocess.run([*cmd, str(tmp_path / "r2"), str(clean_out), "0"], env=env, timeout=120)
    assert clean.returncode == 0
    a, b = load_file(str(killed_out)), load_file(str(clean_out))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_phase_two_with_a_growing_unroll_resumes_on_its_schedule(tmp_path: Path) -> None:
    """The unroll length follows the loop's update count, so a run resumed mid-schedule goes on
    at the length the interrupted one had reached, and ends where an uninterrupted one does."""
    from test_training import SIZE, TINY_TEM, episodes

    from tem_continual.models import TEM
    from tem_continual.protocol import ModelConfig, Phase2Config
    from tem_continual.training.phases import train_phase2

    cfg = Phase2Config(epochs=4, batch_size=16, lr=3e-3, unroll=1, unroll_max=4)
    arch = ModelConfig(**{**TINY_TEM.__dict__, "dynamics": "recurrent", "state_dim": 16})
    data = episodes()

    def fresh() -> TEM:
        torch.manual_seed(0)
        return TEM.build(arch, 3, SIZE)

    clean = fresh()
    train_phase2(clean, data, cfg, progress=False)
    folder = tmp_path / "resume"
    net = fresh()
    calls = {"n": 0}
    step = net.core.predictor.step

    def dying(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 60:  # inside epoch 2 (about 5 updates of 1-2 steps an epoch)
            raise KeyboardInterrupt
        return step(*args, **kwargs)

    net.core.predictor.step = dying
    with pytest.raises(KeyboardInterrupt), resumable(folder):
        train_phase2(net, data, cfg, progress=False)
    assert any(folder.iterdir())
    net = fresh()
    with resumable(folder):
        train_phase2(net, data, cfg, progress=False)
    for a, b in zip(clean.parameters(), net.parameters(), strict=True):
        assert torch.equal(a, b)
