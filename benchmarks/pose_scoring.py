"""What one-step scoring of a pose core after C frames costs: every window alone against the
shared-window path (``PosePredictor.warm_windows``) on the same trajectories.

The scorer localises every window of C frames along each test trajectory. Alone, each window
carries and renders its C x ``candidates`` proposals over C frames; shared, each frame's
proposals are carried C - 1 steps each way and rendered once. The shapes are the paper-scale
run's (z = 64, width 1024, a 50,000-frame map, 64 candidates, C = 16, 10 test trajectories
of 65 steps); the weights are random, which changes no arithmetic. Timing every window alone
takes long, so ``--sample`` windows of each trajectory are timed and scaled to all of them;
the two paths take turns trajectory by trajectory, so a change of the machine's load during
the run weighs on both alike. Beside it, the same
run's float32 matmul rate, to compare machines as a ratio.

    python benchmarks/pose_scoring.py [--trajectories 10] [--steps 65] [--context 16]
        [--candidates 64] [--width 1024] [--map 50000] [--sample 8] [--threads 2]

Ends with one JSON line {alone_s, shared_s, ratio, windows, matmul_gflops, ...}.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from tem_continual.device import matmul_gflops
from tem_continual.models.pose import PosePredictor


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trajectories", type=int, default=10)
    ap.add_argument("--steps", type=int, default=65, help="frames scored per trajectory")
    ap.add_argument("--context", type=int, default=16)
    ap.add_argument("--candidates", type=int, default=64)
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--map", type=int, default=50_000)
    ap.add_argument("--latent", type=int, default=64)
    ap.add_argument(
        "--sample", type=int, default=8, help="windows per trajectory timed alone, then scaled"
    )
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if not 1 <= args.context <= args.steps:
        ap.error(f"--context must be in [1, --steps {args.steps}], got {args.context}")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    pred = PosePredictor(args.latent, 3, args.width, 6, args.candidates, args.map).eval()
    pred.set_map(
        torch.randn(args.map, args.latent), torch.rand(args.map, 3) * 300, torch.ones(8, 3)
    )
    n, length, c = args.trajectories, args.steps, args.context
    z = torch.randn(n, length, args.latent)
    actions = torch.randint(0, 3, (n, length - 1))
    before = matmul_gflops()

    windows = length - c + 1
    sample = min(args.sample, windows)
    picks = torch.linspace(0, windows - 1, sample).round().long().unique()
    shared_s = alone_s = 0.0
    same = True
    for i in range(n):  # one trajectory at a time, both paths: a load change hits both alike
        t = time.perf_counter()
        _, shared = pred.warm_windows(z[i : i + 1], actions[i : i + 1], c)
        shared_s += time.perf_counter() - t
        ctx = torch.stack([z[i, w : w + c] for w in picks.tolist()])
        past = torch.stack([actions[i, w : w + c - 1] for w in picks.tolist()])
        t = time.perf_counter()
        alone = pred.localise(ctx, past)
        alone_s += (time.perf_counter() - t) * windows / len(picks)
        same = same and torch.allclose(alone, shared[0, picks], atol=1e-3)
    after = matmul_gflops()
    total, sample = n * windows, n * len(picks)
    print(
        f"{total} windows of {c} frames: every window alone {alone_s:.0f} s (from {sample}), "
        f"shared {shared_s:.0f} s, {alone_s / shared_s:.1f}x; same poses: {same}; "
        f"matmul {before:.0f} / {after:.0f} GFLOP/s",
        flush=True,
    )
    print(
        json.dumps(
            {
                "benchmark": "pose_scoring",
                "windows": total,
                "context": c,
                "candidates": args.candidates,
                "width": args.width,
                "map": args.map,
                "threads": args.threads,
                "alone_s": round(alone_s, 1),
                "shared_s": round(shared_s, 1),
                "ratio": round(alone_s / shared_s, 2),
                "same_poses": same,
                "matmul_gflops_before": round(before, 1),
                "matmul_gflops_after": round(after, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
