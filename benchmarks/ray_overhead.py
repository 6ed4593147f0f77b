"""What Ray costs on this machine: importing it, starting a local cluster, a tiny task, stopping.

    flock /tmp/tem-cpu.lock python benchmarks/ray_overhead.py [--workers 2]

Starts a private local cluster through RayExecutor (as ``--executor ray`` does), runs no-op
tasks (the first batch includes starting the worker processes, which import torch), then
measures a warm task's round trip one at a time and the throughput of a batch. Ends with one
JSON line, beside a matmul GFLOP/s reference of the same run.
"""

from __future__ import annotations

import argparse
import json
import resource
import time

from tem_continual.device import matmul_gflops


def noop(x: int) -> int:
    return x


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    gflops = matmul_gflops()
    t = time.perf_counter()
    import ray

    import_s = time.perf_counter() - t
    from tem_continual.executor import RayExecutor

    ex = RayExecutor(workers=args.workers, progress=False)
    t = time.perf_counter()
    ex.cpus()
    init_s = time.perf_counter() - t
    t = time.perf_counter()
    ex.map(noop, range(8), num_cpus=1)
    first_s = time.perf_counter() - t
    t = time.perf_counter()
    for i in range(20):
        ex.map(noop, [i], num_cpus=1)
    roundtrip_ms = (time.perf_counter() - t) / 20 * 1000
    t = time.perf_counter()
    ex.map(noop, range(200), num_cpus=1)
    batch_ms = (time.perf_counter() - t) / 200 * 1000
    t = time.perf_counter()
    ex.close()
    shutdown_s = time.perf_counter() - t
    print(
        json.dumps(
            {
                "ray": ray.__version__,
                "workers": args.workers,
                "import_s": round(import_s, 2),
                "init_s": round(init_s, 2),
                "first_8_tasks_s": round(first_s, 2),
                "warm_task_roundtrip_ms": round(roundtrip_ms, 1),
                "batch_of_200_ms_per_task": round(batch_ms, 2),
                "shutdown_s": round(shutdown_s, 2),
                "driver_peak_rss_mb": round(
                    resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1
                ),
                "matmul_gflops": round(gflops, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
