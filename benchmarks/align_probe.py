"""Can a family core's encoder learn to align its looks at all? The alignment objective alone.

The family pass mixes the alignment term with every look's reconstruction, and its cores leave
the looks at chance alignment even on the poses they trained on (docs/results.md section 12).
This probe separates "cannot be learnt" from "is not learnt in that mix": it takes a stored
family core and trains only its look conditioner and shared encoder f_S on the cosine InfoNCE
between two looks of one pose (``align: cosine``'s term, or ``--align centred``'s), on the
first poses of the family's pose-paired frames, and holds the last ``--held`` poses out. It
prints the loss as it goes and, before and after, the retrieval of the pose-paired frame (each
look's frame of a pose against the source's frames of every pose of the split, by Euclidean
latent distance as the pose core localises) and the alignment over chance, on the training
poses and on the held-out ones.

``--looks M`` trains on a family of M looks drawn with the protocol's family seed (the core's
own looks first, since a family of 16 is the first 16 of a family of 64), and ``--unseen U``
also scores U looks nobody trains on (the protocol's unseen stream, the source D_T replayed in
each): whether more looks make the alignment reach looks the probe never saw.

    python benchmarks/align_probe.py protocols/quick-family.yaml CORE.safetensors \\
        [--steps 2000] [--lr 3e-4] [--batch 32] [--held 100] [--every 200] [--looks M] \\
        [--unseen U] [--align cosine|centred] [--joint W] [--jitter] [--input edges]
        [--depth W] [--transitions P] [--save PATH]

``--joint W`` trains with the family pass's whole loss instead (every look's reconstruction
and KL, the translation term, and the cosine term at weight W; f_S, g_S and the look
conditioner): can a latent that the default core's heads draw from also be aligned, or does
the alignment overwrite what draws a frame? Each split then also scores its heads'
reconstruction over that split's frames' mean image (1: no better than painting the mean).
``--save PATH`` keeps the trained core (safetensors), its source head made again from the
trained conditioner as the trainer makes it.

``--jitter`` recolours each sample's look as the term trains (a random channel order and
per-channel gains, the same for a pose's frame and its head's frame): does a palette per
sample, on top of the family's looks, close the gap between trained and unseen looks?
Scoring is on the frames as they are.

``--input edges`` gives the encoder each frame's Sobel edges instead of its colours, in
training and in scoring: is what an unseen look shares with the family its geometry's edges?

``--depth W`` adds a geometry term at weight W beside the InfoNCE (not with ``--joint``): a
small head (two linear layers) reads each side's latent and regresses the depth of its pose
(the engine's depth buffer of the source's frame, the same in every look: the pose alone fixes
it), pooled to 16 x 16 on a log scale. Depth is a dense target every look shares; the InfoNCE
alone sees one bit per negative. Every split then also scores the head's depth error over the
error of the split's mean depth map, and ``depth_retrieval``: each look's predicted depth map
against the source frames' true ones (localising by geometry itself).

``--transitions P`` trains and scores on the first P transitions of the source's D_T in every
look (default: the family's ``family.transitions``): do more poses per look carry the key to
poses it never trained on?

``--steps 0`` scores a stored core as it is (``before`` and ``after`` are then the same).

``CORE`` is a family core saved by `benchmarks/family.py` (its ``cores/`` folder) for that
protocol's family. Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from collections.abc import Callable

import torch
from torch import nn
from torch.nn import functional as F

from tem_continual.data.datasets import replay_depth
from tem_continual.device import matmul_gflops
from tem_continual.errors import TemContinualError
from tem_continual.family import EnvironmentFamily
from tem_continual.models import TEM, checkpoint
from tem_continual.models.base import to_float, to_uint8
from tem_continual.models.localiser import depth_reader, depth_target, edges
from tem_continual.protocol import Protocol, load_protocol
from tem_continual.trainers import LOOK_FRAMES
from tem_continual.training.family import (
    INFONCE,
    Recolour,
    family_loss_fn,
    family_parameters,
    pair_means,
)

#: D_T is trajectories end to end, so poses within NEAR indices are mostly NEAR steps apart
NEAR = 3


@torch.no_grad()
def pose_pairing(
    model: TEM,
    looks: torch.Tensor,
    poses: slice,
    reader: nn.Module | None = None,
    depth: torch.Tensor | None = None,
) -> dict[str, float]:
    """Retrieval and alignment / chance of looks 1..M-1 against look 0 (the source) over the
    frames ``looks[:, poses]``, each look's head from its first frame of the split; and the
    retrieval within ``NEAR`` poses, which tells a latent that confuses neighbouring steps
    from one that sends a frame elsewhere in the maze. With --depth's ``reader`` and the true
    ``depth`` targets (N, DEPTH_SIZE**2) of every pose, also the head's depth error over the
    split's mean depth map's and the retrieval of each frame by its predicted depth map among
    the source frames' true ones."""
    model.eval()
    z, recon = [], []
    for m in range(looks.shape[0]):
        frames = to_float(looks[m, poses])
        head = model.look_head(frames[:1])
        z.append(model.encode(frames, head))
        drawn = model.decode(z[-1], head)
        mean_image = (frames.mean(dim=0, keepdim=True) - frames).pow(2).mean()
        recon.append(float((drawn - frames).pow(2).mean() / mean_image.clamp_min(1e-12)))
    n = len(z[0])
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(0))
    retrieval, near, ratio = [], [], []
    for zm in z[1:]:
        offset = (torch.cdist(zm, z[0]).argmin(1) - torch.arange(n)).abs()
        retrieval.append(float((offset == 0).double().mean()))
        near.append(float((offset <= NEAR).double().mean()))
        pair = (zm - z[0]).pow(2).sum(1).mean()
        ratio.append(float(pair / (zm - z[0][perm]).pow(2).sum(1).mean().clamp_min(1e-12)))
    return {
        "retrieval": round(sum(retrieval) / len(retrieval), 4),
        "retrieval_chance": round(1 / n, 4),
        # the nearest source frame within NEAR poses of the pair: a miss there is a near one
        "retrieval_near": round(sum(near) / len(near), 4),
        "alignment_to_chance": round(sum(ratio) / len(ratio), 3),
        # every look's head (look 0 the source's too): its reconstruction / the mean image
        "recon_to_mean_image": round(sum(recon) / len(recon), 3),
        **({} if reader is None or depth is None else _depth_figures(z, reader, depth[poses])),
    }


def _depth_figures(
    z: list[torch.Tensor], reader: nn.Module, truth: torch.Tensor
) -> dict[str, float]:
    """--depth's figures over looks 1.. (look 0, the source, is where the map's truth lives)."""
    reader.eval()
    base = (truth - truth.mean(dim=0, keepdim=True)).pow(2).mean().clamp_min(1e-12)
    errors, hits = [], []
    for zm in z[1:]:
        guess = reader(zm)
        errors.append(float((guess - truth).pow(2).mean() / base))
        offset = torch.cdist(guess, truth).argmin(1) - torch.arange(len(truth))
        hits.append(float((offset == 0).double().mean()))
    reader.train()
    return {
        "depth_to_mean": round(sum(errors) / len(errors), 3),
        "depth_retrieval": round(sum(hits) / len(hits), 4),
    }


#: the six orders of a frame's colour channels, one drawn per sample by --jitter
CHANNEL_ORDERS = torch.tensor([[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]])


def palette(gain: tuple[float, float] = (0.5, 1.5)) -> Callable[[int], Recolour]:
    """``--jitter``'s recolouring for :func:`pair_means`: per sample, a random order of the
    colour channels and a gain drawn in ``gain`` for each, the same for the pose's frame and
    the frame its head is made from, so the recoloured frames are one look still. 128 looks
    are 128 palettes; this makes every sample a new one, the photometric half of domain
    randomisation, so the encoder cannot key on a palette."""

    def draw(b: int) -> Recolour:
        order = CHANNEL_ORDERS[torch.randint(0, len(CHANNEL_ORDERS), (b,))]
        scale = torch.empty(b, 3).uniform_(*gain)[:, :, None, None]
        rows = torch.arange(b)[:, None]

        def recolour(frames: torch.Tensor) -> torch.Tensor:
            return (frames[rows, order] * scale.to(frames.device)).clamp(0.0, 1.0)

        return recolour

    return draw


def edge_frames(frames: torch.Tensor, batch: int = 4096) -> torch.Tensor:
    """uint8 frames (..., S, S, 3) -> uint8 edge frames of the same shape (``--input edges``):
    :func:`tem_continual.models.localiser.edges` (the grey image's Sobel responses and their
    magnitude, each frame scaled by its largest), quantised to uint8 levels."""
    shape = frames.shape
    flat = frames.reshape(-1, *shape[-3:])
    out = [to_uint8(edges(to_float(flat[i : i + batch]))) for i in range(0, len(flat), batch)]
    return torch.cat(out).reshape(shape)


def probe_protocol(
    p: Protocol,
    looks: int | None,
    unseen: int,
    core_seed: int | None = None,
    transitions: int | None = None,
) -> Protocol:
    """``p`` with a family of ``looks`` looks (None: its own) and ``unseen`` unseen looks;
    with ``core_seed`` S, as benchmarks/family.py's cell of seed S (the protocol's seed S, so
    the source's D_T is that core's, and its family drawn with S); with ``transitions`` P,
    the first P transitions of the source's D_T replayed in every look (the poses the probe
    trains and scores on; None: the family's own ``family.transitions``)."""
    if p.family is None:
        raise TemContinualError(f"{p.name}: the protocol has no source family")
    if looks is not None and looks < 2:
        raise TemContinualError(f"--looks must be at least 2, got {looks}")
    if unseen < 0:
        raise TemContinualError(f"--unseen must be at least 0, got {unseen}")
    if core_seed is not None and core_seed < 0:
        raise TemContinualError(f"--core-seed must be at least 0, got {core_seed}")
    if transitions is not None and transitions < 2:
        raise TemContinualError(f"--transitions must be at least 2, got {transitions}")
    fam = p.family if looks is None else dataclasses.replace(p.family, looks=looks)
    if transitions is not None:
        fam = dataclasses.replace(fam, transitions=transitions)
    if core_seed is not None:
        p, fam = p.for_seed(core_seed), dataclasses.replace(fam, seed=core_seed)
    ev = dataclasses.replace(p.evaluation, unseen_looks=unseen)
    return dataclasses.replace(p, family=fam, evaluation=ev)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("protocol")
    ap.add_argument("core", help="a family core saved by benchmarks/family.py")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--held", type=int, default=100, help="last poses held out of training")
    ap.add_argument("--every", type=int, default=200, help="print the loss every N steps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--looks", type=int, default=None, help="train on M looks")
    ap.add_argument("--unseen", type=int, default=0, help="also score U looks nobody trains on")
    ap.add_argument(
        "--transitions", type=int, default=None, metavar="P",
        help="the first P transitions of the source's D_T in every look: the poses trained "
        "and scored on (default: the protocol's family.transitions)",
    )  # fmt: skip
    ap.add_argument(
        "--align", choices=("cosine", "centred"), default="cosine", help="phase1.align's term"
    )
    ap.add_argument(
        "--joint", type=float, default=None, metavar="W",
        help="train the family pass's whole loss (reconstruction, KL, translation) with the "
        "cosine term at weight W, not the term alone",
    )  # fmt: skip
    ap.add_argument(
        "--core-seed", type=int, default=None, metavar="S",
        help="CORE is benchmarks/family.py's core of seed S: the protocol's seed S and its "
        "family drawn with S, as that cell's (default: the protocol's own)",
    )  # fmt: skip
    ap.add_argument(
        "--jitter", action="store_true",
        help="recolour each sample's look (channel order, per-channel gains 0.5-1.5) as the "
        "term trains (not with --joint)",
    )  # fmt: skip
    ap.add_argument(
        "--input", choices=("frames", "edges"), default="frames",
        help="what the encoder sees, in training and scoring alike: the frames, or their "
        "Sobel edges (colour and light removed)",
    )  # fmt: skip
    ap.add_argument(
        "--depth", type=float, default=None, metavar="W",
        help="also regress each pose's depth map (the engine's depth buffer) from the latent, "
        "at weight W beside the InfoNCE (not with --joint)",
    )  # fmt: skip
    ap.add_argument("--save", default=None, help="keep the trained core here (safetensors)")
    args = ap.parse_args()
    if args.joint is not None and not args.joint >= 0:
        raise SystemExit(f"error: --joint must be a weight of at least 0, got {args.joint}")
    if args.depth is not None and not args.depth > 0:
        raise SystemExit(f"error: --depth must be a weight above 0, got {args.depth}")
    if args.depth is not None and args.joint is not None:
        raise SystemExit("error: --depth trains beside the term alone; it does not go with --joint")
    if args.jitter and args.joint is not None:
        raise SystemExit("error: --jitter trains the term alone; it does not go with --joint")
    started = time.perf_counter()
    rate = matmul_gflops()
    try:
        p = load_protocol(args.protocol)
        model = checkpoint.load(args.core, TEM)
        if model.core.looks is None:
            raise TemContinualError(f"{args.core}: not a family core (model.look_dim is 0)")
        p = probe_protocol(p, args.looks, args.unseen, args.core_seed, args.transitions)
        family = EnvironmentFamily(p, progress=True)
        looks = family.look_frames()
        n = looks.shape[1]
        # the unseen looks behind the source: pose_pairing scores looks 1.. against look 0
        unseen = torch.stack(
            [looks[0], *(family.look_transitions(u).obs[:n] for u in family.unseen_names)]
        )
        depth = None
        if args.depth is not None:  # the source's poses' depth: every look's, pose by pose
            depth = depth_target(replay_depth(p.source, family.transitions(p.source.name), n))
    except TemContinualError as exc:
        raise SystemExit(f"error: {exc}") from None
    if args.input == "edges":
        looks, unseen = edge_frames(looks), edge_frames(unseen)
    m_looks = looks.shape[0]
    if not 0 < args.held < n - 1 or m_looks < 2:
        raise SystemExit(f"error: --held must leave training poses: {n} poses, {m_looks} looks")
    train, held = slice(0, n - args.held), slice(n - args.held, n)

    torch.manual_seed(args.seed)
    reader = None if depth is None else depth_reader(p.model.latent_dim)

    def pairing() -> dict[str, dict[str, float]]:
        out = {
            "train": pose_pairing(model, looks, train, reader, depth),
            "held": pose_pairing(model, looks, held, reader, depth),
        }
        if len(unseen) > 1:
            out["unseen_train"] = pose_pairing(model, unseen, train, reader, depth)
            out["unseen_held"] = pose_pairing(model, unseen, held, reader, depth)
        return out

    before = pairing()
    print("before", json.dumps(before), flush=True)
    torch.manual_seed(args.seed)
    b, kept = args.batch, n - args.held
    depth_curve: list[float] = []
    term = INFONCE[args.align]

    def batch_loss() -> torch.Tensor:
        """The term on a batch of training pairs: two looks of one pose, as the family pass."""
        pose = torch.randint(0, kept, (b,))
        look = torch.randint(0, m_looks, (b,))
        other = (look + torch.randint(1, m_looks, (b,))) % m_looks
        recolour = palette() if args.jitter else None
        a, c = pair_means(model, looks, look, other, pose, kept, recolour)
        loss = term(a, c)
        if reader is not None and depth is not None and torch.is_grad_enabled():
            truth = depth[pose]
            geometry = 0.5 * (F.mse_loss(reader(a), truth) + F.mse_loss(reader(c), truth))
            depth_curve.append(float(geometry.detach()))
            loss = loss + args.depth * geometry
        return loss

    with torch.no_grad():  # where the stored core leaves the term: log(batch) is a guess
        start = sum(float(batch_loss()) for _ in range(10)) / 10
    print(f"InfoNCE on training pairs before: {start:.3f} (uniform {math.log(b):.3f})")
    if args.joint is not None:  # the family pass's loss on the training poses, the term in it
        cfg = dataclasses.replace(
            p.training.phase1, align=args.align, align_weight=args.joint, align_freeze=False
        )
        joint = family_loss_fn(model, looks[:, :kept].contiguous(), cfg)
    params = family_parameters(model) + ([] if reader is None else list(reader.parameters()))
    opt = torch.optim.Adam(params, lr=args.lr)
    curve, recon_curve = [], []
    model.train()
    for step in range(args.steps):
        if args.joint is None:
            loss = batch_loss()
            value = loss
        else:
            look = torch.randint(0, m_looks, (b,))
            loss, terms = joint(look * kept + torch.randint(0, kept, (b,)))
            value = terms["align"]
            recon_curve.append(float(terms["recon_mse"]))
        opt.zero_grad()
        loss.backward()
        opt.step()
        curve.append(float(value.detach()))
        if (step + 1) % args.every == 0:
            recent = sum(curve[-args.every :]) / args.every
            rec = (
                f", reconstruction MSE {sum(recon_curve[-args.every :]) / args.every:.5f}"
                if recon_curve
                else f", depth MSE {sum(depth_curve[-args.every :]) / args.every:.5f}"
                if depth_curve
                else ""
            )
            print(
                f"step {step + 1}: InfoNCE {recent:.3f} (uniform {math.log(b):.3f}){rec}",
                flush=True,
            )
    after = pairing()
    print("after", json.dumps(after))
    if args.save:  # the source's head from the trained conditioner, as the trainer makes it
        source = torch.as_tensor(family.observations(p.source.name))[:LOOK_FRAMES]
        model.head = model.look_head(to_float(source))
        checkpoint.save(model, args.save)
    every = max(1, args.every)
    print(
        json.dumps(
            {
                "benchmark": "align_probe",
                "protocol": p.name,
                "core": args.core,
                "steps": args.steps,
                "lr": args.lr,
                "align": args.align,
                "joint": args.joint,
                "jitter": args.jitter,
                "input": args.input,
                "depth": args.depth,
                "batch": args.batch,
                "looks": m_looks,
                "core_seed": p.seed,
                "unseen": len(unseen) - 1,
                "poses": n,
                "held": args.held,
                "infonce_before": round(start, 4),
                "infonce_uniform": round(math.log(b), 4),
                "before": before,
                "after": after,
                "curve": [
                    round(sum(curve[i : i + every]) / len(curve[i : i + every]), 3)
                    for i in range(0, len(curve), every)
                ],
                # the joint loss's reconstruction MSE per pixel, on the same steps
                "recon_curve": [
                    round(sum(recon_curve[i : i + every]) / len(recon_curve[i : i + every]), 5)
                    for i in range(0, len(recon_curve), every)
                ],
                # --depth's MSE on the training batches, on the same steps
                "depth_curve": [
                    round(sum(depth_curve[i : i + every]) / len(depth_curve[i : i + every]), 5)
                    for i in range(0, len(depth_curve), every)
                ],
                "seconds": round(time.perf_counter() - started, 1),
                "matmul_gflops": round(rate, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
