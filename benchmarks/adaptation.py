"""Adaptation methods against target data: what each method buys for how much target data.

A thin command over :class:`tem_continual.sweep.AdaptationSweep` (the module docstring says
what a row measures). Budget 0 runs the zero-interaction methods from one observation, N > 0
runs `dynamics` from N target transitions, beside the source Oh model fine-tuned on the same N.

    flock /tmp/tem-cpu.lock python benchmarks/adaptation.py protocols/quick.yaml \\
        [--targets target1,target3] [--budgets 0,10,50,200,1000] \\
        [--methods paper,colour,adversarial,dynamics,dynamics:colour] \\
        [--store DIR] [--run RUN_DIR] [--oh-targets target1] [--phase all|tem|oh|assemble] \\
        [--auto-table tem_continual/training/auto_methods.json]

`--run` shares a `tem-continual run` output folder (its source model and Oh baselines are
reused, and the data-efficiency curve is added to its report). Rows, Oh models and translation
strips are kept under --out, so an interrupted sweep resumes; `--phase` splits the work across
processes. Writes rows.json and data_efficiency.png; `--auto-table` writes the table that
`adapt.method: auto` reads. Ends with one JSON line of the best figures per budget.
"""

from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

from tem_continual.atomic import write_atomic
from tem_continual.family import EnvironmentFamily
from tem_continual.protocol import load_protocol
from tem_continual.runner import ContinualRunner
from tem_continual.store import HeadStore
from tem_continual.sweep import AdaptationSweep, SweepPlan, auto_table, best_per_budget
from tem_continual.trainers import OhTrainer, TEMTrainer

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
    ap.add_argument("--store", default=None, help="default: a folder in --out")
    ap.add_argument("--run", default=None, help="a `tem-continual run` --out folder to share")
    ap.add_argument("--oh-targets", default=None, help="targets with the Oh curve ('' for none)")
    ap.add_argument("--phase", default="all", choices=("all", "tem", "oh", "assemble"))
    ap.add_argument("--auto-table", default=None, help="write auto's table here")
    ap.add_argument("--out", default=None)
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()

    p = load_protocol(args.protocol)
    out = Path(args.out or f"runs/adaptation-{p.name}")
    progress = not args.quiet
    run_dir = Path(args.run) if args.run else out / "run"
    runner = ContinualRunner(
        p,
        HeadStore(args.store or out / "store", create=True),
        EnvironmentFamily(p, progress=progress),
        TEMTrainer(p, progress),
        OhTrainer(p, progress),
        run_dir,
    )
    targets = args.targets.split(",") if args.targets else [s.name for s in p.targets]
    oh = set(targets) if args.oh_targets is None else set(filter(None, args.oh_targets.split(",")))
    plan = SweepPlan(
        targets, [int(b) for b in args.budgets.split(",")], args.methods.split(","), oh
    )
    sweep = AdaptationSweep(runner, out, progress)
    rows = sweep.run(plan, args.phase, log=lambda line: print(line, flush=True))
    if args.phase in ("tem", "oh"):
        return
    if sweep.write(rows, Path(args.run) if args.run else None):
        print(f"data-efficiency curve added to {run_dir / 'report.md'}")
    if args.auto_table:
        cmd = f"python benchmarks/adaptation.py {args.protocol} --budgets {args.budgets}"
        table = auto_table(rows, p.name, _commit(), cmd)
        write_atomic(Path(args.auto_table), (json.dumps(table, indent=1) + "\n").encode())
    figures = {
        "protocol": p.name,
        "best": best_per_budget(rows),
        "tem_source_unchanged": all(r.tem_source_unchanged for r in rows),
    }
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
