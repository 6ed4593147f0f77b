"""The adaptation sweep: what each adaptation method buys for how much target data.

For each target and each (method, budget): adapt a head Θ_Y on the frozen core (budget 0: the
zero-interaction methods from the target's first observation; budget N > 0: ``dynamics`` from
its first N transitions) and score it with the one scorer (evaluation/continual.py) against the
references the continual run uses (copy-last, oh_unadapted, oh_full, all through the run's
:class:`BaselineChain`), with alignment and a translation strip. Beside each N > 0 the source Oh
model fine-tuned on the same N transitions, with as many updates as on the full D_T: its target
error and its source error afterwards (forgetting; TEM's source predictions cannot change, the
core and Θ_X are frozen, and that is checked per row).

Every row and Oh model is kept under ``out``, so an interrupted sweep resumes; ``phase`` splits
the work across processes (``tem``: heads only, ``oh``: Oh models only, ``assemble``: train
nothing). Given an executor that runs elsewhere (Ray), every row, every Oh model and every
from-scratch oh_full is one task (:func:`sweep_piece`), and the sweep then assembles what they
kept. :func:`auto_table` turns rows, of one seed or several, into the table ``adapt.method:
auto`` reads.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from tem_continual.atomic import write_atomic
from tem_continual.data import Transitions
from tem_continual.errors import TemContinualError
from tem_continual.evaluation.alignment import alignment, translation_strip
from tem_continual.evaluation.continual import references, score
from tem_continual.evaluation.efficiency import attach_to_report, plot_curve
from tem_continual.evaluation.records import (
    Alignment,
    Curve,
    EnvScore,
    OhCurve,
    SweepRow,
    read_record,
    to_json,
)
from tem_continual.evaluation.report import save_png
from tem_continual.executor import task_log
from tem_continual.family import EnvironmentFamily
from tem_continual.models import OhModel, checkpoint
from tem_continual.runner import ContinualRunner, RunContext
from tem_continual.seeds import seed_for
from tem_continual.store import HeadStore
from tem_continual.trainers import OhTrainer, TEMTrainer
from tem_continual.typed import JsonObject

#: methods that use no target transitions: their rows are at budget 0 only
ZERO = ("paper", "colour", "adversarial", "zero-shot")
Phase = Literal["all", "tem", "oh", "assemble"]


def has_row(method: str, budget: int) -> bool:
    """Whether the sweep has a (method, budget) row: a zero-interaction method (``ZERO``, its
    colour map variants ``m:...`` included) at budget 0 only, every other method above 0."""
    return (method.split(":")[0] in ZERO) == (budget == 0)


@dataclass(frozen=True)
class SweepPlan:
    targets: list[str]
    budgets: list[int]
    methods: list[str]
    oh_targets: set[str]


def first(d_t: Transitions, n: int) -> Transitions:
    """The first ``n`` transitions of a D_T."""
    return dataclasses.replace(
        d_t,
        obs=d_t.obs[:n],
        actions=d_t.actions[:n],
        next_obs=d_t.next_obs[:n],
        poses=d_t.poses[:n],
    )


class AdaptationSweep:
    """Method x budget x target over one run's source model and baselines."""

    def __init__(
        self,
        runner: ContinualRunner,
        out: Path,
        progress: bool = True,
        *,
        executor: Any = None,
        context: RunContext | None = None,
    ) -> None:
        self.runner = runner
        self.p = runner.protocol
        self.out = Path(out)
        self.progress = progress
        self.order = runner.family.names
        self.executor = executor
        self.context = context
        if executor is not None and executor.name != "serial" and context is None:
            raise TemContinualError(
                f"the {executor.name} executor runs sweep pieces in other processes: "
                "AdaptationSweep needs a RunContext (context=) to rebuild the run there"
            )

    def run(self, plan: SweepPlan, phase: Phase = "all", log: Any = print) -> list[SweepRow]:
        family = self.runner.family
        source_record = self.runner.source_record_or_learn()
        if self.executor is not None and self.executor.name != "serial" and phase != "assemble":
            self.fan_out(plan, phase)
            phase = "assemble" if phase == "all" else phase  # every piece is kept now
        source = self.runner.store.load(source_record.env, source_record.tem_version)
        before = self.source_score(source)
        rows = []
        for env in plan.targets:
            d_t, test = family.transitions(env), family.test(env)
            budgets = [b for b in plan.budgets if b <= len(d_t)]
            with_oh = env in plan.oh_targets and phase != "tem"
            if phase == "oh":  # the Oh side of the sweep: its references, then the models on N
                self.runner.train_references(self.order.index(env))
                for n in (b for b in budgets if b > 0 and with_oh):
                    log(f"{env}: Oh fine-tuned on {n}: {self.oh_model(env, d_t, n)}")
                continue
            refs = {} if phase == "tem" else self.references(env, test, d_t, phase)
            for budget in budgets:
                oh = self.oh_curve(env, d_t, budget, phase) if budget and with_oh else None
                for method in plan.methods:
                    if not has_row(method, budget):
                        continue
                    row = self.tem_row(source, before, env, method, budget, phase)
                    if row is not None:
                        rows.append(row.with_references(refs, oh))
                        log(describe(rows[-1]))
        return rows

    def pieces(self, plan: SweepPlan, phase: Phase) -> list[tuple[str, str, str, int]]:
        """The sweep's independent pieces still to do, heaviest kind first: (kind, target,
        method, budget) with kind ``references`` (a from-scratch oh_full), ``oh`` (the source Oh
        model fine-tuned on N) or ``row`` (one head, adapted and scored)."""
        refs, ohs, rows = [], [], []
        for env in plan.targets:
            n = len(self.runner.family.transitions(env))
            budgets = [b for b in plan.budgets if b <= n]
            i = self.order.index(env)
            if phase != "tem" and not self.runner.baselines.oh_full_path(i, env).exists():
                refs.append(("references", env, "", 0))
            if env in plan.oh_targets and phase != "tem":
                ohs += [
                    ("oh", env, "", b) for b in budgets if b and not self.oh_path(env, b).exists()
                ]
            if phase == "oh":
                continue
            rows += [
                ("row", env, m, b)
                for b in budgets
                for m in plan.methods
                if has_row(m, b) and not self.row_path(env, m, b).exists()
            ]
        return refs + ohs + rows

    def fan_out(self, plan: SweepPlan, phase: Phase) -> None:
        """Run every piece still to do through the executor (the source, TEM and Oh, is made
        here first, so no two tasks train it). A fine-tuned oh_full is a chain, trained here in
        order; a from-scratch one is a task like any row."""
        assert self.context is not None  # checked in __init__
        todo = self.pieces(plan, phase)
        if self.p.baseline.oh_full == "finetuned":
            for _, env, _, _ in (p for p in todo if p[0] == "references"):
                self.runner.train_references(self.order.index(env))
            todo = [p for p in todo if p[0] != "references"]
        if not todo:  # a finished sweep resumed: nothing to start Ray for
            return
        fn = functools.partial(sweep_piece, self.context, str(self.out))
        gpus = self.executor.gpus_per_task(self.p.device)
        self.executor.map(fn, todo, num_cpus=1, num_gpus=gpus, name="sweep piece")

    def source_score(self, source: Any) -> EnvScore:
        """TEM's source predictions, which no row may change (checked per row)."""
        test, ev = self.runner.family.test(self.p.source.name), self.p.evaluation
        return score(source, test.frames, test.actions, ev.unroll, ev.context)

    def oh_path(self, env: str, n: int) -> Path:
        return self.out / "oh" / f"{env}-{n}.safetensors"

    def row_path(self, env: str, method: str, budget: int) -> Path:
        return self.out / "rows" / f"{env}-{method.replace(':', '_')}-{budget}.json"

    # Pieces ---------------------------------------------------------------------------
    def references(self, env: str, test: Any, d_t: Transitions, phase: Phase) -> dict[str, Curve]:
        """copy-last, oh_unadapted and oh_full on the target's test trajectories."""
        i, chain = self.order.index(env), self.runner.baselines
        if not chain.oh_full_path(i, env).exists():
            if phase == "assemble":
                raise TemContinualError(f"{env}: no oh_full model at {chain.oh_full_path(i, env)}")
            self.runner.train_references(i)
        ctx = self.p.evaluation.context
        refs = references(test.frames, test.actions, chain.oh_full(i, env), chain.source(), ctx)
        return {k: Curve.of(getattr(refs, k)) for k in ("copy_last", "oh_full", "oh_unadapted")}

    def oh_model(self, env: str, d_t: Transitions, n: int) -> Path:
        """The source Oh model fine-tuned on the first n transitions (kept under out/oh)."""
        path = self.oh_path(env, n)
        if not path.exists():
            oh = self.runner.oh_trainer.finetune(
                self.runner.baselines.source(),
                first(d_t, n),
                seed=seed_for("oh_budget", self.p.seed, budget=n),
                samples_per_epoch=len(d_t),
            )
            checkpoint.save(oh, path)
        return path

    def oh_curve(self, env: str, d_t: Transitions, n: int, phase: Phase) -> OhCurve | None:
        path = self.oh_path(env, n)
        if phase == "assemble" and not path.exists():
            return None
        oh = checkpoint.load(self.oh_model(env, d_t, n), OhModel)
        src, test = self.runner.family.test(self.p.source.name), self.runner.family.test(env)
        ctx = self.p.evaluation.context
        s = Curve.of(score(oh, test.frames, test.actions, context=ctx))
        after = score(oh, src.frames, src.actions, context=ctx).one_step
        return OhCurve(**dataclasses.asdict(s), source_one_step_after=after)

    def tem_row(
        self, source: Any, before: EnvScore, env: str, method: str, budget: int, phase: Phase
    ) -> SweepRow | None:
        """Adapt one head with (method, budget) and score it; kept under out/rows."""
        cached = self.row_path(env, method, budget)
        if cached.exists():
            return read_record(SweepRow, cached)
        if phase == "assemble":
            return None
        family = self.runner.family
        base, _, head = method.partition(":")
        cfg = dataclasses.replace(
            self.p.adapt, method=base, transitions=budget, head=head or "full"
        )
        trainer = TEMTrainer(dataclasses.replace(self.p, adapt=cfg), self.progress)
        d_t, test, paired = family.transitions(env), family.test(env), family.paired_source(env)
        t = time.perf_counter()
        step = self.order.index(env)
        adaptation = trainer.adapt(source, family.observations(self.p.source.name), d_t, step=step)
        seconds = round(time.perf_counter() - t, 2)
        model = source.with_head(adaptation.head)
        save_png(
            translation_strip(source, model, paired.frames, test.frames),
            self.out / "strips" / f"{cached.stem}.png",
        )
        src, ev = family.test(self.p.source.name), self.p.evaluation
        after = score(source, src.frames, src.actions, ev.unroll, ev.context)
        row = SweepRow(
            target=env,
            method=method,
            budget=budget,
            seconds=seconds,
            tem=Curve.of(score(model, test.frames, test.actions, ev.unroll, ev.context)),
            alignment=Alignment(
                **alignment(
                    source, model, paired.frames, test.frames, seed_for("alignment", self.p.seed)
                )
            ),
            tem_source_unchanged=after.predictions_sha256 == before.predictions_sha256,
            seed=self.p.seed,
        )
        write_atomic(cached, json.dumps(to_json(row), indent=1).encode())
        return row

    # Outputs --------------------------------------------------------------------------
    def write(self, rows: list[SweepRow], run_dir: Path | None = None) -> bool:
        """rows.json and data_efficiency.png under out; the curve added to a run's report."""
        write_atomic(
            self.out / "rows.json", json.dumps([to_json(r) for r in rows], indent=1).encode()
        )
        plot_curve(rows, self.out / "data_efficiency.png")
        return run_dir is not None and attach_to_report(run_dir, rows)


def sweep_piece(context: RunContext, out: str, piece: tuple[str, str, str, int]) -> str:
    """One piece of a sweep (:meth:`AdaptationSweep.pieces`) in this process, kept under
    ``out`` (rows and Oh models are written whole or not at all, so a retried task redoes a
    piece a killed attempt left unfinished)."""
    kind, env, method, budget = piece
    name = "-".join(str(part) for part in ("sweep", kind, env, method, budget) if part != "")
    with task_log(out, name, context.progress) as progress:
        runner = context.runner(progress)
        try:
            sweep = AdaptationSweep(runner, Path(out), progress=progress)
            if kind == "references":
                runner.train_references(sweep.order.index(env))
            elif kind == "oh":
                sweep.oh_model(env, runner.family.transitions(env), budget)
            elif kind == "row":
                record = runner.source_record()
                source = runner.store.load(record.env, record.tem_version)
                sweep.tem_row(source, sweep.source_score(source), env, method, budget, "all")
            else:
                raise TemContinualError(f"sweep piece {piece!r}: unknown kind {kind!r}")
            return f"{kind} {env} {method} {budget}".strip()
        finally:
            runner.store.close()


def sweep_seeds(
    protocol: Any,
    plan: SweepPlan,
    out: Path,
    store: str,
    *,
    seeds: tuple[int, ...] | None = None,
    run_dir: Path | None = None,
    phase: Phase = "all",
    executor: Any = None,
    progress: bool = True,
    log: Any = print,
) -> list[SweepRow]:
    """The sweep once per seed (default: the protocol's ``seeds``, or its one ``seed``), each
    seed a run of its own (``<out>/seed-<s>/`` and its run folder beside it when there are
    several), all against one store; rows of every seed, each tagged with its seed."""
    seeds = seeds or protocol.all_seeds
    many = len(seeds) > 1
    base_run = Path(run_dir) if run_dir is not None else Path(out) / "run"
    rows: list[SweepRow] = []
    for seed in seeds:
        p = protocol.for_seed(seed) if many or seed != protocol.seed else protocol
        here = Path(out) / f"seed-{seed}" if many else Path(out)
        run = base_run / f"seed-{seed}" if many else base_run
        if many:
            log(f"seed {seed} ({seeds.index(seed) + 1}/{len(seeds)}): {here}")
        with HeadStore(store, create=True) as st:
            where = str(st.directory.resolve()) if st.directory else store  # as `run` gives it
            runner = ContinualRunner(
                p,
                st,
                EnvironmentFamily(p, progress=progress),
                TEMTrainer(p, progress),
                OhTrainer(p, progress),
                run,
            )
            sweep = AdaptationSweep(
                runner,
                here,
                progress,
                executor=executor,
                context=RunContext(p, where, None, str(run.resolve()), progress),
            )
            mine = sweep.run(plan, phase, log)
            if phase in ("all", "assemble"):
                sweep.write(mine)
            rows += mine
    return rows


def describe(row: SweepRow) -> str:
    s, a, oh = row.tem, row.alignment, row.oh_finetuned
    text = (
        f"  {row.target:<8} {row.method:<18} N={row.budget:<5} 1-step {s.one_step:.5f}  "
        f"K-step {s.mean_kstep:.5f}  last {s.last_step:.5f}  align {a.latent:.3f} "
        f"(chance {a.latent_chance:.3f})  retrieval {a.retrieval:.3f} "
        f"(chance {a.retrieval_chance:.3f})  {row.seconds:.0f} s"
    )
    if oh is not None:
        after = oh.source_one_step_after
        text += f" | Oh on {row.budget}: {oh.mean_kstep:.5f}, source after {after:.5f}"
    return text


def _mean_std(values: list[float]) -> tuple[float, float]:
    return statistics.fmean(values), statistics.stdev(values) if len(values) > 1 else 0.0


def best_per_budget(rows: list[SweepRow]) -> dict[str, dict[str, JsonObject]]:
    """Per budget and target: the method with the lowest mean K-step error (mean over the
    seeds the rows hold), with its ratios; ``std`` is the sample std over ``seeds``."""
    groups: dict[tuple[int, str, str], list[SweepRow]] = {}
    for r in rows:
        groups.setdefault((r.budget, r.target, r.method), []).append(r)
    best: dict[str, dict[str, JsonObject]] = {}
    for (budget, target, method), mine in groups.items():
        mean, std = _mean_std([r.tem.mean_kstep for r in mine])
        here = best.setdefault(str(budget), {})
        if target in here and here[target]["mean_kstep"] <= mean:
            continue
        oh_full = [r.to_oh_full() for r in mine if r.oh_full]
        copy = [r.tem.mean_kstep / r.copy_last.mean_kstep for r in mine if r.copy_last]
        here[target] = {
            "method": method,
            "mean_kstep": round(mean, 6),
            "std": round(std, 6),
            "seeds": sorted(r.seed for r in mine),
            "to_oh_full": round(statistics.fmean(oh_full), 3) if oh_full else None,
            "to_copy_last": round(statistics.fmean(copy), 3) if copy else None,
            "alignment": round(statistics.fmean(r.alignment.latent for r in mine), 3),
        }
    return best


def auto_table(rows: list[SweepRow], protocol: str, commit: str, command: str) -> JsonObject:
    """What ``adapt.method: auto`` reads (training/auto_methods.json): per row the seed, the
    target, the method, the budget and TEM's mean K-step error over oh_full's, with where they
    came from. ``auto`` averages a method's ratio over every row of its budget, so rows of
    several seeds choose by the mean over seeds and targets."""
    kept = [r for r in rows if r.oh_full is not None]
    if not kept:
        raise TemContinualError("auto table: no row has an oh_full reference")
    return {
        "protocol": protocol,
        "commit": commit,
        "command": command,
        "seeds": sorted({r.seed for r in kept}),
        "rows": [
            {
                "seed": r.seed,
                "target": r.target,
                "method": r.method,
                "budget": r.budget,
                "to_oh_full": round(r.to_oh_full(), 6),
            }
            for r in kept
        ],
    }
