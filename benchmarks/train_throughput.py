"""Training throughput of TEM phase I, phase II and the Oh baseline, against this CPU's matmul rate.

Each phase runs through the project's own training loop (``tem_continual.training``) on
synthetic uint8 frames of the protocol's size (throughput does not depend on pixel values), at
the protocol's model widths and batch sizes. FLOPs per image are counted with
``torch.utils.flop_counter`` over one minibatch's forward and backward pass (the optimiser step
is not counted). Each phase is timed in ``--slices`` short slices, and the float32 2048x2048
matmul rate is sampled before the first slice and after every one: each slice is judged against
the better of the two samples around it (the rate of a shared machine moves by up to 3x within a
run, measured here, so a reference taken minutes away says little), and utilisation = the
training FLOPs of all slices over what the machine could do in their time at those rates.
``matmul_spread`` (the samples' range over the best) says how far the machine moved;
``slice_ratio_spread`` how far the slices' own ratios did, which is what the interleaving is for.

    python benchmarks/train_throughput.py [--protocol protocols/paper.yaml] [--seconds 20]

"Images" are: phase I, frames reconstructed; phase II, predicted transitions (a window of k
latent steps counts k); Oh, predicted frames of the 1-step stage. Phase II is timed for the
protocol's core and for a recurrent core of the same sizes (``model.dynamics: recurrent``),
warmed on ``--context`` latents (default: the protocol's) before the unroll. Ends with one JSON
line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
from pathlib import Path
from types import SimpleNamespace

import torch
from torch.utils.flop_counter import FlopCounterMode

from tem_continual.device import matmul_gflops
from tem_continual.models import TEM, OhModel
from tem_continual.protocol import load_protocol
from tem_continual.seeds import generator, seed_torch
from tem_continual.training.baseline import multistep_loss_fn
from tem_continual.training.loop import channels_last, only_trainable, train
from tem_continual.training.phases import (
    abstractor_parameters,
    encode_frames,
    phase1_loss_fn,
    phase2_loss_fn,
    phase2_windows,
)
from tem_continual.training.windows import windows_from_transitions

ROOT = Path(__file__).resolve().parents[1]
N_ACTIONS = 3


def flops_per_sample(loss_fn, model, params, batch: int) -> float:
    idx = torch.arange(batch)
    with (
        only_trainable(model, params),
        channels_last(model),
        FlopCounterMode(display=False) as counter,
    ):
        loss, _ = loss_fn(idx)
        grads = torch.autograd.grad(loss, params, allow_unused=True)
    del grads
    return counter.get_total_flops() / batch


def timed(
    loss_fn, params, model, available: int, n: int, batch: int, lr: float, desc: str, warm: bool
):
    """The loop's History over about n of ``available`` samples (after a short warm-up run
    when ``warm``: a phase's first slice)."""
    kw = dict(batch_size=batch, lr=lr, schedule="constant", model=model, desc=desc)
    if warm:
        train(loss_fn, params, min(available, 4 * batch), epochs=1, progress=False, **kw)
    if n <= available:
        return train(loss_fn, params, n, epochs=1, progress=False, **kw)
    epochs = math.ceil(n / available)
    return train(loss_fn, params, available, epochs=epochs, progress=False, **kw)


def synthetic(n: int, size: int, seed: int = 0) -> SimpleNamespace:
    g = generator(seed)
    frames = torch.randint(0, 256, (n + 1, size, size, 3), dtype=torch.uint8, generator=g)
    actions = torch.randint(0, N_ACTIONS, (n,), generator=g)
    return SimpleNamespace(obs=frames[:-1], next_obs=frames[1:], actions=actions, meta={})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--protocol", default=str(ROOT / "protocols" / "paper.yaml"))
    ap.add_argument("--seconds", type=float, default=20.0, help="rough time per phase")
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--context", type=int, default=None, help="phase II warm-up latents")
    ap.add_argument("--slices", type=int, default=6, help="timed slices per phase")
    ap.add_argument("--matmul-repeats", type=int, default=10, help="matmuls per sample")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    protocol = load_protocol(args.protocol)
    if protocol.model.dynamics == "pose":
        ap.error(
            f"{args.protocol}: model.dynamics: pose trains small MLPs on recorded poses, not the "
            "latent unrolls this benchmark measures; give a markov or recurrent protocol"
        )
    size = protocol.data.frame_size
    p1, p2 = protocol.training.phase1, protocol.training.phase2
    stage = protocol.baseline.curriculum[0]
    seed_torch(0)

    before = matmul_gflops(repeats=30)  # the yardstick every benchmark shares (device.py)
    print(f"float32 {2048}x{2048} matmul: {before:.1f} GFLOP/s on {args.threads} threads")

    tem = TEM.build(protocol.model, N_ACTIONS, size)
    oh = OhModel.build(protocol.baseline, N_ACTIONS, size)
    results = {}

    # The matmul rate of a shared machine drifts (measured here: 34 to 116 GFLOP/s within one
    # run), so every slice of every phase is bracketed by its own samples and judged by them.
    samples = [before]
    ratios: list[float] = []

    def run(name, loss_fn, params, model, available, batch, lr, per_sample: int, guess: float):
        fl = flops_per_sample(loss_fn, model, params, batch) / per_sample
        n = max(2 * batch, math.ceil(args.seconds * guess / batch) * batch)
        per_slice = max(batch, math.ceil(n / per_sample / args.slices))
        done = seconds = attainable = 0.0
        for i in range(args.slices):
            history = timed(loss_fn, params, model, available, per_slice, batch, lr, name, i == 0)
            samples.append(matmul_gflops(repeats=args.matmul_repeats))
            # the machine's attainable rate around this slice: the better of its two samples.
            # One low sample (a core still busy, a clock not yet up) would otherwise pass for
            # high utilisation: an idle run measured 119.8 GFLOP/s before and read 0.81; the
            # next, 176.6 and 0.61.
            yardstick = max(samples[-2], samples[-1])
            images = history.samples * per_sample
            done += images
            seconds += history.seconds
            attainable += history.seconds * yardstick
            ratios.append(images * fl / history.seconds / 1e9 / yardstick)
        rate = done / seconds
        results[name] = (rate, fl, seconds, attainable / seconds)
        print(
            f"{name}: {rate:.1f} img/s, {fl / 1e9:.3f} GFLOP/img, {rate * fl / 1e9:.1f} GFLOP/s "
            f"over {args.slices} slices (matmul around them {attainable / seconds:.1f} GFLOP/s on "
            f"average; slice ratios {', '.join(f'{r:.2f}' for r in ratios[-args.slices :])})"
        )

    data = synthetic(4096, size)
    run(
        "phase1",
        phase1_loss_fn(tem, data.obs, p1),
        abstractor_parameters(tem),
        tem,
        len(data.obs),
        p1.batch_size,
        p1.lr,
        1,
        250,
    )
    context = args.context or protocol.phase2_context
    windows = phase2_windows(data, p2, context)
    for name, dynamics in (("phase2", protocol.model.dynamics), ("phase2_recurrent", "recurrent")):
        if name == "phase2_recurrent" and dynamics == protocol.model.dynamics:
            continue
        seed_torch(0)
        core = TEM.build(dataclasses.replace(protocol.model, dynamics=dynamics), N_ACTIONS, size)
        core.head, core.core.encoder, core.core.decoder = (
            tem.head,
            tem.core.encoder,
            tem.core.decoder,
        )
        latents = encode_frames(core, windows.pool)
        run(
            name,
            phase2_loss_fn(core, windows, latents, p2, context),
            list(core.core.predictor.parameters()),
            core,
            len(windows),
            p2.batch_size,
            p2.lr,
            p2.unroll,
            600,
        )
    windows1 = windows_from_transitions(data, stage.steps)
    run(
        "oh",
        multistep_loss_fn(oh, windows1),
        list(oh.parameters()),
        oh,
        len(windows1),
        stage.batch_size,
        stage.lr,
        stage.steps,
        50,
    )
    after = samples[-1]
    gflops = max(samples)
    spread = (max(samples) - min(samples)) / max(samples)
    ratio_spread = (max(ratios) - min(ratios)) / max(ratios)
    print(
        f"matmul samples {', '.join(f'{g:.1f}' for g in samples)} GFLOP/s "
        f"(spread {spread:.0%} of the best); slice ratios spread {ratio_spread:.0%}"
    )
    # the timed runs together: FLOPs done over what the machine could have done meanwhile,
    # each phase at the rate measured around it
    flops = sum(r * f * t for r, f, t, _ in results.values())
    attainable = sum(t * g * 1e9 for _, _, t, g in results.values())
    utilisation = flops / attainable
    print(
        json.dumps(
            {
                "phase1_img_per_s": round(results["phase1"][0], 1),
                "phase2_img_per_s": round(results["phase2"][0], 1),
                **(
                    {
                        "phase2_recurrent_img_per_s": round(results["phase2_recurrent"][0], 1),
                        "phase2_recurrent_gflop_per_img": round(
                            results["phase2_recurrent"][1] / 1e9, 4
                        ),
                    }
                    if "phase2_recurrent" in results
                    else {}
                ),
                "oh_img_per_s": round(results["oh"][0], 1),
                "phase1_gflop_per_img": round(results["phase1"][1] / 1e9, 4),
                "phase2_gflop_per_img": round(results["phase2"][1] / 1e9, 4),
                "oh_gflop_per_img": round(results["oh"][1] / 1e9, 4),
                "matmul_gflops": round(gflops, 1),
                "matmul_gflops_before": round(before, 1),
                "matmul_gflops_after": round(after, 1),
                "matmul_gflops_samples": [round(g, 1) for g in samples],
                "matmul_spread": round(spread, 3),
                "slices": args.slices,
                "slice_ratio_spread": round(ratio_spread, 3),
                "utilisation": round(utilisation, 3),
                "utilisation_per_phase": {
                    name: round(r * f / 1e9 / g, 3) for name, (r, f, _, g) in results.items()
                },
                "threads": args.threads,
            }
        )
    )


if __name__ == "__main__":
    main()
