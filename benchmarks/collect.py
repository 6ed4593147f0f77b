"""Collection speed and exploration coverage of D_T.

Collects ``--count`` transitions of the source environment (no cache) with 1 and with 2
worker threads in this one process, checks that both give bit-identical datasets, and reports
transitions per second (wall time including engine start-up), the coverage of the map (share of
reachable 32- and 64-unit cells visited), the action shares and the share of forward steps
that were blocked by a wall (moved less than half a free step), and the copy-last-frame MSE
(per pixel, in [0, 1]) per action. Ends with one JSON line.

    python benchmarks/collect.py [--count 5000] [--protocol protocols/paper.yaml]
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from tem_continual.data import collect_transitions, coverage
from tem_continual.data.explore import free_forward_distance
from tem_continual.protocol import load_protocol


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--protocol", default="protocols/paper.yaml")
    ap.add_argument("--count", type=int, default=5000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", default="1,2")
    args = ap.parse_args()
    proto = load_protocol(args.protocol)
    spec = proto.source
    results = {}
    datasets = {}
    for w in (int(x) for x in args.workers.split(",")):
        t0 = time.perf_counter()
        d = collect_transitions(spec, args.count, args.seed, proto.data.explore, False, w)
        seconds = time.perf_counter() - t0
        results[w] = args.count / seconds
        datasets[w] = d
        print(f"{w} worker(s): {args.count} transitions in {seconds:.2f} s = {results[w]:.0f}/s")
    ds = list(datasets.values())
    identical = all(
        torch.equal(getattr(ds[0], f), getattr(d, f))
        for d in ds[1:]
        for f in ("obs", "actions", "next_obs", "poses")
    )
    d = ds[0]
    poses = d.poses.numpy()
    cov32 = coverage(spec.scenario, poses, 32)
    cov64 = coverage(spec.scenario, poses, 64)
    shares = (torch.bincount(d.actions, minlength=3).double() / len(d)).tolist()
    free = free_forward_distance(spec.frame_skip)
    step = (d.poses[1:, :2] - d.poses[:-1, :2]).norm(dim=1)
    # transition i is followed by i + 1 within an episode when its next frame is their obs
    chained = (d.next_obs[:-1] == d.obs[1:]).flatten(1).all(dim=1)
    forward = (d.actions[:-1] == 0) & chained
    blocked = float(((step < 0.5 * free) & forward).sum() / forward.sum().clamp(min=1))
    diff = (d.next_obs.float() - d.obs.float()) / 255.0
    mse = diff.pow(2).flatten(1).mean(dim=1)
    copy_last = [float(mse[d.actions == a].mean()) for a in range(3)]
    print(f"identical across worker counts: {identical}")
    print(f"coverage: {100 * cov32:.1f}% of reachable 32-unit cells, {100 * cov64:.1f}% of 64")
    print(
        "actions: forward {:.2f}, left {:.2f}, right {:.2f}; blocked forward steps {:.3f}".format(
            *shares, blocked
        )
    )
    print(
        "copy-last-frame MSE (per pixel, [0, 1]): forward {:.4f}, left {:.4f}, right {:.4f}, "
        "all {:.4f}".format(*copy_last, float(mse.mean()))
    )
    best = max(results.values())
    print(
        json.dumps(
            {
                "transitions_per_s": round(best, 1),
                "transitions_per_s_by_workers": {str(k): round(v, 1) for k, v in results.items()},
                "coverage": round(cov32, 4),
                "coverage_64": round(cov64, 4),
                "count": args.count,
                "identical": identical,
                "action_shares": [round(s, 3) for s in shares],
                "blocked_forward": round(blocked, 4),
                "copy_last_mse": round(float(mse.mean()), 5),
                "copy_last_mse_by_action": [round(m, 5) for m in copy_last],
            }
        )
    )


if __name__ == "__main__":
    main()
