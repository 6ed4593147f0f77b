"""Is the one-image decoder what keeps a family core's predictions at the mean image?

A family core's heads reconstruct a look no better than its mean image (docs/results.md
section 12), on the looks it trained on as on new ones. This probe keeps a stored core's
encoding (every latent as the core makes it) and retrains only the decoding side, two ways:

- ``--decoder film``: the family pass on g_S, the template decoder and the FiLM map alone
  (``training.phase1.align_freeze``'s parameters) for ``--epochs`` more passes over the
  family's (look, pose) pairs: is the decoder under-trained?
- ``--decoder palette``: a new decoder that splits the look from the layout. g_S (started from
  the core's) and a class head shared by every look give each pixel a distribution over
  ``--classes`` K classes; a look is a palette, K colours, fitted in closed form (ridge least
  squares pulled towards the frame's mean colour) to the one frame a look gives. Trained over
  the family with the palette of a sample's look fitted on another frame of that look, as a
  new look's palette will be fitted on its one image: does a layout / palette split draw a new
  look from one image?

- ``--decoder none``: the core's decoding side as it is, so that ``--phase2`` alone retrains
  the predictor: for a core whose encoding another probe changed (``--core``, for example
  ``benchmarks/align_probe.py --joint W --save``'s), the predictor it was stored with is
  fitted to a latent it no longer makes.

``--strips N`` draws N test trajectories of every new look after retraining, under
``--out``'s ``strips-M<M>-s<seed>/``. ``--phase2 E`` then retrains the Markov predictor for
E epochs on the source through the new decoder (phase II, eq. 5-7), since the core's
predictor was fitted through the old one.
Every look of family.py's cell (the protocol's targets, ``--unseen`` looks, ``--seen`` of the
family's own) gets its head from its first observation and is scored on its test
trajectories: reconstruction over the look's mean image, TEM's K-step error against
copy-last and the unadapted source Oh model, and its latent alignment / chance and
retrieval of the pose-paired source frame. The options are benchmarks/family.py's (they
rebuild the cell's protocol and are checked against the ``--cores`` folder's), one M and any
seeds:

    python benchmarks/decoder_probe.py protocols/quick-family.yaml --cores DIR --looks 64 \\
        --seeds 0 --seen 6 --align cosine --align-epochs 8 --align-freeze --images 96000 \\
        --decoder palette [--steps 1500] [--classes 32] [--ridge 10] [--phase2 6]

Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import importlib.util
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from tem_continual.device import matmul_gflops
from tem_continual.evaluation.alignment import alignment
from tem_continual.evaluation.metrics import CopyLastFrame
from tem_continual.family import EnvironmentFamily
from tem_continual.models import checkpoint
from tem_continual.models.base import to_float
from tem_continual.models.tem import TEM
from tem_continual.protocol import Protocol, load_protocol
from tem_continual.seeds import seed_for
from tem_continual.training.family import train_family_phase1
from tem_continual.training.phases import train_phase2


def _family_bench() -> Any:
    here = Path(__file__).resolve().parent / "family.py"
    spec = importlib.util.spec_from_file_location("family_bench", here)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


fb = _family_bench()


def fit_palette(classes: torch.Tensor, pixels: torch.Tensor, ridge: float) -> torch.Tensor:
    """The palette (B, K, 3) that best paints pixels (B, 3, P) from class probabilities
    (B, K, P): ridge least squares, each colour pulled towards the frame's mean colour, so a
    class the frame does not show gets that colour rather than any."""
    k = classes.shape[1]
    prior = pixels.mean(dim=2, keepdim=True).transpose(1, 2).expand(-1, k, -1)
    gram = classes @ classes.transpose(1, 2) + ridge * torch.eye(k, device=classes.device)
    return torch.linalg.solve(gram, classes @ pixels.transpose(1, 2) + ridge * prior)


def paint(classes: torch.Tensor, palette: torch.Tensor) -> torch.Tensor:
    """Frames (B, 3, S, S) from class maps (B, K, S, S) and palettes (B, K, 3)."""
    return torch.einsum("bkhw,bkc->bchw", classes, palette)


class ClassHead(nn.Module):
    """g_S's features (C_h, S/2, S/2) -> a distribution over K classes per pixel (K, S, S):
    g_X's shape, with K outputs and a softmax in place of 3 and a sigmoid."""

    def __init__(self, head_channels: int, classes: int) -> None:
        super().__init__()
        c = head_channels
        self.net = nn.Sequential(
            nn.Conv2d(c, 2 * c, 3, padding=1),
            nn.SiLU(),
            nn.ConvTranspose2d(2 * c, classes, 4, stride=2, padding=1),
        )

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.net(h), dim=1)


class PaletteDecoder(nn.Module):
    """g_X of one look: the shared class head, then that look's palette (K, 3)."""

    def __init__(self, classes: ClassHead, palette: torch.Tensor) -> None:
        super().__init__()
        self.classes = classes
        self.register_buffer("palette", palette.reshape(1, *palette.shape[-2:]))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return paint(self.classes(h), self.palette.expand(h.shape[0], -1, -1)).clamp(0.0, 1.0)


class PaletteHead(nn.Module):
    """A look's head: the core's zero-shot encoder for it and a :class:`PaletteDecoder`."""

    def __init__(self, encoder: nn.Module, decoder: PaletteDecoder) -> None:
        super().__init__()
        self.encoder = encoder
        self.decoder = decoder


def train_palette(
    model: TEM, frames: torch.Tensor, args: argparse.Namespace, seed: int
) -> tuple[ClassHead, nn.Module]:
    """g_S (a copy of the core's) and a class head over the family's pose-paired frames
    (M, N, S, S, 3): sample (m, p) is painted with look m's palette fitted on frame (m, q), q
    drawn; the loss is both frames' squared error. The encoding is the core's, kept."""
    cond = model.core.looks
    if cond is None:
        raise SystemExit("--decoder palette needs a family core (model.look_dim > 0)")
    m_looks, n = frames.shape[:2]
    flat = frames.flatten(0, 1)
    torch.manual_seed(seed)
    g_s = copy.deepcopy(model.core.decoder).requires_grad_(True)
    classes = ClassHead(model.arch.model.head_channels, args.classes)
    params = [*g_s.parameters(), *classes.parameters()]
    opt = torch.optim.Adam(params, lr=args.lr)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=args.lr, total_steps=args.steps)
    g = torch.Generator().manual_seed(seed)
    running = float("nan")
    for step in range(args.steps):
        idx = torch.randint(0, m_looks * n, (args.batch,), generator=g)
        look, pose = idx // n, idx % n
        other = torch.randint(0, n, (args.batch,), generator=g)
        x, xq = to_float(flat[look * n + pose]), to_float(flat[look * n + other])
        with torch.no_grad():
            s = cond.look(xq)
            mean, logvar = model.core.encoder(cond.encode(x, s))
            mean_q, logvar_q = model.core.encoder(cond.encode(xq, s))
        z = mean + torch.randn_like(mean) * (0.5 * logvar).exp()
        z_q = mean_q + torch.randn_like(mean_q) * (0.5 * logvar_q).exp()
        a, a_q = classes(g_s(z)), classes(g_s(z_q))
        palette = fit_palette(a_q.flatten(2), xq.flatten(2), args.ridge)
        loss = 0.5 * (F.mse_loss(paint(a, palette), x) + F.mse_loss(paint(a_q, palette), xq))
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        running = loss.item() if step == 0 else 0.98 * running + 0.02 * loss.item()
        if step % args.every == 0 or step == args.steps - 1:
            print(f"palette step {step}: loss {running:.5f}", flush=True)
    return classes.requires_grad_(False), g_s.requires_grad_(False)


@torch.no_grad()
def palette_head(model: TEM, classes: ClassHead, first: torch.Tensor, ridge: float) -> PaletteHead:
    """A look's head from its one frame (1, 3, S, S): the zero-shot encoder, and the palette
    fitted to that frame's class maps."""
    encoder = model.look_head(first).encoder
    a = classes(model.core.decoder(model.core.encoder(encoder(first))[0]))
    palette = fit_palette(a.flatten(2), first.flatten(2), ridge)[0]
    return PaletteHead(encoder, PaletteDecoder(classes, palette))


def score_looks(
    p: Protocol,
    model: TEM,
    oh: Any,
    looks: list,
    pairs: list,
    head_of,
    seed: int,
    strips: tuple[Path, int] | None = None,
    label: str = "TEM",
) -> dict[str, dict[str, Any]]:
    """Each look's row, its latent alignment / chance and retrieval against ``pairs`` (the
    source's frames of each look's test poses, ``model``'s head encoding them); with
    ``strips`` (folder, n), the first n test trajectories of every new look drawn there
    (truth, TEM, the unadapted source Oh model), 10 steps from the last context frame."""
    rows = {}
    for look, paired in zip(looks, pairs, strict=True):
        name, test, seen = look.spec.name, look.test, look.seen
        tem = model.with_head(head_of(look.first))
        if strips is not None and not seen:
            folder, n = strips
            fb.strip_png(p, test, {label: tem, "Oh unadapted": oh}, n, folder / f"{name}.png")
        use = fb.latent_use(tem, test.frames)
        rows[name] = {
            "seen": seen,
            "recon_to_mean_image": use["recon"] / use["mean_image"],
            "tem": fb.scored(p, tem, test).mean_kstep,
            "copy_last": fb.scored(p, CopyLastFrame(), test).mean_kstep,
            "oh_unadapted": fb.scored(p, oh, test).mean_kstep,
            "mean_image": use["mean_image"],
        }
        a = alignment(model, tem, paired.frames, test.frames, seed=seed)
        rows[name]["alignment"] = a["latent"] / max(a["latent_chance"], 1e-12)
        rows[name]["retrieval"] = a["retrieval"]
        r = rows[name]
        print(
            f"{name}: recon / mean image {r['recon_to_mean_image']:.3f}, TEM {r['tem']:.5f}, "
            f"copy-last {r['copy_last']:.5f}, Oh unadapted {r['oh_unadapted']:.5f}, "
            f"alignment {r['alignment']:.2f}, retrieval {r['retrieval']:.2f}",
            flush=True,
        )
    return rows


def summarise(rows: dict[str, dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per group (targets and unseen looks together as ``new``, the family's own as ``seen``):
    mean reconstruction / mean image, mean TEM / copy-last, and the counts below each."""
    out = {}
    for group, seen in (("new", False), ("seen", True)):
        r = [v for v in rows.values() if v["seen"] == seen]
        if not r:
            continue
        out[group] = {
            "looks": len(r),
            "recon_to_mean_image": float(np.mean([v["recon_to_mean_image"] for v in r])),
            "tem_to_copy_last": float(np.mean([v["tem"] / v["copy_last"] for v in r])),
            "tem_to_mean_image": float(np.mean([v["tem"] / v["mean_image"] for v in r])),
            "below_copy_last": sum(v["tem"] < v["copy_last"] for v in r),
            "below_oh_unadapted": sum(v["tem"] < v["oh_unadapted"] for v in r),
            "alignment": float(np.mean([v["alignment"] for v in r])),
            "retrieval": float(np.mean([v["retrieval"] for v in r])),
        }
    return out


def probe_cell(base: Any, looks: int, seed: int, args: argparse.Namespace) -> dict[str, Any]:
    p = fb.family_protocol(base, looks, seed, args)
    family = EnvironmentFamily(p, progress=False)
    cores = Path(args.cores)
    path = Path(args.core) if args.core else cores / "cores" / f"M{looks}-s{seed}.safetensors"
    if not path.exists():
        where = "--core" if args.core else f"--cores {cores}"
        raise SystemExit(f"{where}: no core {path} (run benchmarks/family.py first)")
    model = checkpoint.load(path, TEM).eval().requires_grad_(False)
    oh = fb.source_oh(p, family, cores, seed)
    frames = family.look_frames()
    looks_scored = fb.cell_looks(p, base, family, args.unseen, args.seen or 0)
    pairs = [fb.paired_source(p, family, look) for look in looks_scored]
    cell: dict[str, Any] = {"looks": looks, "seed": seed, "core": str(path)}
    before = score_looks(p, model, oh, looks_scored, pairs, model.look_head, seed)
    cell["before"] = summarise(before)
    started = time.perf_counter()
    if args.decoder == "none":  # the core's own decoding side: only --phase2 retrains

        def head_of(first: torch.Tensor) -> nn.Module:
            return model.look_head(first)
    elif args.decoder == "film":
        cfg = dataclasses.replace(
            p.training.phase1, epochs=args.epochs, align_freeze=True, pose_weight=0.0
        )
        train_family_phase1(
            model.requires_grad_(True), frames, cfg, seed=seed_for("decoder_probe", seed),
            progress=True,
        )  # fmt: skip
        model.eval().requires_grad_(False)

        def head_of(first: torch.Tensor) -> nn.Module:
            return model.look_head(first)
    else:
        classes, g_s = train_palette(model, frames, args, seed_for("decoder_probe", seed))
        model.core.decoder = g_s

        def head_of(first: torch.Tensor) -> nn.Module:
            return palette_head(model, classes, first, args.ridge)

    if args.phase2:
        source_first = to_float(family.observations(p.source.name)[:1])
        model.head = head_of(source_first)
        model.core.predictor.requires_grad_(True)
        cfg2 = dataclasses.replace(p.training.phase2, epochs=args.phase2)
        train_phase2(
            model, family.transitions(p.source.name), cfg2, seed=seed_for("phase2", seed),
            progress=True, context=p.phase2_context,
        )  # fmt: skip
        model.eval().requires_grad_(False)
    cell["train_seconds"] = round(time.perf_counter() - started, 1)
    strips = (Path(args.out) / f"strips-M{looks}-s{seed}", args.strips) if args.strips else None
    label = "TEM" if args.decoder == "none" else f"TEM ({args.decoder} decoder)"
    rows = score_looks(p, model, oh, looks_scored, pairs, head_of, seed, strips, label)
    cell["after"] = summarise(rows)
    cell["rows"] = rows
    return cell


def main() -> None:
    ap = fb.parser()
    ap.description = __doc__.splitlines()[0]
    ap.add_argument(
        "--decoder", choices=("none", "film", "palette"), required=True,
        help="none: keep the core's decoding side (with --phase2: retrain only the predictor)",
    )  # fmt: skip
    ap.add_argument(
        "--core", default=None,
        help="probe this core file (one seed; for example align_probe.py --save's, made from "
        "the --cores folder's core) instead of the folder's; the folder gives the Oh model",
    )  # fmt: skip
    ap.add_argument("--epochs", type=int, default=6, help="film: more decoder-only passes")
    ap.add_argument("--steps", type=int, default=1500, help="palette: training steps")
    ap.add_argument("--classes", type=int, default=32, help="palette: K")
    ap.add_argument("--ridge", type=float, default=10.0, help="palette: the fit's pull")
    ap.add_argument("--lr", type=float, default=1e-3, help="palette: peak Adam rate")
    ap.add_argument("--batch", type=int, default=32, help="palette: batch size")
    ap.add_argument("--every", type=int, default=100, help="palette: print every N steps")
    ap.add_argument("--phase2", type=int, default=0, help="retrain the predictor E epochs")
    args = ap.parse_args()
    if not args.cores:
        ap.error("--cores DIR is required: the family.py output whose cores are probed")
    unused = {"--method": args.method != "zero-shot", "--oh-full": args.oh_full,
              "--localise": args.localise,
              "--transitions": args.transitions is not None}  # fmt: skip
    ignored = [flag for flag, given in unused.items() if given]
    if ignored:
        ap.error(f"{', '.join(ignored)}: family.py's, not used here (heads are zero-shot's)")
    for name in ("epochs", "steps", "classes", "batch", "every"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be at least 1")
    if args.ridge <= 0 or args.phase2 < 0:
        ap.error("--ridge must be positive and --phase2 at least 0")
    if args.core and len(fb._list(args.seeds, int)) != 1:
        ap.error("--core is one core: give one seed in --seeds")
    args.light = fb._list(args.light, int)
    looks = fb._list(args.looks, int)
    if len(looks) != 1:
        ap.error("--looks takes one family size M here")
    base = load_protocol(args.protocol)
    settings = {k: getattr(args, k) for k in fb.CORE_SETTINGS if k != "protocol"}
    settings["protocol"] = base.name
    fb.Rows(Path(args.cores)).check(settings, fb.CORE_SETTINGS, "--cores")
    started, gflops = time.perf_counter(), matmul_gflops(1024, 8)
    cells = [probe_cell(base, looks[0], seed, args) for seed in fb._list(args.seeds, int)]
    for c in cells:
        for when in ("before", "after"):
            for group, f in c[when].items():
                print(
                    f"M{c['looks']}-s{c['seed']} {when} {group}: recon / mean image "
                    f"{f['recon_to_mean_image']:.3f}, TEM / copy-last {f['tem_to_copy_last']:.3f}"
                    f", below copy-last {f['below_copy_last']} and below Oh unadapted "
                    f"{f['below_oh_unadapted']} of {f['looks']}"
                )
    keep = (
        "decoder",
        "core",
        "epochs",
        "steps",
        "classes",
        "ridge",
        "lr",
        "phase2",
        "unseen",
        "seen",
    )
    print(
        json.dumps(
            {
                "benchmark": "decoder_probe",
                "protocol": base.name,
                **{k: getattr(args, k) for k in keep},
                "cells": [{k: v for k, v in c.items() if k != "rows"} for c in cells],
                "rows": {f"M{c['looks']}-s{c['seed']}": c["rows"] for c in cells},
                "matmul_gflops": round(gflops, 1),
                "seconds": round(time.perf_counter() - started, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
