"""Is a new look's displacement of z a constant shift? Alignment with each look's mean taken out.

A family core's latent z of a new look sits at chance against the source's latent of the same
pose (docs/results.md section 12), and the look's offset (``model.pose_offset``) adds the
displacement the context measures to every render. If that displacement were one vector per
look, z would align once each look's mean latent is subtracted. This scores
``evaluation.alignment``'s latent alignment and retrieval on the pose-paired test frames of
every new look (the protocol's targets and ``--unseen`` looks), raw and centred (each side's
mean over the paired frames taken out: no pairing is used to centre), with the zero-shot
heads of stored cores.

    python benchmarks/centred_alignment.py \\
        docs/figures/family-edges/quick-family-pose-edges-5k.yaml --looks 64 --seeds 0,1,2 \\
        --unseen 8 --per-look 500 --images 64000 --transitions 5000 --target-horizon 30 \\
        --test-trajectories 10 --cores RUN_OF_FAMILY_PY

Takes every ``benchmarks/family.py`` option; ``--cores`` is required. Ends with one JSON line.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import family as fb

from tem_continual.device import matmul_gflops
from tem_continual.evaluation.alignment import encode_frames, pairing


def main() -> None:
    ap = fb.parser()
    ap.description = __doc__.splitlines()[0]
    args = ap.parse_args()
    args.light = fb._list(args.light, int)
    if not args.cores:
        raise SystemExit("centred_alignment.py: --cores is required (stored cores are scored)")
    base = fb.load_protocol(args.protocol)
    started, gflops = time.perf_counter(), matmul_gflops(1024, 8)
    rows: dict[str, dict[str, dict[str, float]]] = {}
    for key, p, family, model in fb.stored_cells(base, args):
        cell: dict[str, dict[str, float]] = {}
        for look in fb.cell_looks(p, base, family, args.unseen, 0):
            tem = model.with_head(fb.head_for(p, model, family, look, "zero-shot"))
            x = torch.as_tensor(np.asarray(fb.paired_source(p, family, look).frames))
            y = torch.as_tensor(np.asarray(look.test.frames))
            x, y = x.reshape(-1, *x.shape[-3:]), y.reshape(-1, *y.shape[-3:])
            with torch.no_grad():
                zx, zy = encode_frames(model, x), encode_frames(tem, y)
            raw = pairing(x, zx, zy, p.seed)
            centred = pairing(x, zx - zx.mean(dim=0), zy - zy.mean(dim=0), p.seed)
            cell[look.spec.name] = {
                "alignment": raw["latent"] / raw["latent_chance"],
                "retrieval": raw["retrieval"],
                "centred_alignment": centred["latent"] / centred["latent_chance"],
                "centred_retrieval": centred["retrieval"],
            }
            each = ", ".join(f"{k} {v:.3f}" for k, v in cell[look.spec.name].items())
            print(f"{key} {look.spec.name}: {each}")
        rows[key] = cell
    every = [row for cell in rows.values() for row in cell.values()]
    figures = {}
    for key in every[0]:
        values = [r[key] for r in every]
        figures[key] = {"mean": float(np.mean(values)), "std": float(np.std(values))}
    for k, f in figures.items():
        print(f"{k}: {f['mean']:.3f} ± {f['std']:.3f} over {len(every)} (seed, look) pairs")
    print(json.dumps({
        "benchmark": "centred_alignment", "protocol": base.name, "matmul_gflops": round(gflops, 1),
        "seconds": round(time.perf_counter() - started, 1), "figures": figures, "rows": rows,
    }))  # fmt: skip


if __name__ == "__main__":
    main()
