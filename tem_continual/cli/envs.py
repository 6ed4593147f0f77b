"""``tem-continual envs show`` (the family as the paper's Fig. 7) and ``tem-continual collect``."""

from __future__ import annotations

import json
import time
from pathlib import Path

import click

from tem_continual.errors import TemContinualError
from tem_continual.protocol import Protocol, load_protocol


def register(main: click.Group) -> None:
    main.add_command(envs)
    main.add_command(collect)


@click.group()
def envs() -> None:
    """Look at the environments of a protocol."""


@envs.command("show")
@click.argument("protocol", type=click.Path(dir_okay=False))
@click.option(
    "--out",
    type=click.Path(dir_okay=False, writable=True),
    default="family.png",
    show_default=True,
    help="PNG file to write.",
)
@click.option(
    "--steps",
    type=click.IntRange(1, 200),
    default=10,
    show_default=True,
    help="Length of the shared action sequence.",
)
@click.option(
    "--frames",
    type=click.IntRange(1, 12),
    default=5,
    show_default=True,
    help="Frames of the sequence shown per environment.",
)
@click.option(
    "--seed",
    type=click.IntRange(0, 2**31 - 1),
    default=None,
    help="Start seed of the shared sequence [default: the protocol's seed].",
)
@click.option(
    "--looks",
    type=click.IntRange(0, 64),
    default=4,
    show_default=True,
    help="Drawn looks shown: the first of the source's family and of evaluation.unseen_looks.",
)
def show(protocol: str, out: str, steps: int, frames: int, seed: int | None, looks: int) -> None:
    """Draw every environment: its map from above, its first observation and a few frames of
    one action sequence shared by all (same poses, different looks); with a family, a sample
    of its drawn looks and of the unseen ones."""
    from tem_continual.evaluation.family_figure import draw_family  # matplotlib: load on use

    proto = _checked(protocol)
    path = draw_family(proto, Path(out), steps=steps, frames=frames, seed=seed, looks=looks)
    click.echo(
        f"wrote {path} ({len(proto.sequence)} environments, up to {looks} drawn looks of the "
        f"family and of the unseen, {steps} shared steps)"
    )


@click.command()
@click.argument("protocol", type=click.Path(dir_okay=False))
@click.option(
    "--cache-dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Dataset folder [default: $TEM_CONTINUAL_CACHE/datasets].",
)
@click.option("--quiet", is_flag=True, help="No progress bars.")
@click.option("--json", "as_json", is_flag=True, help="Print the datasets as JSON.")
def collect(protocol: str, cache_dir: str | None, quiet: bool, as_json: bool) -> None:
    """Collect and cache every dataset of PROTOCOL: D_T of each environment and its test
    trajectories (K = horizon on the source, target_horizon on the targets). Cached datasets
    are reused."""
    from tem_continual.family import EnvironmentFamily  # the seeds a run uses live there

    proto = _checked(protocol)
    family = EnvironmentFamily(
        proto, cache_dir=Path(cache_dir) if cache_dir else None, progress=not quiet
    )
    rows = []
    for spec in proto.sequence:
        for kind in ("transitions", "test"):
            t0 = time.perf_counter()
            data = (
                family.transitions(spec.name) if kind == "transitions" else family.test(spec.name)
            )
            seconds = time.perf_counter() - t0
            row = {
                "env": spec.name,
                "dataset": "D_T" if kind == "transitions" else "test",
                "count": len(data),
                "horizon": getattr(data, "horizon", 1),
                "seconds": round(seconds, 2),
                "sha256": data.meta.get("sha256", ""),
            }
            rows.append(row)
            if not as_json:
                extra = f" x K={row['horizon']}" if kind == "test" else ""
                click.echo(
                    f"{spec.name:10s} {row['dataset']:5s} {row['count']:6d}{extra:8s} "
                    f"{seconds:7.2f}s  sha256 {row['sha256'][:12]}"
                )
    if as_json:
        click.echo(json.dumps(rows, indent=2))


def _checked(path: str) -> Protocol:
    """The protocol, with every environment's scenario and appearance validated up front."""
    from tem_continual.envs import check_appearance

    proto = load_protocol(path)
    for spec in proto.sequence:
        try:
            check_appearance(spec.scenario, spec.appearance)
        except TemContinualError as exc:
            raise type(exc)(f"{path}: environment {spec.name!r}: {exc}") from None
    return proto
