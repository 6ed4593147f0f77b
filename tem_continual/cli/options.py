"""Options and checks shared by several commands: where the independent pieces of a run
execute, the protocol checked whole and the output folder checked writable before anything is
created or collected."""

from __future__ import annotations

import functools
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from tem_continual.errors import TemContinualError
from tem_continual.executor import EXECUTORS, make_executor

if TYPE_CHECKING:
    from tem_continual.protocol import Protocol


def checked_protocol(path: str | Path) -> Protocol:
    """The protocol, every environment's scenario and appearance checked before anything is
    created (the store, the output folder): an error names the file and sequence[i]."""
    from tem_continual.envs import check_appearance
    from tem_continual.protocol import load_protocol

    proto = load_protocol(path)
    for i, spec in enumerate(proto.sequence):
        try:
            check_appearance(spec.scenario, spec.appearance)
        except TemContinualError as exc:
            raise type(exc)(f"{path}: sequence[{i}] ({spec.name!r}): {exc}") from None
    return proto


def writable_folder(folder: Path) -> Path:
    """``folder`` made (with its parents) and checked writable, or a --out usage error: run
    before any store is created or rollout started, so a bad --out costs a second."""
    for parent in (folder, *folder.parents):
        if parent.exists() and not parent.is_dir():
            raise click.BadParameter(f"{parent} is a file, not a folder", param_hint="--out")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".tem-check-"):
            pass
    except OSError as exc:
        raise click.BadParameter(
            f"cannot write into {folder} ({exc.strerror or exc})", param_hint="--out"
        ) from None
    return folder


def executor_options(command: Callable[..., Any]) -> Callable[..., Any]:
    """Add ``--executor serial|ray`` and ``--ray-address ADDR`` to a click command.

    The command receives one ``executor`` keyword (an :class:`~tem_continual.executor.Executor`)
    instead of the two options, and the executor is closed when the command returns (a local
    Ray cluster it started is shut down). Put it below ``@main.command(...)``:

        @main.command("run")
        @executor_options
        def run_cmd(..., executor: Executor) -> None: ...

    ``--executor ray`` without Ray installed fails with a one-line error that says how to
    install it.
    """

    @click.option(
        "--executor",
        "executor_name",
        type=click.Choice(EXECUTORS),
        default="serial",
        show_default=True,
        help="Where independent pieces (heads, re-tests, sweep rows) run: here in sequence, "
        "or as Ray tasks.",
    )
    @click.option(
        "--ray-address",
        default=None,
        metavar="ADDR",
        help="Ray cluster to join (HOST:PORT, ray://HOST:PORT or auto); default with "
        "--executor ray: start a local cluster on this machine's CPUs.",
    )
    @functools.wraps(command)
    def wrapper(*args: Any, executor_name: str, ray_address: str | None, **kwargs: Any) -> Any:
        quiet = bool(kwargs.get("quiet", False))
        executor = make_executor(executor_name, ray_address, progress=not quiet)
        try:
            return command(*args, executor=executor, **kwargs)
        finally:
            executor.close()

    return wrapper
