"""``tem-continual run`` (Algorithm 2 end to end) and ``tem-continual predict`` (one stored env)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import click

from tem_continual.cli.options import checked_protocol, executor_options, writable_folder

if TYPE_CHECKING:
    from tem_continual.evaluation.records import Report, StepRecord
    from tem_continual.executor import Executor
    from tem_continual.protocol import Protocol
    from tem_continual.store import HeadStore


def _summary(report: Report) -> list[str]:
    envs = report.envs
    lines = [
        f"protocol {report.protocol}: {' -> '.join(envs)}",
        "forgetting (one-step MSE now minus right after learning; + is worse):",
    ]
    for env in envs:
        lines.append(
            f"  {env:<12} TEM {report.forgetting['tem'][env]:+.6f} "
            f"(bit-identical: {report.bit_identical['tem'][env]})   "
            f"Oh fine-tuned {report.forgetting['finetuned'][env]:+.6f}"
        )
    from tem_continual.evaluation.report import source_below

    below = source_below(report)
    if below is not None:
        k = len(report.kstep["tem"][envs[0]])
        (n_copy, w_copy), (n_mean, w_mean) = below["copy_last"], below["mean_image"]
        lines.append(
            f"source: TEM below copy-last at {n_copy} of {k} steps (worst ratio {w_copy:.2f}), "
            f"below the mean D_T image at {n_mean} of {k} (worst {w_mean:.2f})"
        )
    ad = report.adaptation
    lines.append(
        f"transfer to the targets, adapt.method {ad.method!r} "
        f"({ad.transitions} target transitions; mean K-step MSE):"
    )
    for env in envs[1:]:
        m = report.transfer[env].mean_kstep
        lines.append(
            f"  {env:<12} TEM {m['tem']:.5f}  Oh full {m['oh_full']:.5f}  "
            f"Oh unadapted {m['oh_unadapted']:.5f}  copy-last {m['copy_last']:.5f}"
        )
    if report.unseen:
        rows = report.unseen.values()
        lines.append(
            f"looks nobody trained on: TEM below copy-last on "
            f"{sum(u.tem_to_copy_last < 1 for u in rows)} of {len(rows)}, below the unadapted "
            f"baseline on {sum(u.tem_to_oh_unadapted < 1 for u in rows)} of {len(rows)}"
        )
    total = sum(report.seconds.values())
    lines.append(f"time: {total:.0f} s in all")
    return lines


def _png_out(out: Path) -> Path:
    """The PNG ``predict`` will write, checked (and its folder made) before the rollout."""
    if out.suffix == "":
        out = out.with_name(out.name + ".png")
    if out.suffix.lower() != ".png":
        raise click.BadParameter(f"{out}: expected a .png file name", param_hint="--out")
    if out.is_dir():
        raise click.BadParameter(f"{out} is a folder; give a file name", param_hint="--out")
    writable_folder(out.parent)
    if out.exists() and not os.access(out, os.W_OK):
        raise click.BadParameter(f"{out} exists and is not writable", param_hint="--out")
    return out


def _run_all(
    p: Protocol,
    store: HeadStore,
    store_location: str | None,
    blob_dir: str | None,
    out: Path,
    progress: bool,
    executor: Executor,
) -> None:
    """``run``'s body once its store is open: every seed of ``p``, then their summary."""
    from tem_continual.family import EnvironmentFamily
    from tem_continual.runner import ContinualRunner, RunContext
    from tem_continual.store import HeadStore
    from tem_continual.trainers import OhTrainer, TEMTrainer

    # what a worker opens: the folder made absolute, else the URL ($TEM_CONTINUAL_STORE's)
    where = (
        str(store.directory.resolve())
        if store.directory
        else HeadStore.location_given(store_location)
    )
    blobs = str(Path(blob_dir).resolve()) if blob_dir else None
    seeds = p.all_seeds
    reports = {}
    if len(seeds) > 1:
        from tem_continual.runner import claim_seeds_folder

        claim_seeds_folder(out, p, seeds)
    if len(seeds) > 1 and executor.name != "serial":
        # each seed is one task; inside it the run's pieces run serially
        from tem_continual.evaluation.records import Report, from_json
        from tem_continual.runner import run_seed

        contexts = [
            RunContext(p.for_seed(s), where, blobs, str((out / f"seed-{s}").resolve()), progress)
            for s in seeds
        ]
        click.echo(f"{len(seeds)} seeds as {executor.name} tasks: {out}/seed-*/", err=True)
        if progress:
            click.echo(f"each seed's progress: {out}/seed-*/tasks/seed.log", err=True)
        gpus = executor.gpus_per_task(p.device)
        results = executor.map(run_seed, contexts, num_cpus=1, num_gpus=gpus, name="seed")
        for seed, data in zip(seeds, results, strict=True):
            reports[seed] = from_json(Report, data, f"seed {seed}'s report")
            for line in _summary(reports[seed]):
                click.echo(line)
        seeds_left: tuple[int, ...] = ()
    else:
        seeds_left = seeds
    for seed in seeds_left:
        ps = p.for_seed(seed) if len(seeds) > 1 or seed != p.seed else p
        folder = out / f"seed-{seed}" if len(seeds) > 1 else out
        if len(seeds) > 1:
            click.echo(f"seed {seed} ({seeds.index(seed) + 1}/{len(seeds)}): {folder}", err=True)

        def on_step(i: int, env: str, record: StepRecord) -> None:
            s = record.scored.tem[env]
            click.echo(
                f"[{i + 1}/{len(p.sequence)}] {env}: TEM head v{record.tem_version}, "
                f"one-step MSE {s.one_step:.5f}",
                err=True,
            )

        runner = ContinualRunner(
            ps,
            store,
            EnvironmentFamily(ps, progress=progress),
            TEMTrainer(ps, progress),
            OhTrainer(ps, progress),
            folder,
            on_step=on_step,
            executor=executor,
            context=RunContext(ps, where, blobs, str(folder.resolve()), progress),
        )
        if progress and executor.name != "serial":
            click.echo(f"each task's progress: {folder / 'tasks'}/<piece>.log", err=True)
        reports[seed] = runner.write_report(runner.run())
        for line in _summary(reports[seed]):
            click.echo(line)
    if len(seeds) > 1:
        from tem_continual.evaluation.multiseed import summarise, write_summary

        write_summary(summarise(reports), out)
    click.echo(f"report: {out / 'report.md'}")


def register(main: click.Group) -> None:
    @main.command("run")
    @click.argument("protocol", type=click.Path(dir_okay=False, path_type=Path))
    @click.option(
        "--store",
        "store_location",
        default=None,
        help="Store directory or SQLAlchemy URL (default: $TEM_CONTINUAL_STORE, else ./store).",
    )
    @click.option(
        "--blobs",
        "blob_dir",
        default=None,
        type=click.Path(file_okay=False),
        help="Blob directory, when --store is a database URL.",
    )
    @click.option(
        "--out",
        "out",
        default=None,
        type=click.Path(file_okay=False, path_type=Path),
        help="Output folder for report.json, report.md and figures (default: runs/<name>).",
    )
    @click.option(
        "--device",
        type=click.Choice(["auto", "cpu", "cuda"]),
        default=None,
        help="Where models train and predict (default: the protocol's device:, auto).",
    )
    @click.option("--quiet", is_flag=True, help="No progress bars.")
    @executor_options
    def run_cmd(
        protocol: Path,
        store_location: str | None,
        blob_dir: str | None,
        out: Path | None,
        device: str | None,
        quiet: bool,
        executor: Executor,
    ) -> None:
        """Run continual prediction (Algorithm 2) over PROTOCOL's sequence, resumably.

        Trains (or reuses) the source model, adapts a head per target as adapt.method says
        (by default from one observation, or from adapt.transitions), stores every head,
        re-tests every stored environment after each step against the fine-tuned Oh baseline,
        and writes report.json and report.md. Rerunning the same command after an
        interruption resumes where it stopped, with either executor. With --executor ray the
        targets' heads, their oh_full references and the re-tests run as Ray tasks.
        """
        from tem_continual.device import resolve_device
        from tem_continual.store import HeadStore

        p = checked_protocol(protocol)  # fully validated before the store is created
        if device is not None:
            p = p.with_changes(device=device)
        resolve_device(p.device)
        out = writable_folder(out or Path("runs") / p.name)  # before the store is created
        with HeadStore(store_location, blob_dir=blob_dir, create=True) as store:
            _run_all(p, store, store_location, blob_dir, out, not quiet, executor)

    @main.command("predict")
    @click.argument("env")
    @click.option(
        "--version",
        type=click.IntRange(min=1, max=2**31 - 1),
        default=None,
        help="Head version (default: latest).",
    )
    @click.option("--steps", type=click.IntRange(1, 500), default=10, show_default=True)
    @click.option("--seed", type=click.IntRange(0, 2**31 - 1), default=0, show_default=True)
    @click.option(
        "--store", "store_location", default=None, help="Store directory or SQLAlchemy URL."
    )
    @click.option("--blobs", "blob_dir", default=None, type=click.Path(file_okay=False))
    @click.option(
        "--out",
        required=True,
        type=click.Path(dir_okay=False, path_type=Path),
        help="PNG to write: ground truth over the stored model's prediction.",
    )
    @click.option(
        "--device",
        type=click.Choice(["auto", "cpu", "cuda"]),
        default="auto",
        show_default=True,
        help="Where the stored model predicts.",
    )
    def predict_cmd(
        env: str,
        version: int | None,
        steps: int,
        seed: int,
        store_location: str | None,
        blob_dir: str | None,
        out: Path,
        device: str,
    ) -> None:
        """Re-create stored environment ENV from its recorded spec, roll out a fresh trajectory
        and draw ground truth over the stored model's prediction."""
        from tem_continual.data import collect_trajectories
        from tem_continual.device import resolve_device
        from tem_continual.evaluation.metrics import k_step_errors, unroll_predictions
        from tem_continual.evaluation.plots import trajectory_strip_png
        from tem_continual.protocol import EnvSpec, ExploreConfig
        from tem_continual.store import HeadStore

        out = _png_out(out)  # before the rollout: a bad --out fails in a second, not after it
        with HeadStore(store_location, blob_dir=blob_dir) as store:
            info = store.show(env, version)
            where = f"{env} v{info['version']}"
            spec = EnvSpec.from_dict(info["provenance"]["env_spec"], source=where)
            model = store.load(env, info["version"]).to(resolve_device(device))
        traj = collect_trajectories(spec, 1, steps, seed, ExploreConfig(), progress=False)
        pred = unroll_predictions(model, traj.frames, traj.actions)
        try:
            written = trajectory_strip_png(
                traj.frames.numpy(),
                {f"{env} v{info['version']}": pred},
                out,
                steps=steps,
                trajectories=1,
            )
        except OSError as exc:
            raise click.ClickException(
                f"--out: cannot write {out} ({exc.strerror or exc})"
            ) from None
        err = k_step_errors(model, traj.frames, traj.actions)
        click.echo(
            f"{env} v{info['version']}: {steps}-step mean MSE {err['mean_mse']:.5f}; "
            f"wrote {written}"
        )
