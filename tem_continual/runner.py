"""Continual prediction (paper section III-B, Algorithm 2), resumable.

    learn the source model (core + Θ_X) on D^X_T, or reuse it from the store
    for each target Y_i in the sequence:
        adapt: train Θ_{Y_i} with Algorithm 1 (core and stored heads frozen)
        store: put Θ_{Y_i} into the HeadStore as a new version
        re-test: every environment so far, each model loaded back from the store
    the forgetting baseline walks the same sequence: the Oh model trained on the source, then
    fine-tuned on each target's D_T, re-tested on every previous environment after each step

Once the source is learnt, the targets' heads depend on the source only, so the runner adapts
them as independent pieces (and the oh_full references, the re-tests of every step and the
unseen looks' from-scratch references); only the baseline's fine-tuning chain runs in order.
Every model trained here keeps epoch checkpoints while it trains (``training/resume.py``), so
a kill loses at most an epoch of it. Each finished step is written to
``<out>/steps/step-<i>.json`` (a :class:`StepRecord`, atomically) and the baseline's weights to
``<out>/baseline/`` (:class:`BaselineChain`); a rerun of the same protocol skips finished steps,
and heads already stored by this run are found by their recorded ``run_key`` instead of being
adapted again, so an interrupted run ends with the same report as an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tem_continual.atomic import write_atomic
from tem_continual.baselines import BaselineChain
from tem_continual.errors import TemContinualError
from tem_continual.evaluation.alignment import alignment, translation_strip
from tem_continual.evaluation.continual import references, score, score_copy_last
from tem_continual.evaluation.metrics import unroll_predictions
from tem_continual.evaluation.plots import trajectory_strip_png
from tem_continual.evaluation.records import (
    AdaptationSummary,
    Alignment,
    HeadSize,
    Report,
    StepRecord,
    StepScores,
    UnseenLook,
    from_json,
    read_record,
    to_json,
)
from tem_continual.evaluation.report import build_report, save_png, write_report
from tem_continual.executor import task_log
from tem_continual.family import EnvironmentFamily
from tem_continual.models.base import to_float
from tem_continual.models.oh import OhModel
from tem_continual.models.tem import TEM
from tem_continual.protocol import Protocol
from tem_continual.seeds import seed_for
from tem_continual.trainers import LOOK_FRAMES, OhTrainer, TEMTrainer
from tem_continual.training.adapt import resolve
from tem_continual.training.resume import resumable
from tem_continual.typed import JsonObject, to_mapping

RUN_SECTIONS = (
    "scenario",
    "sequence",
    "data",
    "model",
    "training",
    "baseline",
    "adapt",
    "evaluation",
    "family",
)


def run_key(protocol: Protocol) -> str:
    """What finds this run's stored heads and steps: a hash of every section that decides them,
    with ``adapt.method: auto`` hashed as what it resolves to (a table measured again between an
    interrupted run and its resume must not mix heads of two methods under one key).
    ``evaluation.unseen_oh_full`` decides no head and no step (only an extra reference on the
    unseen looks, which ``unseen`` adds to kept scores), so it is left out: a run made before
    the key existed keeps its key and can be resumed or extended."""
    resolved = protocol.with_changes(adapt=resolve(protocol.adapt))
    return resolved.settings_hash(*RUN_SECTIONS, omit={"evaluation": ("unseen_oh_full",)})


SOURCE_SECTIONS = ("scenario", "data", "model", "training", "family")


def _write_json(path: Path, data: Any) -> None:
    write_atomic(path, json.dumps(data, indent=1, sort_keys=True).encode())


SEEDS_MARKER = "seeds.json"


def claim_seeds_folder(out: Path, protocol: Protocol, seeds: Sequence[int]) -> None:
    """Mark ``out`` as one run of several seeds (``seed-<s>/`` inside, each a run of its own),
    or refuse it when it holds a single run, another seed list or other settings: reusing a
    folder must never overwrite one summary with another's."""
    marker = out / SEEDS_MARKER
    wants = {
        "protocol": protocol.name,
        "seeds": list(seeds),
        "run_keys": {str(s): run_key(protocol.for_seed(s)) for s in seeds},
    }
    if (out / "run.json").exists():
        raise TemContinualError(
            f"{out}: holds a single run (run.json); a run of seeds {list(seeds)} needs another "
            "--out, or remove that folder"
        )
    if marker.exists():
        try:
            had = json.loads(marker.read_text())
        except (OSError, ValueError) as exc:
            raise TemContinualError(f"{marker}: unreadable seeds marker ({exc})") from None
        if had != wants:
            what = f"seeds {had.get('seeds')}" if isinstance(had, dict) else "another seed list"
            raise TemContinualError(
                f"{out}: holds a run of {what} with other settings or seeds than this "
                f"protocol's (seeds {list(seeds)}); choose another --out or remove that folder"
            )
        return
    out.mkdir(parents=True, exist_ok=True)
    _write_json(marker, wants)


class RunState:
    """The finished steps of one run in its output folder."""

    def __init__(self, out: Path, run_key: str, protocol_name: str) -> None:
        self.out = out
        self.run_key = run_key
        if (out / SEEDS_MARKER).exists():
            raise TemContinualError(
                f"{out}: holds a run of several seeds ({SEEDS_MARKER}); a single run needs "
                "another --out, or remove that folder"
            )
        marker = out / "run.json"
        if marker.exists():
            try:
                recorded = json.loads(marker.read_text()).get("run_key")
            except (OSError, ValueError, AttributeError) as exc:
                raise TemContinualError(f"{marker}: unreadable run marker ({exc})") from None
            if recorded != run_key:
                raise TemContinualError(
                    f"{out}: holds a run of different protocol settings (run key {recorded}, "
                    f"this protocol's is {run_key}); choose another --out or remove that folder"
                )
        else:
            _write_json(marker, {"run_key": run_key, "protocol": protocol_name})

    def step_path(self, i: int) -> Path:
        return self.out / "steps" / f"step-{i}.json"

    def load(self, i: int) -> StepRecord | None:
        path = self.step_path(i)
        return read_record(StepRecord, path) if path.exists() else None

    def save(self, record: StepRecord) -> None:
        _write_json(self.step_path(record.step), to_json(record))


@dataclass(frozen=True)
class RunContext:
    """How another process rebuilds this run's runner: plain data a Ray task carries.

    ``store`` is the location as the user gave it (a folder or a database URL, secrets
    included: it travels to the workers, never into a message), made absolute for folders.
    ``progress``: whether a piece draws its progress bars, into its own log under
    ``<out>/tasks/`` (executor.task_log), as ``--quiet`` leaves it.
    """

    protocol: Protocol
    store: str
    blob_dir: str | None
    out: str
    progress: bool = False

    def runner(self, progress: bool = False) -> ContinualRunner:
        from tem_continual.store import HeadStore

        p = self.protocol
        store = HeadStore(self.store, blob_dir=self.blob_dir, create=True)
        try:
            return ContinualRunner(
                p,
                store,
                EnvironmentFamily(p, progress=progress),
                TEMTrainer(p, progress=progress),
                OhTrainer(p, progress=progress),
                Path(self.out),
            )
        except BaseException:  # a worker is reused: it must not keep the store's engine
            store.close()
            raise


def run_piece(context: RunContext, piece: str, args: tuple[Any, ...], item: int) -> Any:
    """One independent piece of a run (``adapt_target``, ``retest_step``,
    ``unseen_reference``) in this process,
    its progress in ``<out>/tasks/<piece>-<item>.log``."""
    with task_log(context.out, f"{piece}-{item}", context.progress) as progress:
        runner = context.runner(progress)
        try:
            return getattr(runner, piece)(item, *args)
        finally:
            runner.store.close()


def run_seed(context: RunContext) -> JsonObject:
    """One seed's whole run in this process, its report written into its own folder and
    returned as JSON: the piece a protocol's ``seeds:`` fan out to when the executor runs
    pieces elsewhere (each seed then runs serially inside its task)."""
    with task_log(context.out, "seed", context.progress) as progress:
        runner = context.runner(progress)
        try:
            return to_json(runner.write_report(runner.run()))
        finally:
            runner.store.close()


class ContinualRunner:
    """Algorithm 2 over ``protocol.sequence``, with its collaborators handed in.

    ``executor`` (executor.py) runs the independent pieces: the targets' heads (with their
    oh_full references), the re-tests and the unseen looks' from-scratch references. Serial
    executors call this runner's own methods; any other rebuilds a runner from ``context`` in
    each task, so it needs one.
    """

    def __init__(
        self,
        protocol: Protocol,
        store: Any,
        family: EnvironmentFamily,
        tem_trainer: TEMTrainer,
        oh_trainer: OhTrainer,
        out: Path,
        *,
        on_step: Callable[[int, str, StepRecord], None] | None = None,
        executor: Any = None,
        context: RunContext | None = None,
    ) -> None:
        self.protocol = protocol
        self.store = store
        self.family = family
        self.tem_trainer = tem_trainer
        self.oh_trainer = oh_trainer
        self.out = Path(out)
        self.run_key = run_key(protocol)
        self.state = RunState(self.out, self.run_key, protocol.name)
        self.baselines = BaselineChain(self.out, protocol, oh_trainer)
        self.on_step = on_step
        self.executor = executor
        self.context = context
        if executor is not None and not self._local and context is None:
            raise TemContinualError(
                f"the {executor.name} executor runs pieces in other processes: "
                "ContinualRunner needs a RunContext (context=) to rebuild itself there"
            )

    # Algorithm 2 ---------------------------------------------------------------------
    def run(self) -> list[StepRecord]:
        """Run (or resume) every step; returns the step records, in sequence order."""
        envs = self.family.names
        done = {
            i: self._checked(r) for i in range(len(envs)) if (r := self.state.load(i)) is not None
        }
        todo = [i for i in range(len(envs)) if i not in done]
        if todo:
            source = done[0] if 0 in done else self.prepare_source()
            steps = {0: source}
            targets = [i for i in todo if i > 0]
            for i, record in zip(targets, self._each(self.adapt_target, targets), strict=True):
                steps[i] = record
            for i in targets:
                steps[i] = steps[i].with_seconds(**self.train_baselines(i))
            # each piece keeps its step's record as soon as it is re-tested (in a Ray worker
            # too), so a failure or an interruption loses only the steps not yet finished
            for i, record in zip(todo, self._each(self.retest_step, todo, steps), strict=True):
                done[i] = record
        records = [done[i] for i in range(len(envs))]
        if self.on_step is not None:
            for i, record in enumerate(records):
                self.on_step(i, record.env, record)
        return records

    def _checked(self, record: StepRecord) -> StepRecord:
        """A step record read back from the run folder, refused unless the store open now holds
        the head it names, on its core and (a target's) stored by this run's step: a folder
        reused with another --store would report one store's scores beside another's models."""
        where = self.state.step_path(record.step)
        try:
            info = self.store.show(record.env, record.tem_version)
        except TemContinualError as exc:
            raise TemContinualError(
                f"{where}: names {record.env} v{record.tem_version}, which this store cannot give "
                f"({exc}); run with the store this folder was made with, or another --out"
            ) from None
        prov = info.provenance
        mine = record.step == 0 or (prov.get("run_key"), prov.get("step")) == (
            self.run_key,
            record.step,
        )
        if info.deleted or info.core_id != record.core_id or not mine:
            what = "deleted" if info.deleted else "another run's head"
            raise TemContinualError(
                f"{where}: names {record.env} v{record.tem_version}, which in this store is "
                f"{what} (core {info.core_id[:12]}, the record's {record.core_id[:12]}); run with "
                "the store this folder was made with, or another --out"
            )
        return record

    @property
    def _local(self) -> bool:
        return self.executor is None or self.executor.name == "serial"

    def _each(self, piece: Callable[..., Any], items: list[int], *args: Any) -> list[Any]:
        """Independent pieces of the run, one per item, results in order."""
        if not items:
            return []
        if self.executor is None:
            return [piece(i, *args) for i in items]
        if self._local:
            return self.executor.map(lambda i: piece(i, *args), items, name=piece.__name__)
        assert self.context is not None  # checked in __init__
        fn = functools.partial(run_piece, self.context, piece.__name__, args)
        gpus = self.executor.gpus_per_task(self.protocol.device)
        return self.executor.map(fn, items, num_cpus=1, num_gpus=gpus, name=piece.__name__)

    def write_report(self, steps: list[StepRecord]) -> Report:
        """Draw the predicted trajectories (Fig. 10) and write report.json and report.md."""
        ev = self.protocol.evaluation
        finetuned = self.baselines.finetuned(len(steps) - 1)
        heads = {}
        core_params = 0
        for record in steps:
            env = record.env
            model = self.store.load(env, record.tem_version)
            split = model.parameter_split()
            heads[env] = HeadSize(version=record.tem_version, params=split["head"])
            core_params = split["core"]
            test = self.family.test(env)
            n = min(ev.strips, len(test.frames))
            if n == 0:
                continue
            frames, actions = test.frames[:n], test.actions[:n]
            tem_pred = unroll_predictions(
                model, frames, actions, unroll=ev.unroll, context=ev.context
            )
            preds = {
                "TEM": tem_pred,
                "Oh fine-tuned (end)": unroll_predictions(
                    finetuned, frames, actions, context=ev.context
                ),
            }
            trajectory_strip_png(
                np.asarray(frames)[:, ev.context - 1 :],
                preds,
                self.out / "figures" / f"trajectories-{env}.png",
                steps=ev.strip_steps,
                trajectories=n,
            )
        a = resolve(self.protocol.adapt)
        adaptation = AdaptationSummary(
            head=a.head,
            method=a.method,
            target_observations=a.target_observations,
            transitions=a.transitions,
        )
        report = build_report(
            self.protocol.name,
            steps,
            heads,
            core_params,
            adaptation,
            unroll=ev.unroll,
            unseen=self.unseen(),
        )
        write_report(report, self.out)
        return report

    # Step 0: the source ----------------------------------------------------------------
    def source_key(self) -> str:
        """What decides the source model: its settings and its data."""
        data_hash = self.family.dataset_hashes[self.protocol.source.name]
        return f"{self.protocol.settings_hash(*SOURCE_SECTIONS)}:{data_hash}"

    def prepare_source(self) -> StepRecord:
        """Collect every dataset, then learn the source model (or find it in the store) and
        the source Oh model: everything the targets' pieces need. Not yet re-tested."""
        name = self.protocol.source.name
        seconds: dict[str, float] = {}
        t = time.perf_counter()
        for env in self.family.names:
            self.family.transitions(env)
            self.family.test(env)
        transitions = self.family.transitions(name)
        obs = self.family.observations(name)
        looks = self.family.look_frames() if self.protocol.family is not None else None
        for env in self.family.unseen_names:
            self.family.test(env)
        seconds["collect"] = round(time.perf_counter() - t, 3)
        key = self.source_key()
        found = self.store.find_source(key, name)
        if found is not None:
            core_id, version = found
            reused = True
            if looks is not None:  # a run killed between the source and its family's heads
                self.store_family_heads(self.store.load(name, version), core_id, looks)
        else:
            t = time.perf_counter()
            if looks is not None and not self.protocol.model.look_dim:
                # one shared head under randomisation: phase I sees every look's frames
                obs = looks.flatten(0, 1)
            with resumable(self.out / "resume" / "tem-source"):  # a kill loses an epoch at most
                keyed = self.protocol.model.localiser == "edges"
                wider = self.family.localiser_frames() if keyed else None
                model = self.tem_trainer.train_source(obs, transitions, looks, wider)
            seconds["tem_source"] = round(time.perf_counter() - t, 3)
            core_id = self.store.save_core(model, key=key, tags=self.core_provenance())
            version = self.store.save_head(
                name,
                model,
                core_id,
                protocol=self.protocol.to_dict(),
                provenance=self.provenance(name, "source", len(transitions.actions), 0),
            )
            self.store_family_heads(model, core_id, looks)
            reused = False
        oh_seconds = self.baselines.ensure_source(transitions, seed=self._seed("oh_source"))
        if oh_seconds:
            seconds["oh_source"] = oh_seconds
        return StepRecord(
            env=name,
            step=0,
            core_id=core_id,
            tem_version=version,
            tem_reused=reused,
            seconds=seconds,
        )

    def core_provenance(self) -> JsonObject:
        """What the core was trained over, kept in its tags: the family (seed, M, light, the
        drawn looks' appearances) or the source look alone."""
        fam = self.protocol.family
        if fam is None:
            return {"family": None}
        looks = {n: to_mapping(self.family.spec(n).appearance) for n in self.family.look_names}
        return {"family": {**to_mapping(fam), "drawn_looks": looks}}

    def store_family_heads(self, model: TEM, core_id: str, looks: Any) -> None:
        """A family core's own looks, each stored once as a version of its look: the head the
        core makes from the look's first frames (a plain core's family shares the source head).
        Looks already stored on this core are skipped, so a resumed run completes the set."""
        if looks is None:
            return
        for m, env in enumerate(self.family.look_names, start=1):
            if self.store.find_head(env, core_id=core_id, method="family") is not None:
                continue  # stored already (a resumed run)
            frames = to_float(looks[m, :LOOK_FRAMES])
            head = model.look_head(frames) if model.core.looks is not None else model.clone_head()
            self.store.save_head(
                env,
                model.with_head(head),
                core_id,
                protocol=self.protocol.to_dict(),
                provenance=self.provenance(env, "family", LOOK_FRAMES, 0),
            )

    # Steps 1..n: the targets --------------------------------------------------------------
    def adapt_target(self, i: int) -> StepRecord:
        """Target i's head from the source alone (or found in the store), and its oh_full."""
        env = self.family.names[i]
        source = self.source_record()
        seconds: dict[str, float] = {}
        transitions = self.family.transitions(env)
        source_obs = self.family.observations(self.protocol.source.name)
        version = self.store.find_head(  # on this source's core, cloned from this source head
            env,
            core_id=source.core_id,
            run_key=self.run_key,
            step=i,
            cloned_from=f"{source.env}@{source.tem_version}",
        )
        if version is None:
            t = time.perf_counter()
            source_model = self.store.load(source.env, source.tem_version)
            adaptation = self.tem_trainer.adapt(source_model, source_obs, transitions, step=i)
            seconds["adapt"] = round(time.perf_counter() - t, 3)
            model = source_model.with_head(adaptation.head)
            version = self.store.save_head(
                env,
                model,
                source.core_id,
                protocol=self.protocol.to_dict(),
                provenance=self.provenance(
                    env,
                    adaptation.method,
                    adaptation.target_observations,
                    adaptation.transitions,
                    step=i,
                    cloned_from=f"{source.env}@{source.tem_version}",
                ),
            )
        oh_full = self.baselines.ensure_oh_full(
            i, env, transitions, seed=self._seed("oh_full", step=i)
        )
        if oh_full:
            seconds["oh_full"] = oh_full
        return StepRecord(
            env=env, step=i, core_id=source.core_id, tem_version=version, seconds=seconds
        )

    def source_record_or_learn(self) -> StepRecord:
        """The source's step record if this run has one, else :meth:`prepare_source`."""
        return self.state.load(0) or self.prepare_source()

    def train_references(self, i: int) -> None:
        """Make target i's oh_full exist (with ``oh_full: finetuned``, the chain up to i)."""
        env = self.family.names[i]
        if self.protocol.baseline.oh_full == "finetuned":
            for j in range(1, i + 1):
                self.train_baselines(j)
        else:
            self.baselines.ensure_oh_full(
                i, env, self.family.transitions(env), seed=self._seed("oh_full", step=i)
            )

    def train_baselines(self, i: int) -> dict[str, float]:
        """The forgetting baseline's step i: fine-tune the chain on target i (in order)."""
        env = self.family.names[i]
        seconds = self.baselines.ensure_finetuned(
            i, self.family.transitions(env), seed=self._seed("oh_finetune", step=i)
        )
        return {"oh_finetune": seconds} if seconds else {}

    def source_record(self) -> StepRecord:
        """The source's step record: from the run folder, else from the store by its key."""
        record = self.state.load(0)
        if record is not None:
            return record
        found = self.store.find_source(self.source_key(), self.protocol.source.name)
        if found is None:
            raise TemContinualError(
                f"{self.out}: the source model is not learnt yet; run prepare_source() first"
            )
        core_id, version = found
        return StepRecord(
            env=self.protocol.source.name, step=0, core_id=core_id, tem_version=version
        )

    # Looks nobody trained on -----------------------------------------------------------------
    def unseen(self) -> dict[str, UnseenLook]:
        """``evaluation.unseen_looks``: each look's head adapted from its first observation(s)
        with the protocol's method (core frozen, nothing stored), scored against copy-last, the
        source Oh model and (``evaluation.unseen_oh_full``) Oh trained from scratch on the
        look's own D_T. Each look's scores are kept in ``<out>/unseen.json`` as soon as they
        exist (the from-scratch Oh models under ``<out>/baseline/``), so a rerun scores only what
        is missing: a look not scored yet, or the from-scratch reference of a kept look.

        The from-scratch Oh models are independent pieces (:meth:`unseen_reference`), so an
        executor that runs pieces elsewhere trains them in parallel (at paper scale each is
        about an hour of one core); the heads and the scoring run here, look after look."""
        names = self.family.unseen_names
        if not names:
            return {}
        path = self.out / "unseen.json"
        kept: dict[str, UnseenLook] = {}
        if path.exists():
            try:
                raw = json.loads(path.read_text())
                kept = {k: from_json(UnseenLook, v, f"{path}: {k}") for k, v in raw.items()}
            except (OSError, ValueError, AttributeError) as exc:
                raise TemContinualError(
                    f"{path}: unreadable scores of the unseen looks ({exc}); remove it to redo"
                ) from None
        full = self.protocol.evaluation.unseen_oh_full

        @functools.cache
        def source() -> tuple[TEM, Any, OhModel]:  # loaded once, and only if a look needs one
            record = self.source_record()
            model: TEM = self.store.load(record.env, record.tem_version)
            obs = self.family.observations(self.protocol.source.name)
            return model, obs, self.baselines.source()

        if full:
            todo = [
                k
                for k, env in enumerate(names)
                if (kept.get(env) is None or kept[env].tem_to_oh_full is None)
                and not self.baselines.scratch_path(env).exists()
            ]
            self._each(self.unseen_reference, todo)
        out: dict[str, UnseenLook] = {}
        for k, env in enumerate(names):
            look = kept.get(env)
            if look is None:
                look = self._unseen_look(k, env, *source())
            if full and look.tem_to_oh_full is None:
                look = self._with_scratch_reference(k, env, look)
            out[env] = look
            if out[env] is not kept.get(env):
                _write_json(path, {n: to_json(v) for n, v in {**kept, **out}.items()})
        return out

    def _unseen_look(
        self, k: int, env: str, source_model: TEM, source_obs: Any, source_oh: OhModel
    ) -> UnseenLook:
        """Unseen look k's head (zero interaction) scored against copy-last and the source Oh."""
        ev, cfg = self.protocol.evaluation, self.protocol.adapt
        need = max(cfg.target_observations, cfg.transitions)
        transitions = self.family.transitions(env, count=need)
        adaptation = self.tem_trainer.adapt(
            source_model, source_obs, transitions, step=len(self.family.names) + k
        )
        test = self.family.test(env)
        model = source_model.with_head(adaptation.head)
        curves = {
            "tem": score(model, test.frames, test.actions, ev.unroll, ev.context).kstep,
            "copy_last": score_copy_last(test.frames, test.actions, ev.context).kstep,
            "oh_unadapted": score(source_oh, test.frames, test.actions, context=ev.context).kstep,
        }
        mean = {name: float(np.mean(c)) for name, c in curves.items()}
        return UnseenLook(
            appearance=to_mapping(self.family.spec(env).appearance),
            method=adaptation.method,
            kstep=curves,
            mean_kstep=mean,
            tem_to_copy_last=mean["tem"] / max(mean["copy_last"], 1e-12),
            tem_to_oh_unadapted=mean["tem"] / max(mean["oh_unadapted"], 1e-12),
        )

    def _with_scratch_reference(self, k: int, env: str, look: UnseenLook) -> UnseenLook:
        """``look`` with Oh trained from scratch on the look's own D_T beside it; TEM's and the
        other references' scores are kept as they are."""
        ev = self.protocol.evaluation
        self.unseen_reference(k)
        test = self.family.test(env)
        curve = score(
            self.baselines.scratch(env), test.frames, test.actions, context=ev.context
        ).kstep
        mean = float(np.mean(curve))
        return dataclasses.replace(
            look,
            kstep={**look.kstep, "oh_full": curve},
            mean_kstep={**look.mean_kstep, "oh_full": mean},
            tem_to_oh_full=look.mean_kstep["tem"] / max(mean, 1e-12),
        )

    def unseen_reference(self, k: int) -> float:
        """Unseen look k's Oh model trained from scratch on its own D_T, kept under
        ``<out>/baseline/`` (a piece: nothing else depends on another look's); returns the
        seconds spent, 0.0 when it was kept."""
        env = self.family.unseen_names[k]
        seed = self._seed("oh_full", step=len(self.family.names) + k)
        return self.baselines.ensure_scratch(env, lambda: self.family.transitions(env), seed)

    # Re-testing ---------------------------------------------------------------------------
    def retest_step(self, i: int, steps: dict[int, StepRecord]) -> StepRecord:
        """Step i re-tested (:meth:`score_step`), its scores recorded in the store and its record
        saved in the run folder: one piece, so a finished step is kept wherever it ran."""
        record = self.score_step(i, steps)
        self.record_in_store(record)
        self.state.save(record)
        return record

    def score_step(self, i: int, steps: dict[int, StepRecord]) -> StepRecord:
        """Step i's scores: every environment so far, TEM loaded back from the store and the
        baseline chain's model after step i; the references and alignment on step i's env."""
        started = time.perf_counter()
        record = steps[i]
        unroll = self.protocol.evaluation.unroll
        context = self.protocol.evaluation.context
        finetuned = self.baselines.finetuned(i)
        tem_scores, oh_scores = {}, {}
        for j in range(i + 1):
            past = steps[j] if j in steps else self.state.load(j)
            if past is None:
                raise TemContinualError(f"{self.out}: step {j} has no record to re-test from")
            test = self.family.test(past.env)
            model = self.store.load(past.env, past.tem_version)
            tem_scores[past.env] = score(model, test.frames, test.actions, unroll, context)
            oh_scores[past.env] = score(finetuned, test.frames, test.actions, context=context)
        env = record.env
        test = self.family.test(env)
        if i == 0:
            oh_full, oh_unadapted = finetuned, finetuned
        else:
            oh_full, oh_unadapted = self.baselines.oh_full(i, env), self.baselines.source()
        d_t = self.family.transitions(env).obs
        refs = references(test.frames, test.actions, oh_full, oh_unadapted, context, d_t)
        found = None if i == 0 else self.align(env, record, steps.get(0))
        scores = StepScores(tem=tem_scores, finetuned=oh_scores, references=refs)
        record = record.with_scores(scores, found)
        return record.with_seconds(evaluate=round(time.perf_counter() - started, 3))

    def align(self, env: str, record: StepRecord, source: StepRecord | None) -> Alignment:
        """Latent alignment and translation error over pose-paired test frames."""
        source = source or self.source_record()
        source_model: TEM = self.store.load(source.env, source.tem_version)
        target_model: TEM = self.store.load(env, record.tem_version)
        y = self.family.test(env).frames
        x = self.family.paired_source(env).frames
        figures = alignment(source_model, target_model, x, y, seed=self._seed("alignment"))
        strip = translation_strip(source_model, target_model, x, y)
        save_png(strip, self.out / "figures" / f"alignment-{env}.png")
        return Alignment(**figures)

    # Bookkeeping -------------------------------------------------------------------------
    def _seed(self, stream: str, **index: int) -> int:
        return seed_for(stream, self.protocol.seed, **index)

    def provenance(
        self,
        env: str,
        method: str,
        observations: int,
        transitions: int,
        step: int = 0,
        cloned_from: str | None = None,
    ) -> JsonObject:
        spec = self.family.spec(env)
        return {
            "env_spec": spec.to_dict(),
            "spec_hash": spec.spec_hash(),
            "dataset_hash": self.family.dataset_hash(env),
            "method": method,
            "target_observations": observations,
            "target_transitions": transitions,
            "run_key": self.run_key,
            "step": step,
            "cloned_from": cloned_from,
        }

    def record_in_store(self, record: StepRecord) -> None:
        s = record.scored.tem[record.env]
        self.store.record_metrics(
            record.env,
            record.tem_version,
            {
                "protocol": self.protocol.name,
                "one_step_mse": s.one_step,
                "mean_kstep_mse": s.mean_kstep,
                "horizon": len(s.kstep),
            },
        )
