"""Choose ``model.pose_offset_decay`` on looks the bar never scores.

The look's offset (``model.pose_offset``) adds to a pose core's renders where the context puts
a new look's latents from the source's: a mean over the C context frames of z_t - r(p_t).
The displacement changes with the pose, so the frames nearest the poses predicted next may say
more about it; ``model.pose_offset_decay`` λ weighs the frame k steps before the last λ^k.
Choosing λ on the looks the bar is judged on would fit the test, so this scores every λ of a
grid on **validation looks**: ``--valid-looks`` new looks drawn like the unseen ones but from
``--valid-seed`` (not ``benchmarks/family.py``'s unseen seed), each with its own test
trajectories, the head made zero-shot from its first observation. The chosen λ is the one with
the lowest mean error over every (seed, look), as a ratio to λ = 1 (the plain mean).

    python benchmarks/offset_decay.py docs/figures/family-edges/quick-family-pose-edges-5k.yaml \\
        --looks 64 --seeds 0,1,2 --per-look 500 --images 64000 --transitions 5000 \\
        --target-horizon 30 --test-trajectories 10 --cores RUN_OF_FAMILY_PY --out OUT

Every ``benchmarks/family.py`` option is taken (they name the cells, the cores and the test
set); ``--cores`` is required (stored cores are re-used, never trained here). Writes
``OUT/offset_decay.json`` and ``OUT/offset_decay.png``; ends with one JSON line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import family as fb

from tem_continual.data import load_or_collect_trajectories
from tem_continual.device import matmul_gflops
from tem_continual.evaluation.metrics import frame_scores, split_context, unroll_predictions
from tem_continual.evaluation.plots import save_figure
from tem_continual.family import EnvironmentFamily, unseen_looks
from tem_continual.models.base import to_float
from tem_continual.protocol import Protocol

#: the validation looks' index offset past the sequence's environments: their own D_T's
#: first observation (the zero-shot head's image) is seeded apart from every scored look's
VALID_INDEX = 100


def validation_looks(p: Protocol, count: int, seed: int) -> list[fb.ScoredLook]:
    """``count`` new looks of ``seed``'s unseen stream, named ``valid<i>``, each with its test
    trajectories and its first observation."""
    names = [s.name for s in p.sequence]
    out = []
    for i, spec in enumerate(unseen_looks(p, count=count, seed=seed)):
        spec = dataclasses.replace(spec, name=f"valid{i:02d}")
        index = len(names) + VALID_INDEX + i
        test = load_or_collect_trajectories(
            spec, p.data.test_trajectories, p.test_steps(spec.name), p.seed, p.data.explore,
            progress=False,
        )  # fmt: skip
        first = to_float(fb.first_transition(p, spec, index).obs[:1])
        out.append(fb.ScoredLook(spec, test, first, False, index, None))
    return out


@torch.no_grad()
def errors_over_decays(
    p: Protocol, model: Any, family: EnvironmentFamily, looks: list, decays: list[float]
) -> dict[str, list[float]]:
    """Each look's mean K-step error (MSE) at every λ of ``decays``: {look: [error per λ]}."""
    pred = model.core.predictor
    c = p.evaluation.context
    out: dict[str, list[float]] = {}
    for look in looks:
        tem = model.with_head(fb.head_for(p, model, family, look, "zero-shot"))
        frames, actions = np.asarray(look.test.frames), np.asarray(look.test.actions)
        truth = split_context(frames, actions, c)[3]
        row = []
        for decay in decays:
            pred.offset, pred.offset_decay = True, decay
            predicted = unroll_predictions(tem, frames, actions, context=c)
            row.append(float(frame_scores(predicted, truth)["mse"].mean()))
        out[look.spec.name] = row
        each = ", ".join(f"λ={d:g} {e:.5f}" for d, e in zip(decays, row, strict=True))
        print(f"{look.spec.name}: {each}")
    return out


def plot(decays: list[float], ratios: dict[str, list[float]], path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5), layout="constrained")
    for name, r in ratios.items():
        ax.plot(decays, r, marker="o", label=name)
    ax.axhline(1.0, color="grey", lw=0.8, ls=":")
    ax.set_xlabel("model.pose_offset_decay λ")
    ax.set_ylabel("mean K-step error / λ = 1's")
    ax.set_title("validation looks (never scored by the bar)")
    ax.legend()
    save_figure(fig, path)


def main() -> None:
    ap = fb.parser()
    ap.description = __doc__.splitlines()[0]
    ap.add_argument("--decays", default="1,0.85,0.7,0.5,0.3,0", help="the λ grid (1 first)")
    ap.add_argument("--valid-looks", type=fb._positive, default=8)
    ap.add_argument("--valid-seed", type=int, default=2_000)
    args = ap.parse_args()
    args.light = fb._list(args.light, int)
    try:
        decays = [fb._unit(d) for d in fb._list(args.decays)]
    except (ValueError, argparse.ArgumentTypeError) as e:
        ap.error(f"--decays {args.decays!r}: {e}")
    if not args.cores or decays[:1] != [1.0]:
        raise SystemExit("offset_decay.py: --cores is required and --decays must start at 1")
    if args.valid_seed == fb.UNSEEN_SEED:
        raise SystemExit(f"offset_decay.py: --valid-seed {args.valid_seed} draws the scored looks")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = fb.load_protocol(args.protocol)
    started, gflops = time.perf_counter(), matmul_gflops(1024, 8)
    errors: dict[str, dict[str, list[float]]] = {}
    for key, p, family, model in fb.stored_cells(base, args):
        looks = validation_looks(p, args.valid_looks, args.valid_seed)
        errors[key] = errors_over_decays(p, model, family, looks, decays)
    ratios = {  # per cell: the mean over its looks of error / λ = 1's error
        cell: [float(np.mean([e[i] / e[0] for e in rows.values()])) for i in range(len(decays))]
        for cell, rows in errors.items()
    }
    overall = [float(np.mean([r[i] for r in ratios.values()])) for i in range(len(decays))]
    chosen = decays[int(np.argmin(overall))]
    for i, d in enumerate(decays):
        per = ", ".join(f"{cell} {r[i]:.3f}" for cell, r in ratios.items())
        print(f"λ={d:g}: error / λ=1's {overall[i]:.3f} ({per})")
    print(f"chosen: model.pose_offset_decay {chosen:g}")
    figures = {"decays": decays, "ratio_to_plain_mean": overall, "per_cell": ratios,
               "chosen": chosen}  # fmt: skip
    (out / "offset_decay.json").write_text(json.dumps({**figures, "errors": errors}, indent=1))
    plot(decays, {**ratios, "mean": overall}, out / "offset_decay.png")
    print(json.dumps({
        "benchmark": "offset_decay", "protocol": base.name, "valid_seed": args.valid_seed,
        "valid_looks": args.valid_looks, "matmul_gflops": round(gflops, 1),
        "seconds": round(time.perf_counter() - started, 1), "figures": figures,
    }))  # fmt: skip


if __name__ == "__main__":
    main()
