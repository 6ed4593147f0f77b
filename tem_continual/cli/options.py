"""Options shared by several commands: where the independent pieces of a run execute."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import click

from tem_continual.executor import EXECUTORS, make_executor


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
