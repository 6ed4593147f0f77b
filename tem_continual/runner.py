"""Continual prediction (paper section III-B, Algorithm 2), resumable step by step.

    learn the source model (core + Θ_X) on D^X_T, or reuse it from the store
    for each target Y_i in the sequence:
        adapt: train Θ_{Y_i} with Algorithm 1 (core and stored heads frozen)
        store: put Θ_{Y_i} into the HeadStore as a new version
        re-test: every environment so far, each model loaded back from the store
    the forgetting baseline walks the same sequence: the Oh model trained on the source, then
    fine-tuned on each target's D_T, re-tested on every previous environment after each step

Each finished step is written to ``<out>/steps/step-<i>.json`` (atomically) and the baseline's
weights after it to ``<out>/baseline/``; a rerun of the same protocol skips finished steps, and
heads already stored by this run are found by their recorded ``run_key`` instead of being adapted
again, so an interrupted run ends with the same report as an uninterrupted one.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from tem_continual.atomic import write_atomic
from tem_continual.errors import TemContinualError
from tem_continual.evaluation.alignment import alignment, translation_strip
from tem_continual.evaluation.continual import score, score_copy_last
from tem_continual.evaluation.metrics import unroll_predictions
from tem_continual.evaluation.plots import trajectory_strip_png
from tem_continual.evaluation.report import build_report, save_png, write_report
from tem_continual.family import EnvironmentFamily
from tem_continual.models.tem import TEM
from tem_continual.protocol import Protocol
from tem_continual.trainers import OhTrainer, TEMTrainer, load_oh, save_oh
from tem_continual.training.adapt import resolve

RUN_SECTIONS = (
    "scenario",
    "sequence",
    "data",
    "model",
    "training",
    "baseline",
    "adapt",
    "evaluation",
)
SOURCE_SECTIONS = ("scenario", "data", "model", "training")


def _write_json(path: Path, data: Any) -> None:
    write_atomic(path, json.dumps(data, indent=1, sort_keys=True).encode())


class RunState:
    """The finished steps of one run in its output folder."""

    def __init__(self, out: Path, run_key: str, protocol_name: str) -> None:
        self.out = out
        self.run_key = run_key
        marker = out / "run.json"
        if marker.exists():
            try:
                recorded = json.loads(marker.read_text()).get("run_key")
            except (OSError, ValueError) as exc:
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

    def load(self, i: int) -> dict[str, Any] | None:
        path = self.step_path(i)
        if not path.exists():
            return None
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise TemContinualError(
                f"{path}: unreadable step record ({exc}); remove it to redo"
            ) from None

    def save(self, i: int, record: dict[str, Any]) -> None:
        _write_json(self.step_path(i), record)

    def baseline_path(self, kind: str, name: str) -> Path:
        return self.out / "baseline" / f"{kind}-{name}.safetensors"


class ContinualRunner:
    """Algorithm 2 over ``protocol.sequence``, with its collaborators handed in."""

    def __init__(
        self,
        protocol: Protocol,
        store: Any,
        family: EnvironmentFamily,
        tem_trainer: TEMTrainer,
        oh_trainer: OhTrainer,
        out: Path,
        *,
        on_step: Callable[[int, str, dict[str, Any]], None] | None = None,
    ) -> None:
        self.protocol = protocol
        self.store = store
        self.family = family
        self.tem_trainer = tem_trainer
        self.oh_trainer = oh_trainer
        self.out = Path(out)
        self.run_key = protocol.settings_hash(*RUN_SECTIONS)
        self.state = RunState(self.out, self.run_key, protocol.name)
        self.on_step = on_step

    # Algorithm 2 ---------------------------------------------------------------------
    def run(self) -> list[dict[str, Any]]:
        """Run (or resume) every step; returns the step records, in sequence order."""
        envs = self.family.names
        steps: list[dict[str, Any]] = []
        for i, env in enumerate(envs):
            record = self.state.load(i)
            if record is None:
                started = time.perf_counter()
                record = self.learn_source() if i == 0 else self.adapt_target(i, env, steps)
                record["scores"] = self.retest(i, steps, record)
                record["seconds"]["evaluate"] = round(
                    time.perf_counter() - started - sum(record["seconds"].values()), 3
                )
                self.record_in_store(record)
                self.state.save(i, record)
            steps.append(record)
            if self.on_step is not None:
                self.on_step(i, env, record)
        return steps

    def write_report(self, steps: list[dict[str, Any]]) -> dict[str, Any]:
        """Draw the predicted trajectories (Fig. 10) and write report.json and report.md."""
        ev = self.protocol.evaluation
        finetuned = load_oh(self.state.baseline_path("finetuned", str(len(steps) - 1)))
        heads = {}
        core_params = 0
        for record in steps:
            env = record["env"]
            model = self.store.load(env, record["tem_version"])
            split = model.parameter_split()
            heads[env] = {"version": record["tem_version"], "params": split["head"]}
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
        adaptation = {
            "head": a.head,
            "method": a.method,
            "target_observations": a.target_observations,
            "transitions": a.transitions,
        }
        report = build_report(self.protocol.name, steps, heads, core_params, adaptation)
        write_report(report, self.out)
        return report

    # Step 0: the source ----------------------------------------------------------------
    def source_key(self) -> str:
        """What decides the source model: its settings and its data."""
        data_hash = self.family.dataset_hashes[self.protocol.source.name]
        return f"{self.protocol.settings_hash(*SOURCE_SECTIONS)}:{data_hash}"

    def learn_source(self) -> dict[str, Any]:
        name = self.protocol.source.name
        seconds: dict[str, float] = {}
        t = time.perf_counter()
        transitions = self.family.transitions(name)
        obs = self.family.observations(name)
        self.family.test(name)
        seconds["collect"] = round(time.perf_counter() - t, 3)
        key = self.source_key()
        found = self.store.find_source(key, name)
        if found is not None:
            core_id, version = found
            reused = True
        else:
            t = time.perf_counter()
            model = self.tem_trainer.train_source(obs, transitions)
            seconds["tem_source"] = round(time.perf_counter() - t, 3)
            core_id = self.store.save_core(model, key=key)
            version = self.store.save_head(
                name,
                model,
                core_id,
                protocol=self.protocol.to_dict(),
                provenance=self.provenance(name, "source", len(transitions.actions), 0),
            )
            reused = False
        oh_path = self.state.baseline_path("finetuned", "0")
        if not oh_path.exists():
            t = time.perf_counter()
            oh = self.oh_trainer.train(transitions, seed=self.protocol.seed + 7)
            seconds["oh_source"] = round(time.perf_counter() - t, 3)
            save_oh(oh, oh_path)
        return {
            "env": name,
            "step": 0,
            "core_id": core_id,
            "tem_version": version,
            "tem_reused": reused,
            "seconds": seconds,
        }

    # Steps 1..n: the targets --------------------------------------------------------------
    def adapt_target(self, i: int, env: str, steps: list[dict[str, Any]]) -> dict[str, Any]:
        source = steps[0]
        seconds: dict[str, float] = {}
        t = time.perf_counter()
        transitions = self.family.transitions(env)
        source_obs = self.family.observations(self.protocol.source.name)
        seconds["collect"] = round(time.perf_counter() - t, 3)
        version = self.store.find_head(env, run_key=self.run_key, step=i)
        if version is None:
            t = time.perf_counter()
            source_model = self.store.load(source["env"], source["tem_version"])
            adaptation = self.tem_trainer.adapt(source_model, source_obs, transitions, step=i)
            seconds["adapt"] = round(time.perf_counter() - t, 3)
            model = source_model.with_head(adaptation.head)
            version = self.store.save_head(
                env,
                model,
                source["core_id"],
                protocol=self.protocol.to_dict(),
                provenance=self.provenance(
                    env,
                    adaptation.method,
                    adaptation.target_observations,
                    adaptation.transitions,
                    step=i,
                    cloned_from=f"{source['env']}@{source['tem_version']}",
                ),
            )
        prev = self.state.baseline_path("finetuned", str(i - 1))
        here = self.state.baseline_path("finetuned", str(i))
        if not here.exists():
            t = time.perf_counter()
            oh = self.oh_trainer.finetune(
                load_oh(prev), transitions, seed=self.protocol.seed + 7 + i
            )
            seconds["oh_finetune"] = round(time.perf_counter() - t, 3)
            save_oh(oh, here)
        full = self.oh_full_path(i, env)
        if not full.exists():
            t = time.perf_counter()
            save_oh(self.oh_trainer.train(transitions, seed=self.protocol.seed + 7), full)
            seconds["oh_full"] = round(time.perf_counter() - t, 3)
        return {
            "env": env,
            "step": i,
            "core_id": source["core_id"],
            "tem_version": version,
            "seconds": seconds,
        }

    def oh_full_path(self, i: int, env: str) -> Path:
        """Where step ``i``'s oh_full reference lives (``baseline.oh_full`` decides which)."""
        if self.protocol.baseline.oh_full == "finetuned":
            return self.state.baseline_path("finetuned", str(i))
        return self.state.baseline_path("oh_full", env)

    # Re-testing ---------------------------------------------------------------------------
    def retest(self, i: int, steps: list[dict[str, Any]], record: dict[str, Any]) -> dict[str, Any]:
        """Every environment so far: TEM loaded back from the store, the fine-tuned baseline."""
        unroll = self.protocol.evaluation.unroll
        context = self.protocol.evaluation.context
        done = [*steps, record]
        finetuned = load_oh(self.state.baseline_path("finetuned", str(i)))
        tem_scores, oh_scores = {}, {}
        for past in done:
            test = self.family.test(past["env"])
            model = self.store.load(past["env"], past["tem_version"])
            tem_scores[past["env"]] = score(model, test.frames, test.actions, unroll, context)
            oh_scores[past["env"]] = score(finetuned, test.frames, test.actions, context=context)
        env = record["env"]
        test = self.family.test(env)
        refs = {"copy_last": score_copy_last(test.frames, test.actions, context)}
        if i == 0:
            refs["oh_full"] = oh_scores[env]
            refs["oh_unadapted"] = oh_scores[env]
        else:
            refs["oh_full"] = score(
                load_oh(self.oh_full_path(i, env)), test.frames, test.actions, context=context
            )
            refs["oh_unadapted"] = score(
                load_oh(self.state.baseline_path("finetuned", "0")),
                test.frames,
                test.actions,
                context=context,
            )
            record["alignment"] = self.align(env, record, steps[0])
        return {"tem": tem_scores, "finetuned": oh_scores, "references": refs}

    def align(self, env: str, record: dict[str, Any], source: dict[str, Any]) -> dict[str, float]:
        """Latent alignment and translation error over pose-paired test frames."""
        source_model: TEM = self.store.load(source["env"], source["tem_version"])
        target_model: TEM = self.store.load(env, record["tem_version"])
        y = self.family.test(env).frames
        x = self.family.paired_source(env).frames
        figures = alignment(source_model, target_model, x, y, seed=self.protocol.seed)
        strip = translation_strip(source_model, target_model, x, y)
        save_png(strip, self.out / "figures" / f"alignment-{env}.png")
        return figures

    # Bookkeeping -------------------------------------------------------------------------
    def provenance(
        self,
        env: str,
        method: str,
        observations: int,
        transitions: int,
        step: int = 0,
        cloned_from: str | None = None,
    ) -> dict[str, Any]:
        spec = self.family.spec(env)
        return {
            "env_spec": spec.to_dict(),
            "spec_hash": spec.spec_hash(),
            "dataset_hash": self.family.dataset_hashes[env],
            "method": method,
            "target_observations": observations,
            "target_transitions": transitions,
            "run_key": self.run_key,
            "step": step,
            "cloned_from": cloned_from,
        }

    def record_in_store(self, record: dict[str, Any]) -> None:
        env = record["env"]
        s = record["scores"]["tem"][env]
        self.store.record_metrics(
            env,
            record["tem_version"],
            {
                "protocol": self.protocol.name,
                "one_step_mse": s["one_step"],
                "mean_kstep_mse": s["mean_kstep"],
                "horizon": len(s["kstep"]),
            },
        )
