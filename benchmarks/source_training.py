"""How long a protocol's TEM source training takes here, and what it gives on the source.

Trains the protocol's TEM on its source exactly as `tem-continual run` does (TEMTrainer:
phase I, the family pass where the protocol has one, phase II) from the cached datasets, and
scores the pixel unroll on the source's test trajectories (MSE, PSNR and SSIM at k = 1, 10,
30, 50 where the trajectories are that long). Beside it, in the same run, the float32 matmul
rate before and after, so the time can be compared across machines as a ratio
(``gflop_budget``: seconds x the mean matmul rate, the training time in units of this
machine's matmul throughput).

    flock /tmp/tem-cpu.lock python benchmarks/source_training.py protocols/paper.yaml \\
        [--dynamics markov|recurrent] [--unroll 10] [--unroll-max 30] [--seed 0] [--threads 2] \\
        [--limit-min 45]

Ends with one JSON line {protocol, tem_source_s, within_limit, matmul_gflops_*, source, ...}.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import torch

from tem_continual.device import matmul_gflops
from tem_continual.evaluation.continual import score
from tem_continual.family import EnvironmentFamily
from tem_continual.protocol import load_protocol
from tem_continual.trainers import TEMTrainer

STEPS = (1, 10, 30, 50)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("protocol")
    ap.add_argument("--dynamics", choices=("markov", "recurrent"), default=None)
    ap.add_argument("--unroll", type=int, default=None, help="training.phase2.unroll")
    ap.add_argument("--unroll-max", type=int, default=None, help="training.phase2.unroll_max")
    ap.add_argument("--seed", type=int, default=None, help="default: the protocol's")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--limit-min", type=float, default=45.0, help="the time it should stay in")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    p = load_protocol(args.protocol)
    if args.seed is not None:
        p = p.for_seed(args.seed)
    if args.dynamics is not None:
        p = dataclasses.replace(p, model=dataclasses.replace(p.model, dynamics=args.dynamics))
    phase2 = p.training.phase2
    if args.unroll is not None:
        phase2 = dataclasses.replace(phase2, unroll=args.unroll)
    if args.unroll_max is not None:
        phase2 = dataclasses.replace(phase2, unroll_max=args.unroll_max)
    p = dataclasses.replace(p, training=dataclasses.replace(p.training, phase2=phase2))
    family = EnvironmentFamily(p, progress=not args.quiet)
    name = p.source.name
    t = time.perf_counter()
    transitions, obs, test = family.transitions(name), family.observations(name), family.test(name)
    looks = family.look_frames() if p.family is not None else None
    collect_s = time.perf_counter() - t

    before = matmul_gflops()
    t = time.perf_counter()
    model = TEMTrainer(p, progress=not args.quiet).train_source(obs, transitions, looks)
    train_s = time.perf_counter() - t
    after = matmul_gflops()

    s = score(model, test.frames, test.actions, p.evaluation.unroll, p.evaluation.context)
    source = {
        f"k{k}": {
            "mse": round(s.kstep[k - 1], 6),
            "psnr": round(s.kstep_psnr[k - 1], 2),
            "ssim": round(s.kstep_ssim[k - 1], 3),
        }
        for k in STEPS
        if k <= len(s.kstep)
    }
    source["mean_kstep"] = round(s.mean_kstep, 6)
    print(
        f"{p.name}: TEM source training {train_s:.0f} s ({train_s / 60:.1f} min; limit "
        f"{args.limit_min:g} min), matmul {before:.0f} / {after:.0f} GFLOP/s; source "
        + ", ".join(f"{k}: {v['psnr']} dB" for k, v in source.items() if k.startswith("k")),
        flush=True,
    )
    print(
        json.dumps(
            {
                "benchmark": "source_training",
                "protocol": p.name,
                "dynamics": p.model.dynamics,
                "unroll": [phase2.unroll, phase2.unroll_max],
                "seed": p.seed,
                "threads": args.threads,
                "transitions": len(transitions.actions),
                "collect_s": round(collect_s, 1),
                "tem_source_s": round(train_s, 1),
                "limit_s": args.limit_min * 60,
                "within_limit": train_s <= args.limit_min * 60,
                "matmul_gflops_before": round(before, 1),
                "matmul_gflops_after": round(after, 1),
                "gflop_budget": round(train_s * (before + after) / 2, 0),
                "source": source,
            }
        )
    )


if __name__ == "__main__":
    main()
