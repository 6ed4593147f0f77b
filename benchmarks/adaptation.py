"""Adaptation methods against target data: what each method buys for how much target data.

For each target of a protocol and each (method, budget): adapt a head Θ_Y on the frozen core
(budget 0: the zero-interaction methods `paper` and `colour`, from the target's first
observation; budget N > 0: `dynamics`, from the target's first N transitions), then score it on
the target's test trajectories: one-step and K-step error (MSE per pixel in [0, 1]) against
copy-last-frame, the unadapted source Oh model and the Oh model trained on the target's full
D_T (oh_full); the latent alignment, nearest-latent retrieval (with chance levels) and the
translation error over pose-paired frames; seconds. Beside each budget N > 0, the source Oh
model fine-tuned on the same N transitions: its target error and its source error afterwards
(forgetting; TEM's source error cannot change, the core and Θ_X are frozen, and is checked).

    flock /tmp/tem-cpu.lock python benchmarks/adaptation.py protocols/quick.yaml \\
        [--targets target1,target3] [--budgets 0,10,50,200,1000] \\
        [--methods paper,colour,dynamics,dynamics:colour]

Writes rows.json and data_efficiency.png into --out; ends with one JSON line of the best
figures per budget.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from tem_continual.evaluation.alignment import alignment
from tem_continual.evaluation.continual import score, score_copy_last
from tem_continual.family import EnvironmentFamily
from tem_continual.protocol import load_protocol
from tem_continual.runner import ContinualRunner
from tem_continual.store import HeadStore
from tem_continual.trainers import OhTrainer, TEMTrainer, load_oh, save_oh

ZERO = ("paper", "colour")


def _short(s: dict) -> dict:
    return {"one_step": s["one_step"], "mean_kstep": s["mean_kstep"], "last_step": s["kstep"][-1]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("protocol")
    ap.add_argument("--targets", default=None, help="comma-separated; default: every target")
    ap.add_argument("--budgets", default="0,10,50,200,1000")
    ap.add_argument(
        "--methods",
        default="paper,colour,dynamics,dynamics:colour",
        help="adapt.method names; 'dynamics:colour' trains only colour maps from the transitions",
    )
    ap.add_argument(
        "--store", default=None, help="store for the source model (default: a folder in --out)"
    )
    ap.add_argument("--out", default=None)
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()

    p = load_protocol(args.protocol)
    out = Path(args.out or f"runs/adaptation-{p.name}")
    store = HeadStore(args.store or out / "store")
    progress = not args.quiet
    family = EnvironmentFamily(p, progress=progress)
    tem_trainer, oh_trainer = TEMTrainer(p, progress), OhTrainer(p, progress)
    runner = ContinualRunner(p, store, family, tem_trainer, oh_trainer, out / "run")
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

    targets = args.targets.split(",") if args.targets else [s.name for s in p.targets]
    budgets = [int(b) for b in args.budgets.split(",")]
    methods = args.methods.split(",")
    rows = []
    for env in targets:
        test = family.test(env)
        paired = family.paired_source(env)
        d_t = family.transitions(env)
        refs = {
            "copy_last": _short(score_copy_last(test.frames, test.actions)),
            "oh_unadapted": _short(score(load_oh(oh_source_path), test.frames, test.actions)),
        }
        full_path = runner.state.baseline_path("oh_full", env)
        if not full_path.exists():
            save_oh(oh_trainer.train(d_t, seed=p.seed + 7), full_path)
        refs["oh_full"] = _short(score(load_oh(full_path), test.frames, test.actions))
        print(
            f"\n{env}: copy-last {refs['copy_last']['mean_kstep']:.5f}  "
            f"oh_unadapted {refs['oh_unadapted']['mean_kstep']:.5f}  "
            f"oh_full {refs['oh_full']['mean_kstep']:.5f} (mean K-step MSE)"
        )
        for budget in budgets:
            chosen = [m for m in methods if (m.split(":")[0] in ZERO) == (budget == 0)]
            if budget > len(d_t):
                print(f"  budget {budget}: skipped, D_T has {len(d_t)} transitions")
                continue
            for method in chosen:
                base, _, head = method.partition(":")
                cfg = dataclasses.replace(
                    p.adapt, method=base, transitions=budget, head=head or "full"
                )
                trainer = TEMTrainer(dataclasses.replace(p, adapt=cfg), progress)
                t = time.perf_counter()
                adaptation = trainer.adapt(source, source_obs, d_t, step=1)
                seconds = time.perf_counter() - t
                model = source.with_head(adaptation.head)
                s = _short(score(model, test.frames, test.actions, p.evaluation.unroll))
                a = alignment(source, model, paired.frames, test.frames, seed=p.seed)
                row = {
                    "target": env,
                    "method": method,
                    "budget": budget,
                    "tem": s,
                    "alignment": a,
                    "seconds": round(seconds, 2),
                    **refs,
                }
                if budget > 0:
                    oh = load_oh(oh_source_path)
                    t = time.perf_counter()
                    sub = dataclasses.replace(
                        d_t,
                        obs=d_t.obs[:budget],
                        actions=d_t.actions[:budget],
                        next_obs=d_t.next_obs[:budget],
                        poses=d_t.poses[:budget],
                    )
                    oh_trainer.finetune(oh, sub, seed=p.seed + 11)
                    row["oh_finetuned"] = _short(score(oh, test.frames, test.actions))
                    row["oh_finetuned"]["source_one_step_after"] = score(
                        oh, source_test.frames, source_test.actions
                    )["one_step"]
                    row["oh_finetuned"]["seconds"] = round(time.perf_counter() - t, 2)
                after = score(source, source_test.frames, source_test.actions)
                row["tem_source_unchanged"] = (
                    after["predictions_sha256"] == tem_source_before["predictions_sha256"]
                )
                rows.append(row)
                oh_txt = ""
                if "oh_finetuned" in row:
                    o = row["oh_finetuned"]
                    oh_txt = (
                        f" | Oh fine-tuned on {budget}: {o['mean_kstep']:.5f}, source 1-step "
                        f"{oh_source_score['one_step']:.5f} -> {o['source_one_step_after']:.5f}"
                    )
                print(
                    f"  {method:<9} N={budget:<5} 1-step {s['one_step']:.5f}  "
                    f"K-step {s['mean_kstep']:.5f}"
                    f"  last {s['last_step']:.5f}  align {a['latent']:.3f} (chance "
                    f"{a['latent_chance']:.3f})  retrieval {a['retrieval']:.3f} (chance "
                    f"{a['retrieval_chance']:.3f})  {seconds:.0f} s{oh_txt}"
                )

    out.mkdir(parents=True, exist_ok=True)
    (out / "rows.json").write_text(json.dumps(rows, indent=1) + "\n")
    _plot(rows, targets, out / "data_efficiency.png")
    best: dict[str, dict] = {}
    for budget in budgets:
        here = [r for r in rows if r["budget"] == budget]
        if not here:
            continue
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


def _plot(rows: list[dict], targets: list[str], path: Path) -> None:
    fig, axes = plt.subplots(
        1, len(targets), figsize=(5 * len(targets), 3.6), dpi=110, squeeze=False
    )
    for ax, env in zip(axes[0], targets, strict=True):
        mine = [r for r in rows if r["target"] == env]
        if not mine:
            continue
        names = sorted({r["method"] for r in mine if r["budget"] > 0})
        for k, name in enumerate(names):
            dyn = sorted((r for r in mine if r["method"] == name), key=lambda r: r["budget"])
            xs = [r["budget"] for r in dyn]
            ax.plot(xs, [r["tem"]["mean_kstep"] for r in dyn], "o-", label=f"TEM head ({name})")
            if k == 0:
                oh = [r["oh_finetuned"] for r in dyn]
                ax.plot(xs, [o["mean_kstep"] for o in oh], "s-", label="Oh fine-tuned on N")
                ax.plot(
                    xs,
                    [o["source_one_step_after"] for o in oh],
                    "s:",
                    label="Oh: source 1-step error after",
                )
        for r in mine:
            if r["budget"] == 0:
                ax.scatter(
                    [1],
                    [r["tem"]["mean_kstep"]],
                    marker="*",
                    s=80,
                    label=f"TEM {r['method']} (no transitions)",
                )
        ref = mine[0]
        for key, style in (("copy_last", "--"), ("oh_full", "-."), ("oh_unadapted", ":")):
            ax.axhline(ref[key]["mean_kstep"], linestyle=style, color="grey", linewidth=1)
            ax.annotate(key, (1, ref[key]["mean_kstep"]), fontsize=7, color="grey")
        ax.set_xscale("log")
        ax.set_xlabel("target transitions N (0 plotted at 1)")
        ax.set_ylabel("mean K-step MSE per pixel")
        ax.set_title(env)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    main()
