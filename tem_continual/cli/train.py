"""``tem-continual train``: TEM and the Oh baseline on one environment (paper section IV-D).

The work is in :mod:`tem_continual.single_env`; this module only parses options, so that
the command line starts without importing torch.
"""

from __future__ import annotations

from pathlib import Path

import click


def register(main: click.Group) -> None:
    @main.command("train")
    @click.argument("protocol_file", type=click.Path(dir_okay=False))
    @click.option("--env", "env_name", default=None, help="environment (default: the source)")
    @click.option(
        "--out", type=click.Path(file_okay=False), default=None,
        help="output folder (default: runs/train-<protocol>-<env>)",
    )  # fmt: skip
    @click.option(
        "--models", type=click.Choice(["both", "tem", "oh"]), default="both", show_default=True
    )
    @click.option("--cache", "cache_dir", default=None, help="dataset cache folder")
    @click.option(
        "--reuse",
        is_flag=True,
        help="load models already in --out, do not retrain (a pose core may be re-scored with "
        "another model.pose_candidates or model.pose_hypotheses)",
    )
    @click.option(
        "--device",
        type=click.Choice(["auto", "cpu", "cuda"]),
        default=None,
        help="where models train and predict (default: the protocol's device:, auto)",
    )
    @click.option("--quiet", is_flag=True, help="no progress bars")
    def train_command(
        protocol_file: str,
        env_name: str | None,
        out: str | None,
        models: str,
        cache_dir: str | None,
        reuse: bool,
        device: str | None,
        quiet: bool,
    ) -> None:
        """Train TEM (phase I + II) and the Oh et al. baseline on one environment of a protocol,
        then write K-step error curves, a trajectory strip and metrics.json into --out."""
        from tem_continual.cli.options import checked_protocol, writable_folder
        from tem_continual.device import resolve_device
        from tem_continual.family import EnvironmentFamily
        from tem_continual.single_env import summary, train_and_evaluate

        protocol = checked_protocol(protocol_file)  # every look checked before collecting
        if device is not None:
            protocol = protocol.with_changes(device=device)
        resolve_device(protocol.device)
        spec = protocol.env(env_name) if env_name else protocol.source
        folder = Path(out) if out else Path("runs") / f"train-{protocol.name}-{spec.name}"
        writable_folder(folder)  # a bad --out fails now, not after the collection
        progress = not quiet
        family = EnvironmentFamily(
            protocol, cache_dir=Path(cache_dir) if cache_dir else None, progress=progress
        )
        click.echo(
            f"collecting {protocol.transitions_of(spec.name)} transitions of {spec.name!r}",
            err=True,
        )
        transitions = family.transitions(spec.name)
        d_o = family.observations(spec.name)
        trajectories = family.test(spec.name)
        chosen = ("tem", "oh") if models == "both" else (models,)
        metrics = train_and_evaluate(
            protocol, spec, transitions, d_o, trajectories, folder, models=chosen, reuse=reuse,
            progress=progress, log=lambda m: click.echo(m, err=True),
        )  # fmt: skip
        click.echo(summary(metrics))
        click.echo(f"wrote {folder}/metrics.json, curves.png, strip.png")
