"""HeadStore benchmark: ``load(name)`` latency against the number of stored heads; disk per head.

Latency: one store (SQLite in a temporary directory) is filled through the public API, in
steps, with small heads (the tiny architecture the tests use), 10 versions per environment;
after each step ``--samples`` loads of random environments' latest versions are timed on a
store instance that has already cached the core (so a load reads the head's row and its blob
only), and p50/p95 are reported. The first, cold load of a fresh instance (core read too) is
reported as well.

Bytes: at the protocol's model sizes (default protocols/paper.yaml), the growth of the store
directory (database after a WAL checkpoint + blob files) per added head, against the size of
one safetensors file holding a whole model (head + core), what storing a model per
environment would cost.

    flock /tmp/tem-cpu.lock python benchmarks/store.py [--counts 10,1000,10000] [--samples 300]

Ends with one JSON line: {"load_p50_ms": {"10": ..}, "head_bytes": .., "model_bytes": .., ...}.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import tempfile
import time
from pathlib import Path

import torch
from safetensors.torch import save

from tem_continual.models.tem import TEM, Head, TEMArchitecture
from tem_continual.protocol import ModelConfig, load_protocol
from tem_continual.seeds import seed_torch
from tem_continual.store import HeadStore

ROOT = Path(__file__).resolve().parents[1]
TINY = TEMArchitecture(
    ModelConfig(
        latent_dim=8, head_channels=4, core_channels=[8], predictor_hidden=16, predictor_factors=16
    ),
    n_actions=3,
    frame_size=16,
)
VERSIONS_PER_ENV = 10


def disk_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    k = (len(ordered) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(ordered) - 1)
    return ordered[lo] + (ordered[hi] - ordered[lo]) * (k - lo)


def env_name(i: int) -> str:
    return f"env{i // VERSIONS_PER_ENV:05d}"


def fill(store: HeadStore, core_id: str, start: int, stop: int) -> float:
    t = time.perf_counter()
    for i in range(start, stop):
        store.save_head(env_name(i), Head(TINY), core_id, metrics={"i": i})
    return time.perf_counter() - t


def time_loads(store: HeadStore, n_heads: int, samples: int, rng: random.Random) -> list[float]:
    envs = sorted({env_name(i) for i in range(n_heads)})
    store.load(envs[0])  # the core is cached from here on
    out = []
    for _ in range(samples):
        name = rng.choice(envs)
        t = time.perf_counter()
        store.load(name)
        out.append((time.perf_counter() - t) * 1e3)
    return out


def head_and_model_bytes(protocol: Path, heads: int, tmp: Path) -> dict[str, int]:
    p = load_protocol(protocol)
    seed_torch(0)
    model = TEM.build(p.model, n_actions=3, frame_size=p.data.frame_size)
    where = tmp / "sizes"
    with HeadStore(where, create=True) as store:
        core_id = store.save_core(model)
    before = disk_bytes(where)
    with HeadStore(where, create=True) as store:
        for _ in range(heads):
            store.save_head("target", model.new_head(), core_id, provenance={"method": "paper"})
        head_file = store.show("target").blob_size
        core_file = store.list_cores()[0].blob_size
    after = disk_bytes(where)  # closed: the WAL is checkpointed into store.db
    full = {f"head.{k}": v for k, v in model.head.state_dict().items()}
    full.update({f"core.{k}": v for k, v in model.core.state_dict().items()})
    split = model.parameter_split()
    return {
        "head_bytes": round((after - before) / heads),
        "model_bytes": len(save(full)),
        "head_file_bytes": head_file,
        "core_file_bytes": core_file,
        "head_params": split["head"],
        "model_params": split["total"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", default="10,1000,10000")
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--protocol", type=Path, default=ROOT / "protocols" / "paper.yaml")
    ap.add_argument("--size-heads", type=int, default=20, help="heads added to measure bytes")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    counts = sorted(int(c) for c in args.counts.split(","))
    torch.set_num_threads(1)
    seed_torch(args.seed)
    rng = random.Random(args.seed)
    p50: dict[str, float] = {}
    p95: dict[str, float] = {}
    cold: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="tem-store-bench-") as tmp_name:
        tmp = Path(tmp_name)
        store = HeadStore(tmp / "latency", create=True)
        core_id = store.save_core(TEM(TINY))
        have = 0
        for n in counts:
            seconds = fill(store, core_id, have, n)
            if n > have:
                print(
                    f"filled {have} -> {n} heads in {seconds:.1f} s "
                    f"({seconds / (n - have) * 1e3:.1f} ms per save_head)",
                    flush=True,
                )
            have = n
            t = time.perf_counter()
            fresh = HeadStore(tmp / "latency")
            fresh.load(env_name(0))
            cold[str(n)] = round((time.perf_counter() - t) * 1e3, 3)
            fresh.close()
            ms = time_loads(store, n, args.samples, rng)
            p50[str(n)] = round(statistics.median(ms), 3)
            p95[str(n)] = round(percentile(ms, 0.95), 3)
            print(
                f"{n:>6} heads: load p50 {p50[str(n)]:.3f} ms, p95 {p95[str(n)]:.3f} ms, "
                f"cold open + first load {cold[str(n)]:.1f} ms",
                flush=True,
            )
        store.close()
        sizes = head_and_model_bytes(args.protocol, args.size_heads, tmp)
    lo, hi = str(counts[0]), str(counts[-1])
    ratio = round(p50[hi] / p50[lo], 3)
    print(
        f"p50 at {hi} heads / p50 at {lo}: {ratio}; at {args.protocol.name}'s sizes a head adds "
        f"{sizes['head_bytes']} bytes on disk, a whole model is {sizes['model_bytes']} bytes "
        f"({sizes['head_bytes'] / sizes['model_bytes']:.4f} of it)"
    )
    result = {
        "load_p50_ms": p50,
        "head_bytes": sizes["head_bytes"],
        "model_bytes": sizes["model_bytes"],
        "load_p95_ms": p95,
        "cold_first_load_ms": cold,
        "p50_ratio_largest_to_smallest": ratio,
        "head_file_bytes": sizes["head_file_bytes"],
        "core_file_bytes": sizes["core_file_bytes"],
        "head_params": sizes["head_params"],
        "model_params": sizes["model_params"],
        "samples": args.samples,
        "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
