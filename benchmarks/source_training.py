"""How long a protocol's TEM source training takes here, and what it gives on the source.

Trains the protocol's TEM on its source exactly as `tem-continual run` does (TEMTrainer:
phase I, the family pass where the protocol has one, phase II) from the cached datasets, and
scores the pixel unroll on the source's test trajectories (MSE, PSNR and SSIM at k = 1, 10,
30, 50 where the trajectories are that long) beside the two trivial predictors on the same
frames, the mean training image and copy-last, with TEM's ratio to each (the issue's yardstick:
a model no better than the mean image has learned the palette, not the maze). Beside it, in the
same run, the float32 matmul
rate before and after, so the time can be compared across machines as a ratio
(``gflop_budget``: seconds x the mean matmul rate, the training time in units of this
machine's matmul throughput).

    flock /tmp/tem-cpu.lock python benchmarks/source_training.py protocols/paper.yaml \\
        [--dynamics markov|recurrent|pose] [--transitions N] [--phase1-epochs E] \\
        [--phase2-epochs E] [--unroll 10] [--unroll-max 30] [--seed 0] [--threads 2] \\
        [--context C] [--hypotheses H] [--model tem|oh] [--history H] [--limit-min 45] \\
        [--references-only] \\
        [--strip PNG] [--strip-steps 30] [--save MODEL.safetensors | --load MODEL.safetensors]

``--model oh`` trains the protocol's Oh et al. baseline on the source instead, as the runner
does (the curriculum, the ``oh_source`` seed), with ``--history H`` stacked input frames (Oh et
al.'s published input is 4); ``--context C`` scores every predictor after C observed frames
(``evaluation.context``: the test trajectories grow by C - 1 steps, so compare rows of one C).
``--strip PNG`` draws three test trajectories, the truth over the model's prediction and the
mean image, for k = 1..``--strip-steps``: where corridors, corners and openings stay visible.

``--hypotheses H`` sets a pose core's ``model.pose_hypotheses`` (the localisations it keeps).

``--save`` writes the trained model (one safetensors checkpoint); ``--load`` scores such a
model instead of training one (with the flags it was trained with, any ``--context``, and any
``--hypotheses``, which says how a pose core localises, not what it learnt; the time then is
the load's, and the JSON line says ``loaded``).

``--references-only`` scores the two trivial predictors on that seed's test trajectories and
trains nothing, to put beside an earlier run of the same protocol and seed.

Ends with one JSON line {protocol, tem_source_s, within_limit, matmul_gflops_*, source,
references, ratios, ...}.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch

from tem_continual.device import matmul_gflops
from tem_continual.errors import ProtocolError
from tem_continual.evaluation.continual import score
from tem_continual.evaluation.metrics import CopyLastFrame, MeanImage, unroll_predictions
from tem_continual.evaluation.plots import trajectory_strip_png
from tem_continual.evaluation.records import EnvScore
from tem_continual.family import EnvironmentFamily
from tem_continual.models import TEM, checkpoint
from tem_continual.models.oh import OhModel
from tem_continual.protocol import Protocol, load_protocol
from tem_continual.seeds import seed_for
from tem_continual.single_env import USE_ONLY, use_as
from tem_continual.trainers import OhTrainer, TEMTrainer

STEPS = (1, 10, 30, 50)


def at_steps(s: EnvScore) -> dict[str, object]:
    """MSE, PSNR and SSIM at the table's steps, and the mean K-step MSE."""
    out: dict[str, object] = {
        f"k{k}": {
            "mse": round(s.kstep[k - 1], 6),
            "psnr": round(s.kstep_psnr[k - 1], 2),
            "ssim": round(s.kstep_ssim[k - 1], 3),
        }
        for k in STEPS
        if k <= len(s.kstep)
    }
    out["mean_kstep"] = round(s.mean_kstep, 6)
    return out


def ratios(mine: EnvScore, ref: EnvScore) -> dict[str, float]:
    """MSE over the reference's, at the table's steps and on the K-step mean."""
    out = {
        f"k{k}": round(mine.kstep[k - 1] / ref.kstep[k - 1], 3)
        for k in STEPS
        if k <= len(mine.kstep)
    }
    out["mean_kstep"] = round(mine.mean_kstep / ref.mean_kstep, 3)
    return out


def loaded(path: Path, p: Protocol, kind: str) -> TEM | OhModel:
    """A model saved by ``--save``, checked to be the one these flags would train."""
    model = checkpoint.load(path, TEM if kind == "tem" else OhModel)
    section = "model" if isinstance(model, TEM) else "baseline"
    saved, wanted = getattr(model.arch, section), getattr(p, section)
    if isinstance(model, TEM):  # how a pose core localises may differ (single_env.USE_ONLY)
        saved = dataclasses.replace(saved, **{k: getattr(wanted, k) for k in USE_ONLY})
    if saved != wanted:
        raise SystemExit(
            f"--load {path}: its {section} section {saved} is not the protocol's with these "
            f"flags, {wanted}"
        )
    if isinstance(model, TEM):
        use_as(model, wanted)
    return model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("protocol")
    ap.add_argument("--dynamics", choices=("markov", "recurrent", "pose"), default=None)
    ap.add_argument("--transitions", type=int, default=None, help="data.transitions (D_T, D_O)")
    ap.add_argument("--phase1-epochs", type=int, default=None, help="training.phase1.epochs")
    ap.add_argument("--phase2-epochs", type=int, default=None, help="training.phase2.epochs")
    ap.add_argument("--unroll", type=int, default=None, help="training.phase2.unroll")
    ap.add_argument("--unroll-max", type=int, default=None, help="training.phase2.unroll_max")
    ap.add_argument("--seed", type=int, default=None, help="default: the protocol's")
    ap.add_argument("--model", choices=("tem", "oh"), default="tem", help="which model trains")
    ap.add_argument("--history", type=int, default=None, help="baseline.history (--model oh)")
    ap.add_argument("--context", type=int, default=None, help="evaluation.context")
    ap.add_argument("--hypotheses", type=int, default=None, help="model.pose_hypotheses")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--limit-min", type=float, default=45.0, help="the time it should stay in")
    ap.add_argument("--strip", type=Path, default=None, help="PNG of predicted trajectories")
    ap.add_argument("--strip-steps", type=int, default=30, help="steps drawn in --strip")
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--save", type=Path, default=None, help="write the trained model here")
    ap.add_argument(
        "--load",
        type=Path,
        default=None,
        help="score this saved model (from --save with the same flags) instead of training",
    )
    ap.add_argument(
        "--references-only", action="store_true", help="score mean image and copy-last only"
    )
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    p = load_protocol(args.protocol)
    if args.seed is not None:
        p = p.for_seed(args.seed)
    for flag in ("transitions", "history", "context", "hypotheses"):
        value = getattr(args, flag)
        if value is not None and value < 1:
            ap.error(f"--{flag} must be >= 1, got {value}")
    data, model, baseline, evaluation = p.data, p.model, p.baseline, p.evaluation
    if args.transitions is not None:
        data = dataclasses.replace(data, transitions=args.transitions)
    if args.dynamics is not None:
        model = dataclasses.replace(model, dynamics=args.dynamics)
        if args.dynamics == "pose":  # the map: every frame of the source's D_T
            model = dataclasses.replace(model, pose_map=data.source_transitions or data.transitions)
    if args.hypotheses is not None:
        model = dataclasses.replace(model, pose_hypotheses=args.hypotheses)
    phase1, phase2 = p.training.phase1, p.training.phase2
    if args.phase1_epochs is not None:
        phase1 = dataclasses.replace(phase1, epochs=max(1, args.phase1_epochs))
    if args.phase2_epochs is not None:
        phase2 = dataclasses.replace(phase2, epochs=max(1, args.phase2_epochs))
    if args.unroll is not None:
        phase2 = dataclasses.replace(phase2, unroll=args.unroll)
    if args.unroll_max is not None:
        phase2 = dataclasses.replace(phase2, unroll_max=args.unroll_max)
    if args.history is not None:
        baseline = dataclasses.replace(baseline, history=args.history)
    if args.context is not None:
        evaluation = dataclasses.replace(evaluation, context=args.context)
    try:  # checked as a protocol file is: the Oh model's history against the context, ...
        p = p.with_changes(
            data=data,
            model=model,
            training=dataclasses.replace(p.training, phase1=phase1, phase2=phase2),
            baseline=baseline,
            evaluation=evaluation,
        )
    except ProtocolError as exc:
        ap.error(f"the flags make a protocol its checks refuse: {exc}")
    family = EnvironmentFamily(p, progress=not args.quiet)
    name = p.source.name
    t = time.perf_counter()
    transitions, obs, test = family.transitions(name), family.observations(name), family.test(name)
    looks = family.look_frames() if p.family is not None else None
    collect_s = time.perf_counter() - t

    unroll, context = p.evaluation.unroll, p.evaluation.context
    trivial = {
        "mean_image": score(MeanImage(obs), test.frames, test.actions, unroll, context),
        "copy_last": score(CopyLastFrame(), test.frames, test.actions, unroll, context),
    }
    references = {name: at_steps(s) for name, s in trivial.items()}
    line: dict[str, object] = {
        "benchmark": "source_training",
        "protocol": p.name,
        "seed": p.seed,
        "transitions": len(transitions.actions),
        "test_trajectories": len(test.frames),
        "collect_s": round(collect_s, 1),
        "references": references,
    }
    if args.references_only:
        print(f"{p.name} seed {p.seed}: references only, nothing trained", flush=True)
        print(json.dumps(line))
        return

    before = matmul_gflops()
    t = time.perf_counter()
    if args.load is not None:
        model = loaded(args.load, p, args.model)
    elif args.model == "oh":
        trainer = OhTrainer(p, progress=not args.quiet)
        model = trainer.train(transitions, seed=seed_for("oh_source", p.seed))
    else:
        model = TEMTrainer(p, progress=not args.quiet).train_source(obs, transitions, looks)
    train_s = time.perf_counter() - t
    after = matmul_gflops()
    if args.save is not None:
        checkpoint.save(model, args.save)

    unroll_as = "pixel" if args.model == "oh" else unroll  # the Oh model has no latent unroll
    s = score(model, test.frames, test.actions, unroll_as, context)
    source = at_steps(s)
    if args.strip is not None:
        frames, actions = test.frames[:3], test.actions[:3]
        preds = {
            "Oh et al." if args.model == "oh" else "TEM": unroll_predictions(
                model, frames, actions, unroll=unroll_as, context=context
            ),
            "mean image": unroll_predictions(MeanImage(obs), frames, actions, context=context),
        }
        args.strip.parent.mkdir(parents=True, exist_ok=True)
        truth = frames[:, context - 1 :]
        trajectory_strip_png(truth, preds, args.strip, steps=args.strip_steps, trajectories=3)
    to = {name: ratios(s, ref) for name, ref in trivial.items()}
    print(
        f"{p.name}: {'Oh' if args.model == 'oh' else 'TEM'} source training {train_s:.0f} s "
        f"({train_s / 60:.1f} min; limit "
        f"{args.limit_min:g} min), matmul {before:.0f} / {after:.0f} GFLOP/s; source "
        + ", ".join(f"{k}: {v['psnr']} dB" for k, v in source.items() if k.startswith("k"))
        + f"; mean K-step MSE / mean image {to['mean_image']['mean_kstep']}, / copy-last "
        f"{to['copy_last']['mean_kstep']}",
        flush=True,
    )
    line.update(
        {
            "model": args.model,
            "context": context,
            **(
                {"history": p.baseline.history}
                if args.model == "oh"
                else {
                    "dynamics": p.model.dynamics,
                    "unroll": [phase2.unroll, phase2.unroll_max],
                    "hypotheses": p.model.pose_hypotheses,
                }
            ),
            "threads": args.threads,
            "tem_source_s": round(train_s, 1),
            **({"loaded": str(args.load)} if args.load is not None else {}),
            "limit_s": args.limit_min * 60,
            "within_limit": train_s <= args.limit_min * 60,
            "matmul_gflops_before": round(before, 1),
            "matmul_gflops_after": round(after, 1),
            "gflop_budget": round(train_s * (before + after) / 2, 0),
            "source": source,
            "ratios": to,
        }
    )
    print(json.dumps(line))


if __name__ == "__main__":
    main()
