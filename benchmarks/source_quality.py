"""Source quality: how far TEM's core stays sharp, over dynamics x context x training x data.

TEM is trained on the protocol's source only. For each data size (``--transitions``) and seed,
the abstractor (phase I) is trained once, with the same number of images seen whatever the
data size (``--phase1-images``), and every frame of D_T is encoded once; each dynamics cell then
trains a fresh predictor on those cached latents (phase II, ``--updates`` updates whatever the
data size) and is scored on the same test trajectories:

- ``--dynamics markov,recurrent,pose``: the paper's p_ω, the core's GRU state, or the pose
  core (``models/pose.py``: trained with D_T's poses, so ``--training`` and the context do not
  change its training; it is trained once per data size and seed and scored at every context);
- ``--context 1,4,16``: observed frames (with their actions) before the first prediction, in
  training (warm-up) and in the test. Every context predicts the SAME test frames: the test
  trajectories hold ``horizon + max(context) - 1`` steps and a context C starts C - 1 steps
  before o_0, so copy-last (the last context frame) is one reference for all (``--align``,
  default 16, fixes that longest context, so runs with different --context share rows);
- ``--training teacher,own,own-pixel,own-long``: windows of ``--unroll`` steps fed the true
  latents (teacher forcing) or the model's own predictions (open loop, Chiappa et al. 2017);
  ``own-pixel`` feeds them back through pixels (decode, quantise, encode), ``own-long`` grows the
  unroll from ``--unroll`` to ``--unroll-max`` over the first half of the updates; Gaussian noise
  ``--noise`` on the context latents in every case (GameNGen);
- ``--transitions 5000,20000`` and ``--seeds 0,1,2`` (the seed decides initialisation and
  shuffling; the data are the protocol's).

Scores: per step k, MSE per pixel in [0, 1], PSNR and SSIM of TEM's pixel unroll (the paper's),
with the ratios to the copy-last and mean-training-image predictors, and the VAE's
reconstruction of the true frames (the ceiling any unroll through this abstractor has).
``--oh 1,4`` also trains the Oh et al. baseline with that many stacked frames on the first data
size (seed 0) and scores it on the same frames.

    flock /tmp/tem-cpu.lock python benchmarks/source_quality.py protocols/quick-markov.yaml \\
        --horizon 50 --dynamics markov,recurrent --context 1,4,16 --training teacher,own \\
        --transitions 5000,20000 --seeds 0,1,2 --out /root/tem-runs/core/source-quality

``--fit-cuts N`` trains phase II on those N cuts only (can the predictor fit them at all?),
``--width W`` sets the predictor's hidden and factor widths (a probe of capacity).

``--score-train`` asks whether a cell that is no better than the mean image on the test
trajectories fits the ones it was trained on: every kept cell (its saved predictor on its
abstractor) is also scored on ``--test`` trajectories cut from the first exploring episodes of
its own D_T (the same length and alignment), beside the VAE ceiling and the mean image there.
Low error there and not on the test says generalisation (data); error as high there says fit
(capacity, updates). Kept under ``train`` in ``rows.json``; nothing is retrained.

Every finished cell is kept in ``rows.json`` under ``--out`` (with its predictor and each
abstractor as safetensors), so a rerun resumes. Writes ``curves.png`` (MSE and PSNR per step,
mean and a band of ± one std over seeds) and ``strip.png`` (k = 1..30 of the best cell) and
ends with one JSON line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from tem_continual.atomic import write_atomic
from tem_continual.data import episode_bounds
from tem_continual.data.datasets import Transitions
from tem_continual.device import resolve_device
from tem_continual.evaluation.metrics import (
    CopyLastFrame,
    MeanImage,
    frame_scores,
    k_step_errors,
    unroll_predictions,
)
from tem_continual.evaluation.plots import trajectory_strip_png
from tem_continual.family import EnvironmentFamily
from tem_continual.models import TEM
from tem_continual.models.base import to_float, to_uint8
from tem_continual.protocol import Protocol, load_protocol
from tem_continual.seeds import seed_torch
from tem_continual.trainers import OhTrainer
from tem_continual.training.baseline import train_oh
from tem_continual.training.phases import encode_frames, phase2_windows, train_phase1, train_phase2

N_ACTIONS = 3
KS = (1, 10, 30, 50)
TRAININGS = ("teacher", "own", "own-pixel", "own-long")


def _list(text: str, cast=str) -> list:
    return [cast(v) for v in text.split(",") if v]


def derived_protocol(p: Protocol, args: argparse.Namespace) -> Protocol:
    """The protocol with the benchmark's source horizon, test trajectories and largest context."""
    data = dataclasses.replace(p.data, horizon=args.horizon, test_trajectories=args.test)
    evaluation = dataclasses.replace(p.evaluation, context=args.align)
    return p.with_changes(data=data, evaluation=evaluation, device=args.device)


def phase2_config(p: Protocol, training: str, args: argparse.Namespace):
    base = dataclasses.replace(
        p.training.phase2,
        epochs=1,
        unroll=args.unroll,
        unroll_max=None,
        feed="own",
        noise=args.noise,
        pixel_feedback=False,
        batch_size=args.batch,
        beta=args.beta,
    )
    if training == "teacher":
        return dataclasses.replace(base, feed="teacher")
    if training == "own-pixel":
        return dataclasses.replace(base, pixel_feedback=True)
    if training == "own-long":
        return dataclasses.replace(base, unroll_max=args.unroll_max)
    return base


class Rows:
    """rows.json under --out: every finished cell, so a rerun resumes."""

    def __init__(self, out: Path) -> None:
        self.path = out / "rows.json"
        self.rows: dict[str, Any] = json.loads(self.path.read_text()) if self.path.exists() else {}

    def __contains__(self, key: str) -> bool:
        return key in self.rows

    def add(self, key: str, row: dict[str, Any]) -> None:
        self.rows[key] = row
        write_atomic(self.path, (json.dumps(self.rows, indent=1) + "\n").encode())


def aligned(frames: np.ndarray, actions: np.ndarray, context: int, longest: int):
    """The test trajectories cut so that context ``context`` predicts the same frames as
    ``longest``: start ``longest - context`` steps later."""
    start = longest - context
    return frames[:, start:], actions[:, start:]


def abstractor(
    p: Protocol, family: EnvironmentFamily, n: int, seed: int, out: Path, images: int, device
) -> tuple[TEM, float]:
    """Phase I for (data size, seed), trained once and kept as safetensors."""
    path = out / "abstractors" / f"T{n}-s{seed}.safetensors"
    seed_torch(seed)
    model = TEM.build(p.model, N_ACTIONS, p.data.frame_size)
    seconds = 0.0
    if path.exists():
        model.load_state_dict(load_file(str(path)))
    else:
        obs = family.transitions(p.source.name, n).obs
        epochs = max(1, round(images / n))
        cfg = dataclasses.replace(p.training.phase1, epochs=epochs)
        start = time.perf_counter()
        model.to(device)
        train_phase1(model, obs, cfg, seed=seed, progress=False)
        seconds = time.perf_counter() - start
        model.cpu()
        path.parent.mkdir(parents=True, exist_ok=True)
        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(path))
    return model.to(device).eval(), seconds


def curve_row(scores: dict[str, Any]) -> dict[str, Any]:
    return {"mse": scores["mse"], "psnr": scores["psnr"], "ssim": scores["ssim"]}


def ratios(mine: list[float], ref: list[float]) -> list[float]:
    return [m / max(r, 1e-12) for m, r in zip(mine, ref, strict=True)]


@torch.no_grad()
def reconstruction(model: TEM, frames: np.ndarray) -> dict[str, Any]:
    """The VAE's reconstruction G_X(F_X(o)) of each true frame o_1..o_K: the ceiling."""
    f = torch.as_tensor(frames[:, 1:])
    n, k = f.shape[:2]
    x = to_float(f.reshape(-1, *f.shape[2:]).to(next(model.parameters()).device))
    recon = torch.cat([model.decode(model.encode(x[i : i + 256])) for i in range(0, len(x), 256)])
    pred = to_uint8(recon).cpu().numpy().reshape(f.shape)
    scores = frame_scores(pred, f.numpy())
    return {name: [float(v) for v in s.view(n, k).mean(dim=0)] for name, s in scores.items()}


def train_trajectories(data: Any, count: int, length: int) -> tuple[np.ndarray, np.ndarray]:
    """``count`` trajectories of ``length`` steps from the start of D_T's first exploring
    episodes that long: frames (count, length + 1, S, S, 3) and actions (count, length)."""
    frames, actions = [], []
    for start, end in episode_bounds(data):
        if end - start < length:
            continue
        stop = start + length
        frames.append(torch.cat([data.obs[start:stop], data.next_obs[stop - 1 : stop]]).numpy())
        actions.append(data.actions[start:stop].numpy())
        if len(frames) == count:
            return np.stack(frames), np.stack(actions)
    raise SystemExit(f"--score-train: D_T has fewer than {count} episodes of {length} steps")


def train_cuts(data: Any, count: int, length: int) -> Transitions:
    """The transitions of :func:`train_trajectories`'s cuts, as a D_T of their own."""
    spans = [(s, s + length) for s, e in episode_bounds(data) if e - s >= length][:count]
    if len(spans) < count:
        raise SystemExit(f"--fit-cuts: D_T has fewer than {count} episodes of {length} steps")
    idx = torch.cat([torch.arange(s, e) for s, e in spans])
    return Transitions(
        data.obs[idx], data.actions[idx], data.next_obs[idx], data.poses[idx], dict(data.meta)
    )


def cell_config(p: Protocol, dynamics: str, width: int) -> Any:
    """The protocol's model with ``dynamics`` and, if ``width``, that predictor width."""
    widths = {"predictor_hidden": width, "predictor_factors": width} if width else {}
    return dataclasses.replace(p.model, dynamics=dynamics, **widths)


def pose_map_for(cfg: Any, transitions: int) -> Any:
    """A pose cell keeps every frame of its D_T as its map."""
    return dataclasses.replace(cfg, pose_map=transitions) if cfg.dynamics == "pose" else cfg


def kept_config(p: Protocol, row: dict[str, Any], width: int, saved: dict[str, Any]) -> Any:
    """The model of a kept cell (a pose cell's map as large as the one it saved)."""
    cfg = cell_config(p, row["dynamics"], width)
    return pose_map_for(cfg, saved["map_z"].shape[0]) if "map_z" in saved else cfg


def score_train(args: argparse.Namespace, p: Protocol, out: Path, rows: Rows) -> None:
    """Score every kept cell on trajectories of its own training data (``--score-train``)."""
    device = resolve_device(args.device)
    family = EnvironmentFamily(p, cache_dir=Path(args.cache) if args.cache else None)
    refs = rows.rows["references"]
    longest = refs["align"]
    length = refs["horizon"] + longest - 1
    kept: dict[str, Any] = dict(rows.rows.get("train", {}))
    cells = sorted(
        (k, r) for k, r in rows.rows.items() if isinstance(r, dict) and r.get("kind") == "tem"
    )
    by_data: dict[tuple[int, int], list[tuple[str, Any]]] = {}
    for key, row in cells:
        if key not in kept and (out / "cells" / f"{key}.safetensors").exists():
            by_data.setdefault((row["transitions"], row["seed"]), []).append((key, row))
    for (n, seed), todo in sorted(by_data.items()):
        if not (out / "abstractors" / f"T{n}-s{seed}.safetensors").exists():
            raise SystemExit(
                f"--score-train: {out}/abstractors/T{n}-s{seed}.safetensors is missing, so the "
                "cells kept for it cannot be scored on the abstractor they were trained with"
            )
        data = family.transitions(p.source.name, n)
        frames, actions = train_trajectories(data, refs["trajectories"], length)
        base_f, base_a = aligned(frames, actions, 1, longest)
        if "references" not in kept:
            kept["references"] = {
                "copy_last": curve_row(k_step_errors(CopyLastFrame(), base_f, base_a)),
                "mean_image": curve_row(k_step_errors(MeanImage(data.obs), base_f, base_a)),
            }
        model, _ = abstractor(p, family, n, seed, out, args.phase1_images, device)
        kept[f"T{n}-s{seed}-ceiling"] = reconstruction(model, base_f)
        for key, row in todo:
            saved = load_file(str(out / "cells" / f"{key}.safetensors"))
            cell = TEM.build(kept_config(p, row, args.width, saved), N_ACTIONS,
                             p.data.frame_size)  # fmt: skip
            cell.head, cell.core.encoder, cell.core.decoder = (
                model.head, model.core.encoder, model.core.decoder,
            )  # fmt: skip
            cell.core.predictor.load_state_dict(saved)
            cell.to(device).eval()
            f_c, a_c = aligned(frames, actions, row["context"], longest)
            scores = k_step_errors(cell, f_c, a_c, "pixel", context=row["context"])
            kept[key] = {**curve_row(scores), "mean_mse": scores["mean_mse"]}
            mean_image = float(np.mean(kept["references"]["mean_image"]["mse"]))
            print(
                f"{key}: train-trajectory mean MSE {scores['mean_mse']:.5f} "
                f"({scores['mean_mse'] / mean_image:.3f} of the mean image there; test "
                f"{row['mean_mse']:.5f})",
                flush=True,
            )
            rows.add("train", kept)
    rows.add("train", kept)


def train_table(rows: dict[str, Any]) -> str:
    """Test against training trajectories per configuration: mean K-step MSE / mean image."""
    train = rows.get("train", {})
    refs_train = train.get("references")
    if not refs_train:
        return ""
    test_mean = float(np.mean(rows["references"]["mean_image"]["mse"]))
    train_mean = float(np.mean(refs_train["mean_image"]["mse"]))
    groups: dict[str, list[tuple[float, float]]] = {}
    for key, row in rows.items():
        if isinstance(row, dict) and row.get("kind") == "tem" and key in train:
            groups.setdefault(config_of(row), []).append(
                (row["mean_mse"] / test_mean, train[key]["mean_mse"] / train_mean)
            )
    ceilings = [np.mean(v["mse"]) / train_mean for k, v in train.items() if k.endswith("ceiling")]
    lines = [
        "| configuration | seeds | test: mean / mean image | training trajectories: the same |",
        "|---|---|---|---|",
        f"| VAE reconstruction (ceiling) | {len(ceilings)} | - | {_pm(ceilings)} |",
    ]
    for name, pairs in sorted(groups.items(), key=lambda kv: np.mean([b for _, b in kv[1]])):
        test, fit = zip(*pairs, strict=True)
        lines.append(f"| {name} | {len(pairs)} | {_pm(test)} | {_pm(fit)} |")
    return "\n".join(lines)


def _pm(values: Any) -> str:
    v = np.asarray(values, dtype=float)
    return f"{v.mean():.2f} ± {v.std(ddof=1):.2f}" if len(v) > 1 else f"{v.mean():.2f}"


def run_cells(args: argparse.Namespace, p: Protocol, out: Path, rows: Rows) -> None:
    device = resolve_device(args.device)
    family = EnvironmentFamily(p, cache_dir=Path(args.cache) if args.cache else None)
    test = family.test(p.source.name)
    frames, actions = np.asarray(test.frames), np.asarray(test.actions)
    longest = args.align
    base_f, base_a = aligned(frames, actions, 1, longest)
    refs_key = "references"
    if refs_key not in rows:
        d_o = family.transitions(p.source.name, args.transitions[0]).obs
        rows.add(
            refs_key,
            {
                "copy_last": curve_row(k_step_errors(CopyLastFrame(), base_f, base_a)),
                "mean_image": curve_row(k_step_errors(MeanImage(d_o), base_f, base_a)),
                "trajectories": int(frames.shape[0]),
                "horizon": int(base_a.shape[1]),
                "align": longest,
            },
        )
    settings = {k: getattr(args, k) for k in SETTINGS}
    kept = rows.rows.get("settings")
    if kept is None:  # rows kept before settings were recorded are taken as made with these
        rows.add("settings", settings)
    # a setting added later is taken at its default in rows kept before it existed
    differ = [k for k in SETTINGS if kept is not None and kept.get(k, LATER.get(k)) != settings[k]]
    if differ:
        diff = ", ".join(f"--{k.replace('_', '-')} {kept.get(k, LATER.get(k))}" for k in differ)
        raise SystemExit(
            f"{rows.path}: kept rows were made with {diff}; use those or another --out"
        )
    refs = rows.rows[refs_key]
    if refs.get("align") != longest or refs["trajectories"] != frames.shape[0]:
        raise SystemExit(
            f"{rows.path}: kept rows were scored with --align {refs.get('align')} on "
            f"{refs['trajectories']} trajectories; use the same, or another --out"
        )
    for n in args.transitions:
        for seed in args.seeds:
            todo = [
                (dyn, c, tr)
                for dyn in args.dynamics
                for c in args.context
                for tr in args.training
                if f"T{n}-s{seed}-{dyn}-c{c}-{tr}" not in rows
            ]
            if not todo and f"T{n}-s{seed}-ceiling" in rows:
                continue
            model, p1_seconds = abstractor(p, family, n, seed, out, args.phase1_images, device)
            if f"T{n}-s{seed}-ceiling" not in rows:
                rows.add(
                    f"T{n}-s{seed}-ceiling",
                    {"kind": "ceiling", "transitions": n, "seed": seed,
                     "phase1_s": round(p1_seconds, 1), **reconstruction(model, base_f)},
                )  # fmt: skip
            if not todo:
                continue
            data = family.transitions(p.source.name, n)
            if args.fit_cuts:  # phase II on the cuts --score-train scores: can it fit them?
                data = train_cuts(data, args.fit_cuts, refs["horizon"] + longest - 1)
            pool = phase2_windows(data, phase2_config(p, "own", args)).pool
            latents = encode_frames(model, pool)
            pose_trained: dict[str, Any] = {}  # a pose core trains the same for every context
            for dyn, c, tr in todo:
                key = f"T{n}-s{seed}-{dyn}-c{c}-{tr}"
                cfg = pose_map_for(cell_config(p, dyn, args.width), len(data))
                seed_torch(seed)
                cell = TEM.build(cfg, N_ACTIONS, p.data.frame_size)
                cell.head, cell.core.encoder, cell.core.decoder = (
                    model.head,
                    model.core.encoder,
                    model.core.decoder,
                )
                cell.to(device)
                p2 = phase2_config(p, tr, args)
                start = time.perf_counter()
                if dyn == "pose" and pose_trained:
                    cell.core.predictor.load_state_dict(pose_trained["state"])
                    h, train_s = pose_trained["history"], pose_trained["train_s"]
                else:
                    h = train_phase2(
                        cell, data, p2, seed=seed + 1, progress=False, context=c,
                        latents=latents, samples_per_epoch=args.updates * p2.batch_size,
                    )  # fmt: skip
                    train_s = time.perf_counter() - start
                    if dyn == "pose":
                        pose_trained.update(
                            state=cell.core.predictor.state_dict(), history=h, train_s=train_s
                        )
                cell.eval()
                f_c, a_c = aligned(frames, actions, c, longest)
                start = time.perf_counter()
                scores = k_step_errors(cell, f_c, a_c, "pixel", context=c)
                eval_s = time.perf_counter() - start
                row = {
                    "kind": "tem", "transitions": n, "seed": seed, "dynamics": dyn,
                    "context": c, "training": tr, **curve_row(scores),
                    "mean_mse": scores["mean_mse"],
                    "to_copy_last": ratios(scores["mse"], refs["copy_last"]["mse"]),
                    "to_mean_image": ratios(scores["mse"], refs["mean_image"]["mse"]),
                    "train_s": round(train_s, 1), "eval_s": round(eval_s, 1),
                    "updates": len(h.steps), "last_loss": h.epochs[-1] if h.epochs else {},
                    "phase2": dataclasses.asdict(p2),
                }  # fmt: skip
                cells = out / "cells"
                cells.mkdir(parents=True, exist_ok=True)
                save_file(
                    {k: v.detach().cpu().contiguous()
                     for k, v in cell.core.predictor.state_dict().items()},
                    str(cells / f"{key}.safetensors"),
                )  # fmt: skip
                rows.add(key, row)
                k10 = min(10, len(row["mse"])) - 1
                print(
                    f"{key}: mean MSE {row['mean_mse']:.5f}, k={k10 + 1} {row['mse'][k10]:.5f} "
                    f"({row['psnr'][k10]:.2f} dB), /mean image {np.mean(row['to_mean_image']):.3f},"
                    f" train {train_s:.0f} s",
                    flush=True,
                )
    for history in args.oh:
        key = f"oh-h{history}-T{args.transitions[0]}-s0"
        if key in rows:
            continue
        c = min(history, longest)
        q = p.with_changes(baseline=dataclasses.replace(p.baseline, history=history))
        start = time.perf_counter()
        oh = OhTrainer(q, progress=False).new(0).to(device)
        train_oh(oh, family.transitions(p.source.name, args.transitions[0]), q.baseline, seed=0,
                 progress=False)  # fmt: skip
        train_s = time.perf_counter() - start
        f_c, a_c = aligned(frames, actions, c, longest)
        scores = k_step_errors(oh.eval(), f_c, a_c, context=c)
        rows.add(
            key,
            {"kind": "oh", "history": history, "context": c, "transitions": args.transitions[0],
             "seed": 0, **curve_row(scores), "mean_mse": scores["mean_mse"],
             "to_copy_last": ratios(scores["mse"], refs["copy_last"]["mse"]),
             "to_mean_image": ratios(scores["mse"], refs["mean_image"]["mse"]),
             "train_s": round(train_s, 1)},
        )  # fmt: skip
        print(f"{key}: mean MSE {scores['mean_mse']:.5f}", flush=True)


#: the settings every kept row of an --out shares (rows are keyed by data, seed and cell only)
SETTINGS = (
    "horizon", "test", "unroll", "unroll_max", "noise", "updates", "batch", "phase1_images",
    "beta", "width", "fit_cuts",
)  # fmt: skip
#: settings added after rows were first kept, with the value those rows were made with
LATER = {"width": 0, "fit_cuts": 0}


def config_of(row: dict[str, Any]) -> str:
    return f"{row['dynamics']} C={row['context']} {row['training']} T={row['transitions']}"


def summarise(rows: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Per configuration over its seeds: mean and std of MSE, PSNR and SSIM per step."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for row in rows.values():
        if isinstance(row, dict) and row.get("kind") == "tem":
            groups.setdefault(config_of(row), []).append(row)
    out = {}
    for name, group in groups.items():
        entry: dict[str, Any] = {"seeds": sorted(r["seed"] for r in group), "row": group[0]}
        many = len(group) > 1  # the sample std over seeds, as every other figure gives it
        for metric in ("mse", "psnr", "ssim", "to_copy_last", "to_mean_image"):
            values = np.array([r[metric] for r in group])
            entry[metric] = values.mean(axis=0).tolist()
            spread = values.std(axis=0, ddof=1) if many else np.zeros(values.shape[1:])
            entry[f"{metric}_std"] = spread.tolist()
        means = np.array([r["mean_mse"] for r in group])
        entry["mean_mse"] = float(means.mean())
        entry["mean_mse_std"] = float(means.std(ddof=1)) if many else 0.0
        out[name] = entry
    return out


def over_references(mean_mse: float, refs: dict[str, Any]) -> tuple[float, float]:
    """A mean K-step MSE over the mean image's and over copy-last's (ratios of the means, as
    the reference rows give them)."""
    return (
        mean_mse / float(np.mean(refs["mean_image"]["mse"])),
        mean_mse / float(np.mean(refs["copy_last"]["mse"])),
    )


def table(summary: dict[str, dict[str, Any]], refs: dict[str, Any], rows: dict[str, Any]) -> str:
    ks = [k for k in KS if k <= refs["horizon"]]
    head = "| configuration | seeds | " + " | ".join(f"k = {k}: MSE (PSNR, SSIM)" for k in ks)
    lines = [head + " | mean MSE | mean / mean image | mean / copy-last |",
             "|---" * (len(ks) + 5) + "|"]  # fmt: skip

    def cells(e: dict[str, Any], std: bool) -> str:
        parts = []
        for k in ks:
            i = k - 1
            if std:
                parts.append(
                    f"{e['mse'][i]:.4f} ± {e['mse_std'][i]:.4f} ({e['psnr'][i]:.1f} ± "
                    f"{e['psnr_std'][i]:.1f} dB, {e['ssim'][i]:.3f})"
                )
            else:
                parts.append(f"{e['mse'][i]:.4f} ({e['psnr'][i]:.1f} dB, {e['ssim'][i]:.3f})")
        return " | ".join(parts)

    for name in ("mean_image", "copy_last"):
        r = refs[name]
        mean = float(np.mean(r["mse"]))
        lines.append(
            f"| {name.replace('_', ' ')} | - | {cells(r, False)} | {mean:.4f} | "
            f"{mean / np.mean(refs['mean_image']['mse']):.2f} | "
            f"{mean / np.mean(refs['copy_last']['mse']):.2f} |"
        )
    ceilings = [r for r in rows.values() if isinstance(r, dict) and r.get("kind") == "ceiling"]
    for c in ceilings:
        mean = float(np.mean(c["mse"]))
        lines.append(
            f"| VAE reconstruction (ceiling) T={c['transitions']} s={c['seed']} | - | "
            f"{cells(c, False)} | {mean:.4f} | {mean / np.mean(refs['mean_image']['mse']):.2f} "
            f"| {mean / np.mean(refs['copy_last']['mse']):.2f} |"
        )
    for r in (r for r in rows.values() if isinstance(r, dict) and r.get("kind") == "oh"):
        to_mean, to_copy = over_references(r["mean_mse"], refs)
        lines.append(
            f"| Oh et al., history {r['history']} (C = {r['context']}) | 1 | {cells(r, False)} | "
            f"{r['mean_mse']:.4f} | {to_mean:.2f} | {to_copy:.2f} |"
        )
    for name, e in sorted(summary.items(), key=lambda kv: kv[1]["mean_mse"]):
        many = len(e["seeds"]) > 1
        spread = f" ± {e['mean_mse_std']:.4f}" if many else ""
        to_mean, to_copy = over_references(e["mean_mse"], refs)
        lines.append(
            f"| {name} | {len(e['seeds'])} | {cells(e, many)} | {e['mean_mse']:.4f}{spread} | "
            f"{to_mean:.2f} | {to_copy:.2f} |"
        )
    return "\n".join(lines)


def plot(summary: dict[str, Any], refs: dict[str, Any], path: Path, top: int = 6) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    best = sorted(summary.items(), key=lambda kv: kv[1]["mean_mse"])[:top]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), dpi=110)
    for ax, metric in zip(axes, ("mse", "psnr"), strict=True):
        for name, e in best:
            m, s = np.array(e[metric]), np.array(e[f"{metric}_std"])
            k = np.arange(1, len(m) + 1)
            ax.plot(k, m, label=f"{name} ({len(e['seeds'])} seeds)", linewidth=1.8)
            ax.fill_between(k, m - s, m + s, alpha=0.2)
        for name, style in (("copy_last", "--"), ("mean_image", ":")):
            v = refs[name][metric]
            ax.plot(np.arange(1, len(v) + 1), v, style, color="k", label=name.replace("_", " "))
        ax.set_xlabel("prediction step k")
        ax.set_ylabel("MSE per pixel" if metric == "mse" else "PSNR (dB)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("TEM on the source: pixel unroll, mean ± std over seeds (best configurations)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def strip(args, p: Protocol, out: Path, best: dict[str, Any]) -> None:
    """k = 1..30 of the best configuration's seed-0 (or first) model on 3 test trajectories."""
    row = best["row"]
    n, seed, c = row["transitions"], row["seed"], row["context"]
    device = resolve_device(args.device)
    family = EnvironmentFamily(p, cache_dir=Path(args.cache) if args.cache else None)
    base, _ = abstractor(p, family, n, seed, out, args.phase1_images, device)
    key = f"T{n}-s{seed}-{row['dynamics']}-c{c}-{row['training']}"
    saved = load_file(str(out / "cells" / f"{key}.safetensors"))
    cell = TEM.build(kept_config(p, row, args.width, saved), N_ACTIONS,
                     p.data.frame_size)  # fmt: skip
    cell.head, cell.core.encoder, cell.core.decoder = (
        base.head, base.core.encoder, base.core.decoder,
    )  # fmt: skip
    cell.core.predictor.load_state_dict(saved)
    cell.to(device).eval()
    test = family.test(p.source.name)
    f_c, a_c = aligned(np.asarray(test.frames), np.asarray(test.actions), c, args.align)
    pred = unroll_predictions(cell, f_c[:3], a_c[:3], unroll="pixel", context=c)
    trajectory_strip_png(f_c[:3, c - 1 :], {config_of(row): pred}, out / "strip.png", steps=30,
                         trajectories=3)  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("protocol")
    ap.add_argument("--dynamics", type=lambda s: _list(s), default=["markov", "recurrent"])
    ap.add_argument("--context", type=lambda s: _list(s, int), default=[1, 4, 16])
    ap.add_argument("--training", type=lambda s: _list(s), default=["teacher", "own"])
    ap.add_argument("--transitions", type=lambda s: _list(s, int), default=[5000, 20000])
    ap.add_argument("--seeds", type=lambda s: _list(s, int), default=[0, 1, 2])
    ap.add_argument("--oh", type=lambda s: _list(s, int), default=[], help="Oh histories")
    ap.add_argument("--horizon", type=int, default=50, help="K on the source")
    ap.add_argument(
        "--align",
        type=int,
        default=16,
        help="the longest context any run on this --out scores: every context predicts the "
        "frames after this many (kept rows need the same)",
    )
    ap.add_argument("--test", type=int, default=20, help="test trajectories")
    ap.add_argument("--unroll", type=int, default=10, help="phase II window length")
    ap.add_argument("--unroll-max", type=int, default=30, help="own-long: longest unroll")
    ap.add_argument("--noise", type=float, default=0.05, help="std on the context latents")
    ap.add_argument("--updates", type=int, default=600, help="phase II updates per cell")
    ap.add_argument("--batch", type=int, default=64, help="phase II batch size")
    ap.add_argument(
        "--width", type=int, default=0,
        help="predictor hidden and factor width (0: the protocol's)",
    )  # fmt: skip
    ap.add_argument(
        "--fit-cuts", type=int, default=0,
        help="train phase II on only the first N episode cuts --score-train scores (0: all D_T)",
    )  # fmt: skip
    ap.add_argument("--phase1-images", type=int, default=30000, help="phase I images seen")
    ap.add_argument(
        "--beta", type=float, default=0.0, help="weight of L_raw (0: latent loss only, fast)"
    )
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: best when shared)")
    ap.add_argument("--device", default="cpu", choices=["auto", "cpu", "cuda"])
    ap.add_argument("--cache", default=None, help="dataset cache folder")
    ap.add_argument("--out", default="/root/tem-runs/core/source-quality")
    ap.add_argument("--plot-only", action="store_true", help="tables and figures from rows.json")
    ap.add_argument(
        "--score-train", action="store_true",
        help="also score every kept cell on trajectories of its own training data (cells of "
        "the grid given that are not kept yet are trained first)",
    )  # fmt: skip
    args = ap.parse_args()
    for t in args.training:
        if t not in TRAININGS:
            ap.error(f"--training: expected some of {list(TRAININGS)}, got {t!r}")
    if math.prod([len(args.dynamics), len(args.context), len(args.seeds)]) == 0:
        ap.error("--dynamics, --context and --seeds need at least one value each")
    if max(args.context) > args.align:
        ap.error(f"--context {max(args.context)} is longer than --align {args.align}")
    if args.width < 0 or args.fit_cuts < 0:
        ap.error("--width and --fit-cuts take 0 (the default) or a positive number")
    if args.fit_cuts and args.fit_cuts != args.test:
        ap.error(f"--fit-cuts {args.fit_cuts}: --score-train scores --test ({args.test}) cuts, "
                 "so train on as many (--fit-cuts equal to --test)")  # fmt: skip
    if args.score_train and args.plot_only:
        ap.error("--score-train scores kept cells; --plot-only only draws: choose one")
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    p = derived_protocol(load_protocol(args.protocol), args)
    rows = Rows(out)
    start = time.perf_counter()
    if not args.plot_only:
        run_cells(args, p, out, rows)
    if args.score_train and not args.plot_only:
        score_train(args, p, out, rows)
    summary = summarise(rows.rows)
    refs = rows.rows["references"]
    print(table(summary, refs, rows.rows))
    if rows.rows.get("train"):
        print(train_table(rows.rows))
    plot(summary, refs, out / "curves.png")
    # the best among the configurations measured on the most seeds (a lucky single seed does
    # not win against a 3-seed mean)
    most = max(len(e["seeds"]) for e in summary.values())
    measured = {k: v for k, v in summary.items() if len(v["seeds"]) == most}
    best_name, best = min(measured.items(), key=lambda kv: kv[1]["mean_mse"])
    strip(args, p, out, best)
    one_frame = {k: v for k, v in measured.items() if " C=1 " in f" {k} "}
    best_c1 = min(one_frame.items(), key=lambda kv: kv[1]["mean_mse"]) if one_frame else None
    ks = [k for k in KS if k <= refs["horizon"]]
    figures = {
        "best": best_name,
        "best_seeds": len(best["seeds"]),
        "best_mse": {k: round(best["mse"][k - 1], 5) for k in ks},
        "best_psnr": {k: round(best["psnr"][k - 1], 2) for k in ks},
        "best_mean_over_mean_image": round(over_references(best["mean_mse"], refs)[0], 3),
        "best_max_step_over_copy_last": round(float(np.max(best["to_copy_last"])), 3),
        "best_max_step_over_mean_image": round(float(np.max(best["to_mean_image"])), 3),
        "best_c1": best_c1[0] if best_c1 else None,
        "best_c1_psnr_k10": (
            round(best_c1[1]["psnr"][9], 2) if best_c1 and len(best_c1[1]["psnr"]) >= 10 else None
        ),
        "cells": sum(1 for r in rows.rows.values() if isinstance(r, dict) and r.get("kind")),
        "seconds": round(time.perf_counter() - start, 1),
    }
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
