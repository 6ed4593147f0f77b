"""The ``tem-continual`` command line: one click group, one module per command family.

Every command reports a :class:`~tem_continual.errors.TemContinualError` as one line on stderr
and exits with status 1 (2 for usage errors, as click does), never with a traceback.
"""

from __future__ import annotations

import sys

import click

from tem_continual.errors import TemContinualError


class _Group(click.Group):
    def invoke(self, ctx: click.Context):  # type: ignore[override]
        try:
            return super().invoke(ctx)
        except TemContinualError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(1)
        except KeyboardInterrupt:
            click.echo(
                "interrupted; finished steps are kept: run the same command to resume", err=True
            )
            sys.exit(130)


@click.group(cls=_Group)
@click.version_option(package_name="tem-continual")
def main() -> None:
    """Transferable Environment Models that adapt along a sequence of ViZDoom environments."""


def _register() -> None:
    import importlib

    for module in ("envs", "train", "store", "run"):
        try:
            mod = importlib.import_module(f"tem_continual.cli.{module}")
        except ModuleNotFoundError as exc:
            if exc.name == f"tem_continual.cli.{module}":
                continue
            raise
        mod.register(main)


_register()
