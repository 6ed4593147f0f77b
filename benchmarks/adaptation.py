"""Adaptation methods against target data: what each method buys for how much target data.

For each target of a protocol and each (method, budget): adapt a head Θ_Y on the frozen core
(budget 0: the zero-interaction methods `paper`, `colour` and `adversarial`, from the target's
first observation; budget N > 0: `dynamics`, from the target's first N transitions), then score
it on the target's test trajectories: one-step and K-step error (MSE per pixel in [0, 1])
against copy-last-frame, the unadapted source Oh model and the oh_full reference (as the
protocol's `baseline.oh_full` defines it); the latent alignment, nearest-latent retrieval (with
chance levels) and the translation error over pose-paired frames; seconds. Beside each budget
N > 0, the source Oh model fine-tuned on the same N transitions with as many updates as on the
full D_T: its target error and its source error afterwards (forgetting; TEM's source error
cannot change, the core and Θ_X are frozen, and is checked).

    flock /tmp/tem-cpu.lock python benchmarks/adaptation.py protocols/quick.yaml \\
        [--targets target1,target3] [--budgets 0,10,50,200,1000] \\
        [--methods paper,colour,adversarial,dynamics,dynamics:colour] \\
        [--store DIR] [--run RUN_DIR] [--oh-targets target1]

`--run` shares a `tem-continual run` output folder: its source model and Oh baselines are
reused, and the data-efficiency curve is added to its report. Every finished row and Oh model
is kept under --out, so an interrupted benchmark resumes. Writes rows.json,
data_efficiency.png and one translation strip per row (strips/: target frames y, G_X(F_Y(y)),
the pose-paired source frames x) into --out; ends with one JSON line of the best figures per
budget.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

from tem_continual.evaluation.alignment import alignment, translation_strip
from tem_continual.evaluation.continual import score, score_copy_last
from tem_continual.evaluation.efficiency import attach_to_report, plot_curve
from tem_continual.evaluation.report import save_png
from tem_continual.family import EnvironmentFamily
from tem_continual.protocol import load_protocol
from tem_continual.runner import ContinualRunner
from tem_continual.store import HeadStore
from tem_continual.trainers import OhTrainer, TEMTrainer, load_oh, save_oh

ZERO = ("paper", "colour", "adversarial")
DEFAULT_METHODS = "paper,colour,adversarial,adversarial:colour,dynamics,dynamics:colour"


def _short(s: dict) -> dict:
    return {
        "one_step": s["one_step"],
        "mean_kstep": s["mean_kstep"],
        "last_step": s["kstep"][-1],
        "kstep": s["kstep"],
    }


def _first(d_t, n: int):
    return dataclasses.replace(
        d_t,
        obs=d_t.obs[:n],
        actions=d_t.actions[:n],
        next_obs=d_t.next_obs[:n],
        poses=d_t.poses[:n],
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("protocol")
    ap.add_argument("--targets", default=None, help="comma-separated; default: every target")
    ap.add_argument("--budgets", default="0,10,50,200,1000")
    ap.add_argument(
        "--methods",
        default=DEFAULT_METHODS,
        help="adapt.method names; 'name:colour' trains only colour maps around the source head",
    )
    ap.add_argument(
        "--store", default=None, help="store for the source model (default: a folder in --out)"
    )
    ap.add_argument("--run", default=None, help="a `tem-continual run` --out folder to share")
    ap.add_argument(
        "--oh-targets",
        default=None,
        help="comma-separated targets that get the Oh curve (default: all; '' for none)",
    )
    ap.add_argument(
        "--oh-only",
        action="store_true",
        help="only fine-tune (and keep) the Oh models of the budgets, e.g. in a second process",
    )
    ap.add_argument(
        "--assemble",
        action="store_true",
        help="train nothing: gather the rows and Oh models earlier calls kept, write the outputs",
    )
    ap.add_argument(
        "--tem-only",
        action="store_true",
        help="only adapt (and keep) the TEM rows; a later call adds the references and Oh",
    )
    ap.add_argument("--out", default=None)
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()

    p = load_protocol(args.protocol)
    out = Path(args.out or f"runs/adaptation-{p.name}")
    (out / "rows").mkdir(parents=True, exist_ok=True)
    (out / "oh").mkdir(parents=True, exist_ok=True)
    store = HeadStore(args.store or out / "store")
    progress = not args.quiet
    family = EnvironmentFamily(p, progress=progress)
    tem_trainer, oh_trainer = TEMTrainer(p, progress), OhTrainer(p, progress)
    run_dir = Path(args.run) if args.run else out / "run"
    runner = ContinualRunner(p, store, family, tem_trainer, oh_trainer, run_dir)
    t = time.perf_counter()
    src = runner.learn_source()
    print(
        f"source model: core {src['core_id'][:12]}, head v{src['tem_version']} "
        f"({'reused' if src['tem_reused'] else 'trained'}; {time.perf_counter() - t:.0f} s)"
    )
    source = store.load(src["env"], src["tem_version"])
    oh_source_path = runner.state.baseline_path("finetuned", "0")
    source_test = family.test(p.source.name)
    source_obs = family.observations(p.source.name)
    tem_source_before = score(source, source_test.frames, source_test.actions)
    oh_source_score = score(load_oh(oh_source_path), source_test.frames, source_test.actions)

    order = [s.name for s in p.sequence]
    targets = args.targets.split(",") if args.targets else order[1:]
    oh_targets = set(targets) if args.oh_targets is None else set(args.oh_targets.split(","))
    budgets = [int(b) for b in args.budgets.split(",")]
    methods = args.methods.split(",")

    def oh_on(env: str, d_t, n: int) -> Path:
        """The source Oh model fine-tuned on the first n transitions (kept under --out)."""
        if n == len(d_t) and p.baseline.oh_full == "finetuned" and order.index(env) == 1:
            chain = runner.state.baseline_path("finetuned", "1")
            if chain.exists():  # the chain's first fine-tune is this very recipe
                return chain
        path = out / "oh" / f"{env}-{n}.safetensors"
        if not path.exists() and not args.assemble:
            oh = load_oh(oh_source_path)
            oh_trainer.finetune(oh, _first(d_t, n), seed=p.seed + 11, samples_per_epoch=len(d_t))
            save_oh(oh, path)
        return path

    def references(env: str, test, d_t) -> dict:
        """copy_last, oh_unadapted and oh_full on the target's test trajectories."""
        refs = {
            "copy_last": _short(score_copy_last(test.frames, test.actions)),
            "oh_unadapted": _short(score(load_oh(oh_source_path), test.frames, test.actions)),
        }
        full_path = runner.oh_full_path(order.index(env), env)
        if not full_path.exists() and args.assemble:
            raise SystemExit(f"{env}: no oh_full model at {full_path}; run without --assemble")
        if not full_path.exists():
            if p.baseline.oh_full == "finetuned":
                full_path = oh_on(env, d_t, len(d_t))  # the chain's step, started from the source
            else:
                full_path.parent.mkdir(parents=True, exist_ok=True)
                save_oh(oh_trainer.train(d_t, seed=p.seed + 7), full_path)
        refs["oh_full"] = _short(score(load_oh(full_path), test.frames, test.actions))
        print(
            f"\n{env}: copy-last {refs['copy_last']['mean_kstep']:.5f}  "
            f"oh_unadapted {refs['oh_unadapted']['mean_kstep']:.5f}  "
            f"oh_full {refs['oh_full']['mean_kstep']:.5f} (mean K-step MSE)"
        )
        return refs

    if args.oh_only:
        for env in targets:
            if env in oh_targets:
                d_t = family.transitions(env)
                for n in (b for b in budgets if 0 < b <= len(d_t)):
                    print(f"{env}: Oh fine-tuned on {n}: {oh_on(env, d_t, n)}", flush=True)
        return

    rows = []
    for env in targets:
        test = family.test(env)
        paired = family.paired_source(env)
        d_t = family.transitions(env)
        refs = {} if args.tem_only else references(env, test, d_t)
        for budget in budgets:
            chosen = [m for m in methods if (m.split(":")[0] in ZERO) == (budget == 0)]
            if budget > len(d_t):
                print(f"  budget {budget}: skipped, D_T has {len(d_t)} transitions")
                continue
            oh_row = None
            if (
                budget > 0
                and env in oh_targets
                and not args.tem_only
                and oh_on(env, d_t, budget).exists()
            ):
                t = time.perf_counter()
                oh = load_oh(oh_on(env, d_t, budget))
                oh_row = _short(score(oh, test.frames, test.actions))
                oh_row["source_one_step_after"] = score(
                    oh, source_test.frames, source_test.actions
                )["one_step"]
                oh_row["seconds"] = round(time.perf_counter() - t, 2)
            for method in chosen:
                cached = out / "rows" / f"{env}-{method.replace(':', '_')}-{budget}.json"
                if cached.exists():
                    row = json.loads(cached.read_text())
                elif args.assemble:
                    continue
                else:
                    row = _adapt_row(
                        p, source, source_obs, d_t, test, paired, env, method, budget, progress
                    )
                    strip = out / "strips" / f"{cached.stem}.png"
                    save_png(row.pop("strip"), strip)
                    after = score(source, source_test.frames, source_test.actions)
                    row["tem_source_unchanged"] = (
                        after["predictions_sha256"] == tem_source_before["predictions_sha256"]
                    )
                    cached.write_text(json.dumps(row, indent=1) + "\n")
                row.update(refs)
                if oh_row is not None:
                    row["oh_finetuned"] = oh_row
                rows.append(row)
                _print_row(row, oh_row, oh_source_score)
    if args.tem_only:
        return

    (out / "rows.json").write_text(json.dumps(rows, indent=1) + "\n")
    plot_curve(rows, out / "data_efficiency.png")
    if args.run and attach_to_report(run_dir, rows):
        print(f"data-efficiency curve added to {run_dir / 'report.md'}")
    best: dict[str, dict] = {}
    for budget in budgets:
        here = [r for r in rows if r["budget"] == budget]
        per_target = {}
        for env in targets:
            mine = [r for r in here if r["target"] == env]
            if mine:
                b = min(mine, key=lambda r: r["tem"]["mean_kstep"])
                per_target[env] = {
                    "method": b["method"],
                    "mean_kstep": round(b["tem"]["mean_kstep"], 6),
                    "to_oh_full": round(b["tem"]["mean_kstep"] / b["oh_full"]["mean_kstep"], 3),
                    "to_copy_last": round(b["tem"]["mean_kstep"] / b["copy_last"]["mean_kstep"], 3),
                    "alignment": round(b["alignment"]["latent"], 3),
                }
        if per_target:
            best[str(budget)] = per_target
    print(
        json.dumps(
            {
                "protocol": p.name,
                "best": best,
                "tem_source_unchanged": all(r["tem_source_unchanged"] for r in rows),
            }
        )
    )


def _print_row(row: dict, oh_row: dict | None, oh_source_score: dict) -> None:
    s, a = row["tem"], row["alignment"]
    oh_txt = ""
    if oh_row is not None:
        oh_txt = (
            f" | Oh fine-tuned on {row['budget']}: {oh_row['mean_kstep']:.5f}, source 1-step "
            f"{oh_source_score['one_step']:.5f} -> {oh_row['source_one_step_after']:.5f}"
        )
    print(
        f"  {row['target']:<8} {row['method']:<18} N={row['budget']:<5} "
        f"1-step {s['one_step']:.5f}  K-step {s['mean_kstep']:.5f}  last {s['last_step']:.5f}  "
        f"align {a['latent']:.3f} (chance {a['latent_chance']:.3f})  "
        f"retrieval {a['retrieval']:.3f} (chance {a['retrieval_chance']:.3f})  "
        f"{row['seconds']:.0f} s{oh_txt}",
        flush=True,
    )


def _adapt_row(p, source, source_obs, d_t, test, paired, env, method, budget, progress) -> dict:
    """Adapt one head with (method, budget) and score it; the row without references."""
    base, _, head = method.partition(":")
    cfg = dataclasses.replace(p.adapt, method=base, transitions=budget, head=head or "full")
    trainer = TEMTrainer(dataclasses.replace(p, adapt=cfg), progress)
    t = time.perf_counter()
    adaptation = trainer.adapt(source, source_obs, d_t, step=1)
    seconds = time.perf_counter() - t
    model = source.with_head(adaptation.head)
    return {
        "strip": translation_strip(source, model, paired.frames, test.frames),
        "target": env,
        "method": method,
        "budget": budget,
        "tem": _short(
            score(model, test.frames, test.actions, p.evaluation.unroll, p.evaluation.context)
        ),
        "alignment": alignment(source, model, paired.frames, test.frames, seed=p.seed),
        "seconds": round(seconds, 2),
    }


if __name__ == "__main__":
    main()
