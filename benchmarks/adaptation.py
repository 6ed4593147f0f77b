"""Adaptation methods against target data: what each method buys for how much target data.

A thin command over :class:`tem_continual.sweep.AdaptationSweep` (the module docstring says
what a row measures). Budget 0 runs the zero-interaction methods from one observation, N > 0
runs `dynamics` from N target transitions, beside the source Oh model fine-tuned on the same N.

    flock /tmp/tem-cpu.lock python benchmarks/adaptation.py protocols/quick-markov.yaml \\
        [--targets target1,target3] [--budgets 0,10,50,200,1000] \\
        [--methods paper,colour,adversarial,dynamics,dynamics:colour] \\
        [--seeds 0,1,2] [--executor serial|ray] [--ray-address ADDR] [--workers 2] \\
        [--store DIR] [--run RUN_DIR] [--oh-targets target1] [--phase all|tem|oh|assemble] \\
        [--auto-table tem_continual/training/auto_methods.json]

`--run` shares a `tem-continual run` output folder (its source model and Oh baselines are
reused, and the data-efficiency curve is added to its report). Rows, Oh models and translation
strips are kept under --out, so an interrupted sweep resumes; `--phase` splits the work across
processes. Writes rows.json and data_efficiency.png; `--auto-table` writes the table that
`adapt.method: auto` reads. `--seeds` runs the sweep once per seed (each in `--out`/seed-<s>/,
rows tagged with their seed; the combined rows.json and a curve with bands in --out), and the
auto table then chooses by the mean over seeds and targets. With `--executor ray` every row,
Oh model and from-scratch oh_full is one Ray task. Ends with one JSON line of the best figures
per budget (mean over seeds, with their std).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path

from tem_continual.atomic import write_atomic
from tem_continual.device import matmul_gflops
from tem_continual.errors import TemContinualError
from tem_continual.evaluation.efficiency import attach_to_report, plot_curve
from tem_continual.evaluation.records import to_json
from tem_continual.executor import EXECUTORS, make_executor
from tem_continual.protocol import load_protocol
from tem_continual.sweep import SweepPlan, auto_table, best_per_budget, sweep_seeds

METHODS = "paper,colour,adversarial,adversarial:colour,dynamics,dynamics:colour"


def _commit() -> str:
    done = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True)
    return done.stdout.strip() or "unknown"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("protocol")
    ap.add_argument("--targets", default=None, help="comma-separated; default: every target")
    ap.add_argument("--budgets", default="0,10,50,200,1000")
    ap.add_argument("--methods", default=METHODS, help="'name:colour': colour maps only")
    ap.add_argument("--seeds", default=None, help="comma-separated; default: the protocol's")
    ap.add_argument("--store", default=None, help="default: a folder in --out")
    ap.add_argument("--run", default=None, help="a `tem-continual run` --out folder to share")
    ap.add_argument("--oh-targets", default=None, help="targets with the Oh curve ('' for none)")
    ap.add_argument("--phase", default="all", choices=("all", "tem", "oh", "assemble"))
    ap.add_argument("--executor", default="serial", choices=EXECUTORS)
    ap.add_argument("--ray-address", default=None, help="a Ray cluster to join (with ray)")
    ap.add_argument("--workers", type=int, default=None, help="a local Ray cluster's CPUs")
    ap.add_argument("--auto-table", default=None, help="write auto's table here")
    ap.add_argument("--out", default=None)
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()

    try:
        p = load_protocol(args.protocol)
        seeds = tuple(int(s) for s in args.seeds.split(",")) if args.seeds else p.all_seeds
    except (TemContinualError, ValueError) as exc:
        raise SystemExit(f"error: {exc}") from None
    out = Path(args.out or f"runs/adaptation-{p.name}")
    progress = not args.quiet
    targets = args.targets.split(",") if args.targets else [s.name for s in p.targets]
    oh = set(targets) if args.oh_targets is None else set(filter(None, args.oh_targets.split(",")))
    plan = SweepPlan(
        targets, [int(b) for b in args.budgets.split(",")], args.methods.split(","), oh
    )
    t = time.perf_counter()
    gflops = matmul_gflops()
    workers = {"workers": args.workers} if args.executor == "ray" and args.workers else {}
    with make_executor(args.executor, args.ray_address, progress=progress, **workers) as ex:
        rows = sweep_seeds(
            p,
            plan,
            out,
            str(args.store or out / "store"),
            seeds=seeds,
            run_dir=Path(args.run) if args.run else None,
            phase=args.phase,
            executor=ex,
            progress=progress,
            log=lambda line: print(line, flush=True),
        )
    if args.phase in ("tem", "oh"):
        return
    if len(seeds) > 1:
        write_atomic(out / "rows.json", json.dumps([to_json(r) for r in rows], indent=1).encode())
        plot_curve(rows, out / "data_efficiency.png")
    elif args.run and attach_to_report(Path(args.run), rows):
        print(f"data-efficiency curve added to {Path(args.run) / 'report.md'}")
    if args.auto_table:
        cmd = (
            f"python benchmarks/adaptation.py {args.protocol} --budgets {args.budgets} "
            f"--seeds {','.join(map(str, seeds))}"
        )
        table = auto_table(rows, p.name, _commit(), cmd)
        write_atomic(Path(args.auto_table), (json.dumps(table, indent=1) + "\n").encode())
    figures = {
        "protocol": p.name,
        "seeds": list(seeds),
        "executor": args.executor,
        "seconds": round(time.perf_counter() - t, 1),
        "matmul_gflops": round(gflops, 1),
        "best": best_per_budget(rows),
        "tem_source_unchanged": all(r.tem_source_unchanged for r in rows),
    }
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
