"""Executors: run independent pieces of work (one head per target, one re-test, one sweep row)
here in sequence, or as Ray Core tasks on a local or remote Ray cluster.

``executor.map(fn, items, num_cpus=1)`` returns ``[fn(item) for item in items]`` in input
order whichever executor runs it, so a caller fans out without knowing where the work goes.
Serial is the default and imports no Ray. With Ray each item is one task with ``num_cpus`` /
``num_gpus`` reserved, its torch thread count pinned to ``num_cpus``, and re-run (up to
``max_retries``) when its worker process or node dies; an exception raised by ``fn`` itself is
not retried. Because a task may run twice, a piece that writes to the store must find what a
killed attempt already committed before it writes again (``HeadStore.find_head`` by a run key).

``fn`` and the items travel to the workers through Ray's own transport (cloudpickle), so they
must be plain data and module-level functions importable on every node; results should be
small JSON-able values, and tensors go to the store (safetensors) or the run's folder, never
back through Ray.

A task has no terminal: :func:`task_log` sends a piece's progress bars to a log file of its
own under the run's folder (``<out>/tasks/<piece>.log``), so a half-hour piece on a worker shows
how far it is (``tail -f``) while the driver's bar counts finished tasks.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import socket
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Protocol, TypeVar, runtime_checkable

from tem_continual.errors import TemContinualError

T = TypeVar("T")
R = TypeVar("R")

EXECUTORS = ("serial", "ray")
INSTALL_HINT = "pip install 'tem-continual[ray]' (or: pip install 'ray>=2.40,<3')"
#: Environment variables that size a worker's native thread pools (OpenMP, MKL, OpenBLAS).
THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
DEFAULT_MAX_RETRIES = 3


@runtime_checkable
class Executor(Protocol):
    """Maps a function over independent items; results come back in input order."""

    name: str

    def map(
        self,
        fn: Callable[[T], R],
        items: Iterable[T],
        *,
        num_cpus: float = 1,
        num_gpus: float = 0,
        name: str | None = None,
    ) -> list[R]: ...

    def gpus_per_task(self, device: str) -> float:
        """The GPU share each task reserves for work on ``device`` (auto, cpu or cuda)."""
        ...

    def close(self) -> None: ...


def task_log_path(folder: str | Path, piece: str) -> Path:
    """Where :func:`task_log` writes ``piece``'s progress: ``<folder>/tasks/<piece>.log``, the
    name reduced to letters, digits, ``.``, ``_`` and ``-``."""
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", piece).strip("._") or "task"
    return Path(folder) / "tasks" / f"{safe[:120]}.log"


@contextlib.contextmanager
def task_log(folder: str | Path, piece: str, enabled: bool = True) -> Iterator[bool]:
    """Inside: this process's stderr (where tqdm draws) appends to :func:`task_log_path`;
    yields whether progress should be drawn. Each attempt of a piece (a retried task runs
    again) starts with a line naming the host, the process and the time. Disabled: nothing is
    redirected and it yields False."""
    if not enabled:
        yield False
        return
    path = task_log_path(folder, piece)
    path.parent.mkdir(parents=True, exist_ok=True)
    earlier = path.exists() and path.stat().st_size > 0  # a killed attempt's last line may be
    with path.open("a", buffering=1, encoding="utf-8", errors="backslashreplace") as log:
        now = datetime.now(UTC).isoformat(timespec="seconds")
        start = "\n" if earlier else ""  # a progress line ended by \r, not \n: start a new one
        log.write(f"{start}--- {piece}: host {socket.gethostname()}, pid {os.getpid()}, {now}\n")
        with contextlib.redirect_stderr(log):
            yield True
        log.write(f"\n--- {piece}: done {datetime.now(UTC).isoformat(timespec='seconds')}\n")


def _threads(num_cpus: float) -> int:
    return max(1, math.ceil(num_cpus))


def _check_resources(num_cpus: float, num_gpus: float, name: str) -> None:
    if not (isinstance(num_cpus, int | float) and num_cpus > 0):
        raise TemContinualError(f"{name}: num_cpus must be a positive number, got {num_cpus!r}")
    if not (isinstance(num_gpus, int | float) and num_gpus >= 0):
        raise TemContinualError(f"{name}: num_gpus must be >= 0, got {num_gpus!r}")


def _progress(total: int, name: str, enabled: bool) -> Any:
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=name, unit="task", disable=not enabled, leave=False)


class _Closing:
    def close(self) -> None:
        """Release what the executor holds (nothing for serial)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SerialExecutor(_Closing):
    """Runs every item in this process, one after another (the default; no Ray needed).

    The process keeps its own torch thread count unless ``pin_threads`` is set: then each call
    runs with ``torch.set_num_threads(num_cpus)``, as a Ray task would, and the count is put
    back afterwards. Torch's kernels can sum in another order with another thread count, so
    pinning is what makes serial results bit-identical to Ray's.
    """

    name = "serial"

    def __init__(self, *, pin_threads: bool = False, progress: bool = True) -> None:
        self.pin_threads = pin_threads
        self.progress = progress

    def gpus_per_task(self, device: str) -> float:
        """0: every item runs in this process, which uses whatever GPU it sees."""
        return 0

    def map(
        self,
        fn: Callable[[T], R],
        items: Iterable[T],
        *,
        num_cpus: float = 1,
        num_gpus: float = 0,
        name: str | None = None,
    ) -> list[R]:
        what = name or getattr(fn, "__name__", "task")
        _check_resources(num_cpus, num_gpus, what)
        todo = list(items)
        out: list[R] = []
        with _progress(len(todo), what, self.progress) as bar:
            for item in todo:
                out.append(_pinned(fn, item, num_cpus) if self.pin_threads else fn(item))
                bar.update(1)
        return out

    def __repr__(self) -> str:
        return f"SerialExecutor(pin_threads={self.pin_threads})"


def _pinned(fn: Callable[[T], R], item: T, num_cpus: float) -> R:
    """``fn(item)`` with torch and the native thread pools sized to ``num_cpus``."""
    import torch

    threads = _threads(num_cpus)
    old = torch.get_num_threads()
    old_env = {v: os.environ.get(v) for v in THREAD_VARS}
    os.environ.update({v: str(threads) for v in THREAD_VARS})
    torch.set_num_threads(threads)
    try:
        return fn(item)
    finally:
        torch.set_num_threads(old)
        for var, value in old_env.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value


def _task(fn: Callable[[T], R], item: T, num_cpus: float) -> R:
    """What one Ray task runs: the piece, with its own thread count (a worker is reused by
    later tasks, so the count is set on every call)."""
    import torch

    threads = _threads(num_cpus)
    os.environ.update({v: str(threads) for v in THREAD_VARS})
    torch.set_num_threads(threads)
    return fn(item)


def _check_reachable(address: str, timeout_s: float = 10.0) -> None:
    """Refuse a HOST:PORT nobody listens on at once (Ray itself retries for minutes)."""
    if "://" in address or address == "auto":
        return
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise TemContinualError(
            f"--ray-address {address!r}: expected HOST:PORT, ray://HOST:PORT or auto"
        )
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except (OSError, ValueError) as exc:
        raise TemContinualError(
            f"--ray-address {address}: no Ray cluster answers there ({exc}); start one with "
            f"`ray start --head --port={port}` or check the address"
        ) from None


def import_ray() -> Any:
    """The ``ray`` module, or a TemContinualError that says how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise TemContinualError(
            f"the ray executor needs Ray, which is not installed ({exc}); {INSTALL_HINT}"
        ) from None
    return ray


class RayExecutor(_Closing):
    """Runs every item as a Ray Core task.

    ``address``: a running cluster to join (``"HOST:6379"``, ``"ray://HOST:10001"`` or
    ``"auto"``); None starts a private local cluster with ``workers`` CPUs and ``gpus`` GPUs
    (default: all of this machine's), which ``close`` shuts down again. Joining an existing
    cluster leaves it running on close. If this process already has Ray initialised, that
    connection is used and left open. Ray is started on the first ``map``, not on construction.

    ``env_vars`` are set in every task's worker (Ray starts workers with them): what a node
    started elsewhere does not have, e.g. ``TEM_CONTINUAL_CACHE`` pointing at a shared dataset
    cache. A local cluster's workers inherit this process's environment anyway.
    """

    name = "ray"

    def __init__(
        self,
        address: str | None = None,
        workers: int | None = None,
        *,
        max_retries: int = DEFAULT_MAX_RETRIES,
        env_vars: Mapping[str, str] | None = None,
        progress: bool = True,
        gpus: int | None = None,
    ) -> None:
        if env_vars is not None and not all(
            isinstance(k, str) and isinstance(v, str) for k, v in env_vars.items()
        ):
            raise TemContinualError(f"ray executor: env_vars must map str to str, got {env_vars!r}")
        if workers is not None and (not isinstance(workers, int) or workers < 1):
            raise TemContinualError(f"ray executor: workers must be >= 1, got {workers!r}")
        if address is not None and workers is not None:
            raise TemContinualError(
                f"ray executor: workers={workers} sizes a local cluster; the cluster at "
                f"{address} brings its own CPUs"
            )
        if gpus is not None and (not isinstance(gpus, int) or gpus < 0 or address is not None):
            raise TemContinualError(
                f"ray executor: gpus={gpus!r} must be an int >= 0 and sizes a local cluster only"
            )
        if not isinstance(max_retries, int) or max_retries < 0:
            raise TemContinualError(f"ray executor: max_retries must be >= 0, got {max_retries!r}")
        self.ray = import_ray()
        self.address = address
        self.workers = workers
        self.gpus = gpus
        self.max_retries = max_retries
        self.env_vars = dict(env_vars or {})
        self.progress = progress
        self._owns = False  # whether close() must shut Ray down
        self._started = False
        self._remote: Any = None

    def _start(self) -> None:
        ray = self.ray
        if self._started:
            return
        if not ray.is_initialized():
            try:
                if self.address is None:
                    # "local" always starts a new cluster, never a `ray start` one found here.
                    ray.init(
                        address="local",
                        num_cpus=self.workers,
                        num_gpus=self.gpus,
                        include_dashboard=False,
                        log_to_driver=False,
                    )
                else:
                    _check_reachable(self.address)
                    ray.init(address=self.address, log_to_driver=False)
            except (ConnectionError, ValueError, RuntimeError) as exc:
                where = self.address or "a local cluster"
                raise TemContinualError(f"ray executor: cannot start {where} ({exc})") from None
            self._owns = True
        self._remote = ray.remote(_task)
        self._started = True

    def cpus(self) -> float:
        """CPUs of the cluster this executor runs on (starts Ray if needed)."""
        self._start()
        return float(self.ray.cluster_resources().get("CPU", 0))

    def gpus_per_task(self, device: str) -> float:
        """The GPU share a one-CPU task reserves for work on ``device``.

        Ray shows a task only the GPUs it reserved (it sets ``CUDA_VISIBLE_DEVICES``), and a
        task that reserved none may be shown every GPU or none, depending on the Ray version.
        So work meant for a GPU reserves a share: the cluster's GPUs over its CPUs, so that
        every CPU slot gets an equal share and Ray packs the tasks onto the GPUs. ``cpu``
        reserves nothing; ``auto`` reserves a share where the cluster has GPUs; ``cuda`` on a
        cluster without GPUs is an error, as it is in one process.
        """
        if device == "cpu":
            return 0
        self._start()
        have = self.ray.cluster_resources()
        return gpu_share(device, float(have.get("GPU", 0)), float(have.get("CPU", 0)))

    def map(
        self,
        fn: Callable[[T], R],
        items: Iterable[T],
        *,
        num_cpus: float = 1,
        num_gpus: float = 0,
        name: str | None = None,
    ) -> list[R]:
        what = name or getattr(fn, "__name__", "task")
        _check_resources(num_cpus, num_gpus, what)
        todo = list(items)
        if not todo:
            return []
        self._start()
        ray = self.ray
        have = ray.cluster_resources()
        for resource, need in (("CPU", num_cpus), ("GPU", num_gpus)):
            if need and have.get(resource, 0) < need:
                raise TemContinualError(
                    f"{what}: each task needs {need} {resource}, the Ray cluster has "
                    f"{have.get(resource, 0):g}"
                )
        remote = self._remote.options(
            num_cpus=num_cpus,
            num_gpus=num_gpus,
            max_retries=self.max_retries,
            retry_exceptions=False,
            name=what,
            **({"runtime_env": {"env_vars": self.env_vars}} if self.env_vars else {}),
        )
        refs = [remote.remote(fn, item, num_cpus) for item in todo]
        index = {ref: i for i, ref in enumerate(refs)}
        pending = list(refs)
        try:
            with _progress(len(refs), what, self.progress) as bar:
                while pending:
                    done, pending = ray.wait(pending, num_returns=1)
                    for ref in done:
                        self._get(ref, what, index[ref], todo)
                    bar.update(len(done))
            return [self._get(ref, what, i, todo) for i, ref in enumerate(refs)]
        except BaseException:
            for ref in pending:
                with contextlib.suppress(Exception):  # keep the error that stopped the map
                    ray.cancel(ref, force=True)
            raise

    def _get(self, ref: Any, what: str, i: int, todo: Sequence[Any]) -> Any:
        ray = self.ray
        try:
            return ray.get(ref)
        except ray.exceptions.RayTaskError as exc:
            cause = getattr(exc, "cause", None)
            if isinstance(cause, TemContinualError):
                raise cause from None  # one line for the CLI, as serial would give
            raise
        except ray.exceptions.RayError as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise TemContinualError(
                f"{what}: task {i} of {len(todo)} failed after {self.max_retries} retries "
                f"({type(exc).__name__}: {first})"
            ) from None

    def close(self) -> None:
        """Shut down the local cluster this executor started (or leave the one it joined)."""
        if self._owns and self.ray.is_initialized():
            self.ray.shutdown()
        self._owns = False
        self._started = False
        self._remote = None

    def __repr__(self) -> str:
        return f"RayExecutor(address={self.address!r}, workers={self.workers!r})"


def gpu_share(device: str, gpus: float, cpus: float) -> float:
    """The GPU share of one one-CPU task on a cluster of ``gpus`` GPUs and ``cpus`` CPUs."""
    if device not in ("auto", "cpu", "cuda"):
        raise TemContinualError(f"device: expected auto, cpu or cuda, got {device!r}")
    if device == "cpu" or (device == "auto" and gpus <= 0):
        return 0
    if gpus <= 0:
        raise TemContinualError(
            "device: 'cuda' was asked for, but the Ray cluster has no GPU "
            f"({cpus:g} CPUs); use device: cpu or auto, or join a cluster with GPUs"
        )
    # Ray counts resources in steps of 1e-4: round down, so the shares of all the CPU slots
    # never add up to more GPUs than the cluster has.
    return max(1e-4, min(1.0, math.floor(gpus / max(cpus, 1.0) * 1e4) / 1e4))


def make_executor(
    name: str = "serial",
    address: str | None = None,
    *,
    workers: int | None = None,
    progress: bool = True,
) -> Executor:
    """The executor a command line names: ``serial`` (default) or ``ray``.

    ``address`` (a Ray cluster to join) only goes with ``ray``; ``ray`` without Ray installed
    raises a TemContinualError that says how to install it.
    """
    if name == "serial":
        if address is not None:
            raise TemContinualError(
                f"--ray-address {address}: only used with --executor ray (got --executor serial)"
            )
        return SerialExecutor(progress=progress)
    if name == "ray":
        return RayExecutor(address, workers, progress=progress)
    raise TemContinualError(f"executor {name!r}: unknown (known: {', '.join(EXECUTORS)})")
