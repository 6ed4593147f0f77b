"""Fan-out speedup: the independent pieces of a run, serially in one process and through Ray.

Two phases of a protocol's real work, each a set of equal, independent CPU-bound pieces:
``adapt`` (a TEM head per target and seed, adapted from the target's first observation as the
protocol's ``adapt`` section says) and ``oh_full`` (an Oh model per target and seed, trained
from scratch on the target's D_T with the protocol's curriculum). Each phase runs through
SerialExecutor in this process with ``--threads`` torch threads and through RayExecutor on a
local cluster of ``--workers`` one-thread workers, in the same run (``--repeats`` times each,
the order alternating), beside a matmul GFLOP/s reference taken before and after. Starting the
cluster (``ray_start_s``) and warming its workers (one task each importing torch and the
project, ``ray_warmup_s``) come before and are reported apart; ``speedup_with_start`` counts
them in.

    flock /tmp/tem-cpu.lock python benchmarks/scale.py protocols/quick-markov.yaml \\
        [--seeds 2] [--phases adapt,oh_full] [--workers 2] [--threads 2] [--repeats 1] [--out DIR]

Setup (not timed): the protocol's datasets (cached) and a source TEM trained with its settings,
kept in ``--out``/store and reused by a rerun. Ends with one JSON line {serial_s, ray_s,
speedup, workers, phases, ...}.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any

import torch

from tem_continual.device import matmul_gflops
from tem_continual.executor import RayExecutor, SerialExecutor

PHASES = ("adapt", "oh_full")


def _digest(module: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().contiguous().numpy().tobytes())
    return h.hexdigest()


def adapt_piece(job: dict[str, Any]) -> dict[str, Any]:
    """One head: adapt from ``job["env"]``'s first observation on the stored source model."""
    from tem_continual.data import first_observations
    from tem_continual.family import EnvironmentFamily
    from tem_continual.protocol import load_protocol
    from tem_continual.store import HeadStore
    from tem_continual.training.adapt import adapt

    t = time.perf_counter()
    p = load_protocol(job["protocol"])
    family = EnvironmentFamily(p, progress=False)
    with HeadStore(job["store"], create=False) as store:
        source = store.load(p.source.name)
    result = adapt(
        source,
        family.observations(p.source.name),
        first_observations(family.transitions(job["env"]), p.adapt.target_observations),
        p.adapt,
        kl_weight=p.training.phase1.kl_weight,
        free_nats=p.training.phase1.free_nats,
        seed=p.seed + 100 + job["seed"],
        progress=False,
        target_transitions=family.transitions(job["env"]),
    )
    return {
        "env": job["env"],
        "seed": job["seed"],
        "head_sha256": _digest(result.head),
        "seconds": time.perf_counter() - t,
    }


def oh_piece(job: dict[str, Any]) -> dict[str, Any]:
    """One oh_full reference: an Oh model trained from scratch on ``job["env"]``'s D_T."""
    from tem_continual.family import EnvironmentFamily
    from tem_continual.protocol import load_protocol
    from tem_continual.trainers import OhTrainer

    t = time.perf_counter()
    p = load_protocol(job["protocol"])
    family = EnvironmentFamily(p, progress=False)
    model = OhTrainer(p, progress=False).train(family.transitions(job["env"]), seed=job["seed"])
    return {
        "env": job["env"],
        "seed": job["seed"],
        "model_sha256": _digest(model),
        "seconds": time.perf_counter() - t,
    }


PIECES = {"adapt": adapt_piece, "oh_full": oh_piece}


def warm_worker(_: int) -> int:
    """Import what the pieces import and hold the worker a moment, so every worker gets one."""
    import tem_continual.family
    import tem_continual.trainers
    import tem_continual.training.adapt  # noqa: F401

    time.sleep(1.0)
    return os.getpid()


def prepare(protocol_path: str, out: Path) -> tuple[Any, str]:
    """Datasets cached and a source TEM stored in ``out``/store (trained once, then reused)."""
    from tem_continual.family import EnvironmentFamily
    from tem_continual.protocol import load_protocol
    from tem_continual.store import HeadStore
    from tem_continual.trainers import TEMTrainer

    p = load_protocol(protocol_path)
    family = EnvironmentFamily(p, progress=False)
    key = f"benchmarks/scale {p.name} seed {p.seed} {family.dataset_hashes[p.source.name]}"
    store_dir = str(out / "store")
    with HeadStore(store_dir, create=True) as store:
        if store.find_source(key, p.source.name) is None:
            src = p.source.name
            model = TEMTrainer(p, progress=False).train_source(
                family.observations(src), family.transitions(src)
            )
            core_id = store.save_core(model, key=key)
            store.save_head(src, model, core_id, provenance={"method": "source"})
    for name in family.names:
        family.transitions(name)
    return p, store_dir


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("protocol", nargs="?", default="protocols/quick-markov.yaml")
    ap.add_argument("--seeds", type=int, default=2, help="pieces per target in each phase")
    ap.add_argument("--phases", default=",".join(PHASES))
    ap.add_argument("--workers", type=int, default=2, help="Ray workers, one thread each")
    ap.add_argument("--threads", type=int, default=2, help="torch threads of the serial run")
    ap.add_argument("--repeats", type=int, default=1, help="runs of each side per phase")
    ap.add_argument("--out", type=Path, default=Path("/root/tem-runs/scale"))
    args = ap.parse_args()
    phases = [s for s in args.phases.split(",") if s]
    unknown = sorted(set(phases) - set(PIECES))
    if unknown:
        ap.error(f"--phases: unknown {', '.join(unknown)} (known: {', '.join(PIECES)})")

    torch.set_num_threads(args.threads)
    t = time.perf_counter()
    p, store_dir = prepare(args.protocol, args.out)
    setup_s = time.perf_counter() - t
    gflops_before = matmul_gflops()
    targets = [s.name for s in p.sequence[1:]]
    jobs = [
        {"protocol": args.protocol, "store": store_dir, "env": env, "seed": seed}
        for env in targets
        for seed in range(args.seeds)
    ]

    def strip(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
        return [{k: v for k, v in r.items() if k != "seconds"} for r in results]

    rows = []
    ex_serial = SerialExecutor(progress=False)
    t = time.perf_counter()
    with RayExecutor(workers=args.workers, progress=False) as ex_ray:
        cpus = ex_ray.cpus()
        ray_start_s = time.perf_counter() - t
        t = time.perf_counter()
        warmed = ex_ray.map(warm_worker, range(args.workers), num_cpus=1, name="warm up")
        ray_warmup_s = time.perf_counter() - t
        runs = {
            "serial": lambda phase: ex_serial.map(
                PIECES[phase], jobs, num_cpus=args.threads, name=phase
            ),
            "ray": lambda phase: ex_ray.map(PIECES[phase], jobs, num_cpus=1, name=phase),
        }
        for phase in phases:
            row: dict[str, Any] = {"phase": phase, "pieces": len(jobs), "serial_s": 0.0}
            row["ray_s"] = 0.0
            results: dict[str, list[dict[str, Any]]] = {}
            # Alternate the order (serial, ray; ray, serial; ...) so that a drift in the shared
            # machine's load does not favour one side.
            for rep in range(args.repeats):
                for which in ("serial", "ray") if rep % 2 == 0 else ("ray", "serial"):
                    t = time.perf_counter()
                    results[which] = runs[which](phase)
                    row[f"{which}_s"] += time.perf_counter() - t
                    print(
                        f"{phase} {which} ({rep + 1}/{args.repeats}): {row[f'{which}_s']:.1f} s",
                        flush=True,
                    )
            row["speedup"] = row["serial_s"] / row["ray_s"]
            row["same_results"] = strip(results["serial"]) == strip(results["ray"])
            for which in ("serial", "ray"):
                row[f"{which}_piece_s"] = sum(r["seconds"] for r in results[which]) / len(jobs)
            rows.append(row)
    gflops_after = matmul_gflops()

    serial_s = sum(r["serial_s"] for r in rows)
    ray_s = sum(r["ray_s"] for r in rows)
    print(
        json.dumps(
            {
                "serial_s": round(serial_s, 2),
                "ray_s": round(ray_s, 2),
                "speedup": round(serial_s / ray_s, 3),
                "workers": args.workers,
                "serial_threads": args.threads,
                "ray_cpus": cpus,
                "ray_start_s": round(ray_start_s, 2),
                "ray_warmup_s": round(ray_warmup_s, 2),
                "ray_warm_workers": len(set(warmed)),
                "speedup_with_start": round(serial_s / (ray_s + ray_start_s + ray_warmup_s), 3),
                "phases": [
                    {k: round(v, 3) if isinstance(v, float) else v for k, v in r.items()}
                    for r in rows
                ],
                "repeats": args.repeats,
                "protocol": p.name,
                "setup_s": round(setup_s, 1),
                "matmul_gflops_before": round(gflops_before, 1),
                "matmul_gflops_after": round(gflops_after, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
