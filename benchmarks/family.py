"""The scaling figure of issue 12: transfer to looks nobody trained on, against the family size M.

For each M (``--looks 1,4,16,64``) and seed (``--seeds 0,1,2``), the protocol's core is trained
over a family of M looks (look 0 the source's, the rest drawn with the seed; each drawn look
gets ``--per-look`` of the source's transitions replayed in it, pose-paired), the family pass
of phase I running a whole number of passes over the M x ``--per-look`` pairs, at least one,
nearest ``--images`` (``max(1, round(images / (M * per_look)))``): while M x per-look stays below
``--images`` a bigger family is not more optimisation; past it, one pass is more (with 500 per
look, M = 64 makes one pass of 32,000). The source pass before it is the protocol's. Then every
evaluation look, the protocol's targets and ``--unseen`` looks drawn from a stream no family
uses (the same looks for every M and seed), gets its head with no gradient step from its first
observation (``adapt.method: zero-shot`` on a look-conditioned core; the source head on a plain
one) and is scored on its test trajectories:

- TEM's K-step error (mean, last step, one step), against copy-last, the source Oh model never
  shown the look, and (``--oh-full``) an Oh model trained from scratch on the look's own D_T;
- latent alignment (0 = perfect, 1 = chance) and pose retrieval over pose-paired test frames;
- the price on the source: the family core's source error against M = 1's.

``--method`` makes each head with an adapt.method started from the zero-shot head instead;
``--look-steps`` and ``--adapt-lr`` set its adapt.look_steps and adapt.lr, and ``--cores DIR``
reuses another run's cores and Oh models, trained with the same settings.
``--budget T`` splits a fixed T frames between the M looks instead (T // M per look): the split
of one transition budget between looks. ``--align``, ``--align-weight``, ``--translate-weight``,
``--pose-weight``, ``--partner`` and ``--start`` change the family pass (training.phase1's keys
of those names; ``--partner`` is family_partner), ``--look-film`` and ``--head-input`` the core
(model.look_film, model.head_input).
Finished cells are kept in ``rows.json`` under ``--out`` (models as safetensors checkpoints), so
a rerun resumes. Writes ``scaling.png`` (mean ± std over seeds), ``curves.png`` and
``curves.json`` (error per step on the new looks, beside each look's mean test frame) and ends
with one JSON line.
``--seen N`` also scores N of the family's own drawn looks (group ``seen``): whether the core
aligns the looks it trained on, which tells a failure to learn invariance from a failure to
carry it to new looks.
``--transitions N``, ``--target-horizon K`` and ``--test-trajectories N`` score the new looks
at another scale (data.transitions: each new look's D_T, which oh_full trains on; K; the test
count) on the same cores: none of them is what a core trains on, so ``--cores`` still serves.
``--oh-full-from DIR`` takes each new look's oh_full figures from another run's rows.json
(an ``--oh-full`` run with the same looks, seeds, scale and source Oh model) instead of training
them again: a look's figures are taken only where that run scored the same copy-last and
unadapted-Oh errors on it (the same test trajectories, the same source Oh model), and each taken
row names the run (``oh_full_from``).
``--localise`` adds, per look and for the source, how far the pose of a test frame's nearest
D_T frame (by latent; by pixels for reference) is from its own: whether the latent locates a
new pose within one look at all.

    flock /tmp/tem-cpu.lock python benchmarks/family.py protocols/quick-family.yaml \\
        --looks 1,4,16,64 --seeds 0,1,2 --unseen 8 --out /root/tem-runs/family-scaling
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tem_continual.atomic import write_atomic
from tem_continual.data import (
    Trajectories,
    Transitions,
    load_or_collect_trajectories,
    load_or_collect_transitions,
    replay,
)
from tem_continual.device import matmul_gflops
from tem_continual.evaluation.alignment import alignment, key_alignment
from tem_continual.evaluation.continual import score
from tem_continual.evaluation.metrics import CopyLastFrame, unroll_predictions
from tem_continual.evaluation.plots import save_figure, trajectory_strip_png
from tem_continual.evaluation.records import EnvScore
from tem_continual.family import EnvironmentFamily, unseen_looks
from tem_continual.models import checkpoint
from tem_continual.models.base import to_float
from tem_continual.models.oh import OhModel
from tem_continual.models.tem import TEM
from tem_continual.protocol import EnvSpec, FamilyConfig, Protocol, load_protocol
from tem_continual.seeds import seed_for
from tem_continual.single_env import USE_ONLY, use_as
from tem_continual.trainers import OhTrainer, TEMTrainer

#: The unseen looks' draw: one fixed seed, the unseen stream (never a family's).
UNSEEN_SEED = 1_000
#: Issue 12's bar on a new look: TEM's error at most this many times oh_full's
#: (``within_oh_full`` is the share of looks that meet it).
OH_FULL_BAR = 1.25


def _list(text: str, cast=str) -> list:
    return [cast(v) for v in text.split(",") if v]


def _positive(text: str) -> int:
    """An option that overrides a protocol count (at least 1, as the protocol requires)."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def family_protocol(p: Protocol, looks: int, seed: int, args: argparse.Namespace) -> Protocol:
    """The protocol for one cell: its seed, a family of ``looks`` and phase I's image budget."""
    per_look = args.budget // looks if args.budget else args.per_look
    fam = FamilyConfig(looks=looks, seed=seed, light=list(args.light), transitions=per_look)
    epochs = max(1, round(args.images / (looks * per_look)))
    phase1 = dataclasses.replace(
        p.training.phase1,
        family_epochs=epochs,
        family_start=args.start,
        align=args.align or p.training.phase1.align,
        align_weight=p.training.phase1.align_weight
        if args.align_weight is None
        else args.align_weight,
        translate_weight=p.training.phase1.translate_weight
        if args.translate_weight is None
        else args.translate_weight,
        pose_weight=p.training.phase1.pose_weight if args.pose_weight is None else args.pose_weight,
        family_partner=args.partner or p.training.phase1.family_partner,
        align_epochs=p.training.phase1.align_epochs
        if args.align_epochs is None
        else args.align_epochs,
        align_freeze=bool(args.align_freeze) or p.training.phase1.align_freeze,
    )
    training = dataclasses.replace(p.training, phase1=phase1)
    model = dataclasses.replace(
        p.model,
        look_dim=p.model.look_dim or 32,
        look_film=args.look_film or p.model.look_film,
        head_input=args.head_input or p.model.head_input,
        pose_offset=bool(args.pose_offset) or p.model.pose_offset,
        pose_offset_decay=p.model.pose_offset_decay
        if args.pose_offset_decay is None
        else args.pose_offset_decay,
    )
    adapt = dataclasses.replace(
        p.adapt,
        look_steps=args.look_steps or p.adapt.look_steps,
        lr=p.adapt.lr if args.adapt_lr is None else args.adapt_lr,
    )
    data = dataclasses.replace(
        p.data,
        transitions=args.transitions or p.data.transitions,
        target_horizon=args.target_horizon or p.data.target_horizon,
        test_trajectories=args.test_trajectories or p.data.test_trajectories,
    )
    return dataclasses.replace(
        p.for_seed(seed), family=fam, data=data, training=training, model=model, adapt=adapt,
        device=args.device,
    )  # fmt: skip


#: what makes a core (a --cores folder must share them) and, with the head's method and the
#: looks scored, what makes a row: cells are keyed by M and seed only, so an --out keeps one
CORE_SETTINGS = (
    "protocol", "per_look", "budget", "images", "light", "start", "align", "align_weight",
    "translate_weight", "look_film", "pose_weight", "partner", "head_input", "align_epochs",
    "align_freeze",
)  # fmt: skip
ROW_SETTINGS = (
    *CORE_SETTINGS, "method", "unseen", "oh_full", "seen", "localise", "look_steps", "adapt_lr",
    "transitions", "target_horizon", "test_trajectories", "pose_offset",
    "pose_offset_decay",
)  # fmt: skip


class Rows:
    """rows.json under --out: every finished cell, so a rerun resumes."""

    def __init__(self, out: Path) -> None:
        self.path = out / "rows.json"
        self.rows: dict[str, Any] = json.loads(self.path.read_text()) if self.path.exists() else {}

    def check(self, settings: dict[str, Any], keys: tuple[str, ...], what: str) -> None:
        """Refuse rows kept under other settings (record them when none are)."""
        kept = self.rows.get("settings")
        if kept is None:
            if what == "--out":
                self.add("settings", settings)
            return
        diff = [
            f"{k} {kept.get(k)!r} (now {settings[k]!r})" for k in keys if kept.get(k) != settings[k]
        ]
        if diff:
            raise SystemExit(f"{self.path}: {what} was made with {', '.join(diff)}; use another")

    def add(self, key: str, row: Any) -> None:
        self.rows[key] = row
        write_atomic(self.path, (json.dumps(self.rows, indent=1) + "\n").encode())


def eval_looks(p: Protocol, unseen: int) -> list[EnvSpec]:
    """The protocol's targets, then ``unseen`` looks drawn from the unseen stream of one fixed
    seed (the same looks whatever the cell's family)."""
    return [*p.targets, *unseen_looks(p, count=unseen, seed=UNSEEN_SEED)]


@dataclasses.dataclass(frozen=True)
class ScoredLook:
    """One look a cell scores. A new look (a target or an unseen look) has the runner's
    position ``index``, which seeds its own D_T (its first observation, its oh_full data); a
    look the family trained on (``seen``) has the source's test trajectories replayed in it
    and its first frame of the family's D_T."""

    spec: EnvSpec
    test: Trajectories
    first: torch.Tensor  # o_0 as float (1, 3, S, S): what its head is made from
    seen: bool
    index: int | None  # the runner's position (None for a seen look)
    own: Callable[[], Transitions]  # its own D_T (--localise; oh_full for a new look)


def cell_looks(
    p: Protocol, base: Protocol, family: EnvironmentFamily, unseen: int, seen: int
) -> list[ScoredLook]:
    """The looks a cell of ``p`` (the cell's protocol, built from ``base``) scores: the
    targets and ``unseen`` unseen looks, then ``seen`` of the family's own drawn looks."""
    names = [s.name for s in p.sequence]
    out: list[ScoredLook] = []
    for i, spec in enumerate(eval_looks(base, unseen)):
        # a target's first observation is the runner's (its D_T's first); unseen looks follow
        index = names.index(spec.name) if spec.name in names else len(names) + i
        test = load_or_collect_trajectories(
            spec, p.data.test_trajectories, p.test_steps(spec.name), p.seed, p.data.explore,
            progress=False,
        )  # fmt: skip
        first = to_float(first_transition(p, spec, index).obs[:1])
        own = functools.partial(own_transitions, p, spec, index)
        out.append(ScoredLook(spec, test, first, False, index, own))
    src_test = family.test(p.source.name)
    for name in family.look_names[:seen]:
        # a look the core trained on: nothing new is asked of the encoder
        spec = family.spec(name)
        test = replay(spec, list(src_test.seeds), src_test.actions)
        first = to_float(family.look_transitions(name).obs[:1])
        own = functools.partial(family.look_transitions, name)
        out.append(ScoredLook(spec, test, first, True, None, own))
    return out


def paired_source(p: Protocol, family: EnvironmentFamily, look: ScoredLook) -> Trajectories:
    """The source's frames of the look's test poses, for alignment and retrieval: a seen
    look's test set is the source's replayed, so its pairs are the source's own test frames;
    a new look's are its test trajectories replayed in the source."""
    if look.seen:
        return family.test(p.source.name)
    return replay(p.source, list(look.test.seeds), look.test.actions)


def first_transition(p: Protocol, spec: EnvSpec, index: int) -> Transitions:
    """The look's first transition of its own D_T (never a test frame): only its observation
    o_0 is used."""
    return load_or_collect_transitions(
        spec, 1, seed_for("explore", p.seed, env=index), p.data.explore, progress=False
    )


def head_for(
    p: Protocol, model: TEM, family: EnvironmentFamily, look: ScoredLook, method: str
) -> torch.nn.Module:
    """The look's head from its first observation: zero-shot (no gradient step), or
    ``method`` (adapt.method) starting from that zero-shot head, with the protocol's adapt
    settings (a new look only: a seen look's head is always the zero-shot one)."""
    if method == "zero-shot" or look.seen:
        return model.look_head(look.first)
    assert look.index is not None
    first = first_transition(p, look.spec, look.index)
    q = dataclasses.replace(p, adapt=dataclasses.replace(p.adapt, method=method, transitions=0))
    source_obs = family.observations(p.source.name)
    return TEMTrainer(q, progress=False).adapt(model, source_obs, first, step=look.index).head


def source_oh(p: Protocol, family: EnvironmentFamily, out: Path, seed: int) -> OhModel:
    path = out / "oh" / f"source-s{seed}.safetensors"
    if not path.exists():
        model = OhTrainer(p, progress=False).train(
            family.transitions(p.source.name), seed_for("oh_source", seed)
        )
        checkpoint.save(model, path)
    return checkpoint.load(path, OhModel)


def own_transitions(p: Protocol, spec: EnvSpec, index: int) -> Transitions:
    """The look's own D_T (``data.transitions``, the runner's seed for its position)."""
    return load_or_collect_transitions(
        spec, p.data.transitions, seed_for("explore", p.seed, env=index), p.data.explore,
        progress=False,
    )  # fmt: skip


def oh_full(p: Protocol, look: ScoredLook, out: Path, seed: int) -> OhModel:
    """Oh trained from scratch on the new look's own ``data.transitions`` (baseline.oh_full),
    the D_T of its own position (kept under a name with that position and |D_T|, so a model
    trained on another look's exploration seed or on fewer transitions is never reused)."""
    if look.index is None:
        raise ValueError(f"{look.spec.name}: oh_full is for new looks, not the family's own")
    n = p.data.transitions
    path = out / "oh" / f"full-{look.spec.name}-s{seed}-env{look.index}-t{n}.safetensors"
    if not path.exists():
        model = OhTrainer(p, progress=False).train(look.own(), seed_for("oh_full", seed))
        checkpoint.save(model, path)
    return checkpoint.load(path, OhModel)


def core_for(p: Protocol, family: EnvironmentFamily, out: Path, key: str) -> tuple[TEM, float]:
    path = out / "cores" / f"{key}.safetensors"
    if path.exists():  # scored as the protocol says it is used (single_env.USE_ONLY)
        model = checkpoint.load(path, TEM)
        use_as(model, dataclasses.replace(
            model.arch.model, **{k: getattr(p.model, k) for k in USE_ONLY}
        ))  # fmt: skip
        return model, 0.0
    source = p.source.name  # the data first (replaying M - 1 looks is not training time)
    looks, obs, d_t = family.look_frames(), family.observations(source), family.transitions(source)
    wider = family.localiser_frames() if p.model.localiser == "edges" else None
    t = time.perf_counter()
    model = TEMTrainer(p, progress=True).train_source(obs, d_t, looks, wider)
    seconds = time.perf_counter() - t
    checkpoint.save(model, path)
    return model, seconds


def stored_cells(
    base: Protocol, args: argparse.Namespace
) -> Iterator[tuple[str, Protocol, EnvironmentFamily, TEM]]:
    """Every (seed, M) cell of ``args`` whose core ``args.cores`` holds, in eval mode, for the
    probes that re-score stored cores: (its key, its protocol, its family, its core)."""
    for seed in _list(args.seeds, int):
        for m in _list(args.looks, int):
            p = family_protocol(base, m, seed, args)
            family = EnvironmentFamily(p, progress=False)
            model, _ = core_for(p, family, Path(args.cores), f"M{m}-s{seed}")
            model.eval()
            yield f"M{m}-s{seed}", p, family, model


def scored(p: Protocol, model: Any, test: Trajectories) -> EnvScore:
    """``model`` on the test trajectories after the protocol's ``evaluation.context`` observed
    frames, as the runner scores it: a pose core localises on them (context 1 is the Markov
    cores' one frame)."""
    return score(model, test.frames, test.actions, context=p.evaluation.context)


def strip_png(p: Protocol, test: Trajectories, models: dict[str, Any], n: int, path: Path) -> None:
    """The first ``n`` test trajectories: the truth from the last context frame on, and each
    model's 10 steps from there."""
    f, a, c = test.frames[:n], test.actions[:n], p.evaluation.context
    preds = {name: unroll_predictions(m, f, a, context=c) for name, m in models.items()}
    trajectory_strip_png(np.asarray(f)[:, c - 1 :], preds, path, steps=10, trajectories=len(f))


def run_cell(
    base: Protocol, looks: int, seed: int, args: argparse.Namespace, out: Path, rows: Rows
) -> None:
    key = f"M{looks}-s{seed}"
    if key in rows.rows:
        return
    p = family_protocol(base, looks, seed, args)
    family = EnvironmentFamily(p, progress=False)
    models = Path(args.cores) if args.cores else out  # --cores: another run's, same settings
    model, seconds = core_for(p, family, models, key)
    model.eval()
    oh = source_oh(p, family, models, seed)
    cell: dict[str, Any] = {
        "looks": looks,
        "seed": seed,
        "method": args.method,
        "train_seconds": round(seconds, 1),
    }
    src_test = family.test(p.source.name)
    cell["source"] = scored(p, model, src_test).mean_kstep
    cell["envs"] = {}
    looks = cell_looks(p, base, family, args.unseen, args.seen or 0)
    if args.localise:  # the source itself, in its own latent: what the core keeps of the pose
        d_t = family.transitions(p.source.name)
        cell["source_localisation"] = localisation(model, src_test, d_t)
    for look in looks:
        spec, test, seen = look.spec, look.test, look.seen
        tem = model.with_head(head_for(p, model, family, look, args.method))
        s = scored(p, tem, test)
        copy, unadapted = scored(p, CopyLastFrame(), test), scored(p, oh, test)
        row = {
            "tem": s.mean_kstep,
            "tem_last": s.kstep[-1],
            "tem_one_step": s.one_step,
            "copy_last": copy.mean_kstep,
            "oh_unadapted": unadapted.mean_kstep,
            "kstep": {"tem": s.kstep, "copy_last": copy.kstep, "oh_unadapted": unadapted.kstep},
        }
        scratch: OhModel | None = None  # a new look's oh_full (--oh-full)
        if args.oh_full and not seen:
            assert look.index is not None
            scratch = oh_full(p, look, models, seed)
            full = scored(p, scratch, test)
            row["oh_full"], row["kstep"]["oh_full"] = full.mean_kstep, full.kstep
            row["oh_full_one_step"] = full.one_step
            row["oh_full_explore_seed"] = seed_for("explore", p.seed, env=look.index)
        row["seen"] = seen
        if args.strips and not seen:
            drawn = {f"TEM ({args.method})": tem, "Oh unadapted": oh}
            if scratch is not None:
                drawn["Oh from scratch"] = scratch
            strip_png(p, test, drawn, args.strips, out / "strips" / f"{key}-{spec.name}.png")
        row.update(latent_use(tem, test.frames))
        if args.localise:
            row["localisation"] = localisation(tem, test, look.own())
        a = alignment(model, tem, paired_source(p, family, look).frames, test.frames, seed=seed)
        row["latent"] = a["latent"] / max(a["latent_chance"], 1e-12)
        row["retrieval"] = a["retrieval"]
        row["retrieval_chance"] = a["retrieval_chance"]
        if model.core.localiser is not None:  # what a keyed core localises by: its keys
            k = key_alignment(model, paired_source(p, family, look).frames, test.frames, seed)
            row["key_alignment"] = k["latent"] / max(k["latent_chance"], 1e-12)
            row["key_retrieval"] = k["retrieval"]
        cell["envs"][spec.name] = row
        if args.localise:
            loc = row["localisation"]
            print(
                f"{key} {spec.name}: nearest own D_T frame off by {loc['latent_position']:.0f} "
                f"map units, {loc['latent_angle']:.0f} degrees by latent; "
                f"{loc['pixels_position']:.0f}, {loc['pixels_angle']:.0f} by pixels; "
                f"{loc['chance_position']:.0f}, {loc['chance_angle']:.0f} at random",
                flush=True,
            )
        shown = f" oh_full {row['oh_full']:.5f}" if "oh_full" in row else ""
        print(
            f"{key} {spec.name}: TEM {row['tem']:.5f} copy-last {row['copy_last']:.5f} "
            f"Oh unadapted {row['oh_unadapted']:.5f}{shown} alignment {row['latent']:.2f} "
            f"retrieval {row['retrieval']:.2f}"
            + (
                f" keys: alignment {row['key_alignment']:.2f} retrieval {row['key_retrieval']:.2f}"
                if "key_alignment" in row
                else ""
            ),
            flush=True,
        )
    rows.add(key, cell)


@torch.no_grad()
def localisation(model: TEM, test: Trajectories, d_t: Transitions) -> dict[str, float]:
    """Does a look's latent locate a new pose within that look? Each scored test frame
    (o_1..o_K) is matched to its nearest D_T frame of the same look, by latent (the look's
    head) and, for reference, by raw pixels; the medians of the position error (map units) and
    of the angle error (degrees) to the matched frame's pose, and those of a random D_T frame
    (chance)."""
    frames = torch.as_tensor(test.frames)[:, 1:].flatten(0, 1)
    poses = torch.as_tensor(test.poses, dtype=torch.float64)[:, 1:].flatten(0, 1)
    map_obs = torch.as_tensor(d_t.obs)
    map_poses = torch.as_tensor(d_t.poses, dtype=torch.float64)

    def encode(x: torch.Tensor) -> torch.Tensor:
        return torch.cat([model.encode(to_float(x[i : i + 256])) for i in range(0, len(x), 256)])

    def errors(match: torch.Tensor) -> tuple[float, float]:
        got = map_poses[match]
        position = (poses[:, :2] - got[:, :2]).norm(dim=1)
        turn = (poses[:, 2] - got[:, 2]).remainder(360.0)
        angle = torch.minimum(turn, 360.0 - turn)
        return float(position.median()), float(angle.median())

    by_latent = torch.cdist(encode(frames), encode(map_obs)).argmin(dim=1)
    pixels = frames.flatten(1).float()
    by_pixels = torch.cdist(pixels, map_obs.flatten(1).float()).argmin(dim=1)
    drawn = torch.randint(
        0, len(map_obs), (len(frames),), generator=torch.Generator().manual_seed(0)
    )
    out: dict[str, float] = {}
    for name, match in (("latent", by_latent), ("pixels", by_pixels), ("chance", drawn)):
        out[f"{name}_position"], out[f"{name}_angle"] = errors(match)
    return out


@torch.no_grad()
def latent_use(model: TEM, frames: torch.Tensor) -> dict[str, float]:
    """Does the look's head use the latent? The spread of its posterior means over the test
    frames after o_0 (o_1..o_K; with a context of C, its observed o_1..o_{C-1} among them),
    its reconstruction error and that of those frames' mean image (a head that ignores z can
    do no better than the latter)."""
    x = to_float(torch.as_tensor(frames)[:, 1:].flatten(0, 1))  # the frames after o_0
    mean = model.encode(x)
    recon = float((model.decode(mean) - x).pow(2).mean())
    return {
        "z_std": float(mean.std(dim=0).mean()),
        "recon": recon,
        "mean_image": float((x.mean(dim=0, keepdim=True) - x).pow(2).mean()),
    }


#: what must match between a run and the --oh-full-from run it takes oh_full from
REFERENCE_SETTINGS = ("unseen", "transitions", "target_horizon", "test_trajectories")
#: the oh_full figures a reference row lends
OH_FULL_KEYS = ("oh_full", "oh_full_one_step", "oh_full_explore_seed")


def attach_oh_full(rows: Rows, reference: Path) -> None:
    """Give every new look of ``rows`` that has no oh_full the reference run's, where that run
    scored the same look on the same test trajectories with the same source Oh model (its
    copy-last and unadapted-Oh errors equal to this run's); a look it lacks or scored otherwise
    stops the run with its name."""
    ref = Rows(reference)
    if not ref.rows:
        raise SystemExit(f"--oh-full-from {reference}: no rows.json there")
    ref.check(rows.rows["settings"], REFERENCE_SETTINGS, "--oh-full-from")
    for key, cell in rows.rows.items():
        if key == "settings":
            continue
        # its own cell, else any of the seed's (a look's oh_full and the source Oh model are
        # the seed's, whatever M)
        same_seed = [c for k, c in ref.rows.items() if k.endswith(f"-s{cell['seed']}")]
        lender = ref.rows.get(key) or (same_seed[0] if same_seed else None)
        for name, row in cell["envs"].items():
            if row.get("seen") or "oh_full" in row:
                continue
            theirs = lender["envs"].get(name) if lender else None
            if theirs is None or "oh_full" not in theirs:
                raise SystemExit(f"--oh-full-from {reference}: no oh_full for {key} {name}")
            for k in ("copy_last", "oh_unadapted"):
                if not np.isclose(theirs[k], row[k], rtol=1e-9, atol=0.0):
                    raise SystemExit(
                        f"--oh-full-from {reference}: {key} {name} was scored otherwise there "
                        f"({k} {theirs[k]:.6g}, here {row[k]:.6g})"
                    )
            row.update({k: theirs[k] for k in OH_FULL_KEYS})
            row["kstep"]["oh_full"] = theirs["kstep"]["oh_full"]
            row["oh_full_from"] = str(reference)
        rows.add(key, cell)


def summary(rows: Rows, looks: list[int], seeds: list[int], targets: list[str]) -> dict:
    """Per M: mean ± std over seeds of the per-look medians and shares (targets, unseen)."""
    out: dict[str, Any] = {}
    for m in looks:
        cells = [rows.rows[f"M{m}-s{s}"] for s in seeds if f"M{m}-s{s}" in rows.rows]
        if not cells:
            continue
        per: dict[str, list[float]] = {}
        for c in cells:
            seen = {n for n, e in c["envs"].items() if e.get("seen")}
            for group, names in (
                ("targets", [n for n in c["envs"] if n in targets]),
                ("unseen", [n for n in c["envs"] if n not in targets and n not in seen]),
                ("seen", sorted(seen)),
            ):
                envs = [c["envs"][n] for n in names]
                if not envs:
                    continue
                ratio = [e["tem"] / e["copy_last"] for e in envs]
                ratio_oh = [e["tem"] / e["oh_unadapted"] for e in envs]
                values = {
                    "to_copy_last": float(np.mean(ratio)),
                    "below_copy_last": float(np.mean([r < 1 for r in ratio])),
                    "to_oh_unadapted": float(np.mean(ratio_oh)),
                    "below_oh_unadapted": float(np.mean([r < 1 for r in ratio_oh])),
                    "alignment": float(np.mean([e["latent"] for e in envs])),
                    "retrieval": float(np.mean([e["retrieval"] for e in envs])),
                    "z_std": float(np.mean([e.get("z_std", np.nan) for e in envs])),
                    "recon_to_mean_image": float(
                        np.mean(
                            [e.get("recon", np.nan) / e.get("mean_image", np.nan) for e in envs]
                        )
                    ),
                }
                if all("key_alignment" in e for e in envs):  # a keyed core's keys
                    values["key_alignment"] = float(np.mean([e["key_alignment"] for e in envs]))
                    values["key_retrieval"] = float(np.mean([e["key_retrieval"] for e in envs]))
                if all("mean_image" in e for e in envs):  # a constant in the look's colours
                    values["below_mean_image"] = float(
                        np.mean([e["tem"] < e["mean_image"] for e in envs])
                    )
                if all("oh_full" in e for e in envs):
                    to_full = [e["tem"] / e["oh_full"] for e in envs]
                    values["to_oh_full"] = float(np.mean(to_full))
                    values["within_oh_full"] = float(np.mean([r <= OH_FULL_BAR for r in to_full]))
                if all("oh_full_one_step" in e for e in envs):  # the mean over K hides a blur
                    values["one_step_to_oh_full"] = float(
                        np.mean([e["tem_one_step"] / e["oh_full_one_step"] for e in envs])
                    )
                for k, v in values.items():
                    per.setdefault(f"{group}_{k}", []).append(v)
            per.setdefault("source", []).append(c["source"])
            per.setdefault("train_seconds", []).append(c["train_seconds"])
        out[str(m)] = {
            k: {
                "mean": float(np.mean(v)),
                "std": float(np.std(v, ddof=1)) if len(v) > 1 else 0.0,
                "n": len(v),
            }
            for k, v in per.items()
        }
    return out


def plot(figures: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ms = sorted(int(m) for m in figures)
    fig, axes = plt.subplots(1, 4, figsize=(17, 3.8))
    refs = {"to_copy_last": "copy-last", "to_oh_unadapted": "Oh unadapted", "to_oh_full": "oh_full"}
    panels = (  # (title, keys, a ratio panel: a line at 1 and the bar)
        ("TEM's mean K-step error / a reference", tuple(refs), True),
        ("one step: TEM / oh_full", ("one_step_to_oh_full",), True),
        ("latent alignment / chance", ("alignment",), False),
        ("pose retrieval", ("retrieval",), False),
    )
    for ax, (title, keys, ratio) in zip(axes, panels, strict=True):
        for group, style in (("unseen", "-"), ("targets", "--")):
            for key in keys:
                name = f"{group}_{key}"
                if not all(name in figures[str(m)] for m in ms):
                    continue
                mean = np.array([figures[str(m)][name]["mean"] for m in ms])
                std = np.array([figures[str(m)][name]["std"] for m in ms])
                label = f"{group}: TEM / {refs[key]}" if len(keys) > 1 else group
                line = ax.plot(ms, mean, style, marker="o", label=label)[0]
                ax.fill_between(ms, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        if ratio:
            ax.axhline(1.0, color="grey", lw=0.8)
            ax.axhline(OH_FULL_BAR, color="grey", lw=0.8, ls=":", label="the bar (1.25x oh_full)")
        ax.set_xscale("log", base=2)
        ax.set_xlabel("looks in the family (M)")
        ax.set_title(title)
        ax.legend(fontsize=6)
    fig.suptitle("A core trained over M random looks: heads from one image of a new look")
    fig.tight_layout()
    save_figure(fig, path)


def error_curves(rows: Rows, m: int, seeds: list[int]) -> dict[str, Any]:
    """M's error per step k over the new looks (targets and unseen; mean over looks, then
    mean ± std over seeds) for every model scored, and the level of each look's own mean test
    frame (an oracle reference: a model that has learnt only the look's average colours)."""
    per: dict[str, list[np.ndarray]] = {}
    for s in seeds:
        cell = rows.rows.get(f"M{m}-s{s}")
        envs = [e for e in (cell or {}).get("envs", {}).values() if not e["seen"] and "kstep" in e]
        if not envs:
            continue
        for name in envs[0]["kstep"]:
            if all(name in e["kstep"] for e in envs):
                curve = np.mean([e["kstep"][name] for e in envs], axis=0)
                per.setdefault(name, []).append(curve)
        per.setdefault("mean_image", []).append(
            np.array([np.mean([e["mean_image"] for e in envs])])
        )
    return {
        name: {
            "mean": np.mean(c, axis=0).tolist(),
            "std": (np.std(c, axis=0, ddof=1) if len(c) > 1 else np.zeros_like(c[0])).tolist(),
            "n": len(c),
        }
        for name, c in per.items()
    }


def plot_curves(curves: dict[str, dict[str, Any]], path: Path) -> None:
    """Error against the prediction step on the new looks, one panel per M, bands over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ms = [m for m in sorted(curves, key=int) if "tem" in curves[m]]
    if not ms:
        return
    fig, axes = plt.subplots(1, len(ms), figsize=(5.2 * len(ms), 3.8), squeeze=False)
    names = {"tem": "TEM (one image)", "oh_full": "Oh from scratch (oh_full)",
             "oh_unadapted": "Oh unadapted", "copy_last": "copy last"}  # fmt: skip
    for ax, m in zip(axes[0], ms, strict=True):
        for name, label in names.items():
            if name not in curves[m]:
                continue
            mean, std = np.array(curves[m][name]["mean"]), np.array(curves[m][name]["std"])
            k = np.arange(1, len(mean) + 1)
            line = ax.plot(k, mean, "--" if name == "copy_last" else "-", label=label)[0]
            ax.fill_between(k, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        level = curves[m]["mean_image"]["mean"][0]
        ax.axhline(level, color="grey", lw=0.8, ls=":", label="the look's mean test frame")
        ax.set_xlabel("prediction step k")
        ax.set_ylabel("MSE per pixel")
        ax.set_title(f"M = {m}: new looks ({curves[m]['tem']['n']} seeds)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)


def _unit(text: str) -> float:
    """An argparse type: a number in [0, 1]."""
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} is not in [0, 1]")
    return value


def parser() -> argparse.ArgumentParser:
    """The benchmark's options; benchmarks/decoder_probe.py takes the same ones to rebuild a
    cell's protocol and check a ``--cores`` folder's settings."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("protocol")
    ap.add_argument("--looks", default="1,4,16,64", help="family sizes M")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--unseen", type=int, default=8, help="looks nobody trained on")
    ap.add_argument("--per-look", type=int, default=500, help="transitions per look")
    ap.add_argument(
        "--budget",
        type=int,
        default=0,
        help="split this many frames between the M looks (per look: budget // M) instead of "
        "--per-look each",
    )
    ap.add_argument(
        "--images",
        type=int,
        default=24_000,
        help="family pass images (the nearest whole number of passes over M x per-look, >= 1)",
    )
    ap.add_argument("--light", default="120,255")
    ap.add_argument("--oh-full", action="store_true", help="also train Oh on each look")
    ap.add_argument(
        "--transitions", type=_positive, default=None,
        help="data.transitions: each new look's own D_T (oh_full's data, --localise's)",
    )  # fmt: skip
    ap.add_argument(
        "--target-horizon", type=_positive, default=None, help="data.target_horizon: K on new looks"
    )
    ap.add_argument(
        "--test-trajectories", type=_positive, default=None,
        help="data.test_trajectories: test trajectories per look (and the source's)",
    )  # fmt: skip
    ap.add_argument(
        "--start",
        choices=("source", "scratch"),
        default="source",
        help="the family pass starts from the source pass (training.phase1.family_start)",
    )
    ap.add_argument("--align", choices=("mse", "contrastive", "cosine", "centred"), default=None)
    ap.add_argument("--align-weight", type=float, default=None)
    ap.add_argument("--translate-weight", type=float, default=None)
    ap.add_argument("--pose-weight", type=float, default=None, help="phase1.pose_weight")
    ap.add_argument(
        "--align-epochs", type=int, default=None,
        help="phase1.align_epochs: passes of the alignment term alone before the family pass",
    )  # fmt: skip
    ap.add_argument(
        "--align-freeze", action="store_const", const=True, default=None,
        help="phase1.align_freeze: keep the stage's encoding; the family pass trains decoders",
    )  # fmt: skip
    ap.add_argument(
        "--partner",
        choices=("any", "source"),
        default=None,
        help="training.phase1.family_partner: pair each look with any other or with the source",
    )
    ap.add_argument(
        "--pose-offset",
        action="store_true",
        default=None,
        help="model.pose_offset on (a pose core; how a stored core is used, so --cores serves): "
        "every render takes the context's mean z - r(p) along its hypothesis's path",
    )
    ap.add_argument(
        "--pose-offset-decay",
        type=_unit,
        default=None,
        help="model.pose_offset_decay (use-only): the context frame k steps before the last "
        "weighs decay^k in the offset's mean (1: the plain mean)",
    )
    ap.add_argument(
        "--localise",
        action="store_true",
        default=None,
        help="also match each look's test frames to its own D_T by latent and by pixels: does "
        "the latent locate a new pose within a look? (collects the unseen looks' D_T)",
    )
    ap.add_argument(
        "--seen",
        type=int,
        default=None,
        help="also score this many of the family's own drawn looks (test trajectories replayed "
        "in them): does the core align the looks it trained on?",
    )
    ap.add_argument(
        "--look-film",
        choices=("head", "decoder"),
        default=None,
        help="model.look_film: which head convolutions the look conditions",
    )
    ap.add_argument(
        "--head-input",
        choices=("raw", "standardised"),
        default=None,
        help="model.head_input: what every head's encoder sees of a frame",
    )
    ap.add_argument(
        "--method",
        choices=("zero-shot", "look-fit", "decoder-fit", "paper", "colour", "adversarial"),
        default="zero-shot",
        help="each look's head from its first observation: no gradient step, or this "
        "adapt.method started from that head",
    )
    ap.add_argument("--look-steps", type=int, default=None, help="adapt.look_steps (look-fit)")
    ap.add_argument("--adapt-lr", type=float, default=None, help="adapt.lr of --method")
    ap.add_argument("--cores", default=None, help="reuse the cores (and Oh models) of this --out")
    ap.add_argument(
        "--oh-full-from", default=None,
        help="take each new look's oh_full from this --oh-full run's rows.json (checked to be "
        "the same looks, test trajectories and source Oh model)",
    )  # fmt: skip
    ap.add_argument(
        "--strips", type=int, default=0,
        help="draw this many test trajectories of every target and unseen look (strips/)",
    )  # fmt: skip
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default="runs/family-scaling")
    return ap


def main() -> None:
    args = parser().parse_args()
    args.light = _list(args.light, int)
    looks, seeds = _list(args.looks, int), _list(args.seeds, int)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = load_protocol(args.protocol)
    rows = Rows(out)
    settings = {k: getattr(args, k) for k in ROW_SETTINGS if k != "protocol"}
    settings["protocol"] = base.name
    rows.check(settings, ROW_SETTINGS, "--out")
    if args.cores:
        Rows(Path(args.cores)).check(settings, CORE_SETTINGS, "--cores")
    started = time.perf_counter()
    gflops = matmul_gflops(1024, 8)
    for seed in seeds:
        for m in looks:
            run_cell(base, m, seed, args, out, rows)
    if args.oh_full_from:
        attach_oh_full(rows, Path(args.oh_full_from))
    targets = [s.name for s in base.targets]
    figures = summary(rows, looks, seeds, targets)
    plot(figures, out / "scaling.png")
    curves = {str(m): error_curves(rows, m, seeds) for m in looks}
    plot_curves(curves, out / "curves.png")
    (out / "curves.json").write_text(json.dumps(curves, indent=1) + "\n")
    (out / "summary.json").write_text(json.dumps(figures, indent=1) + "\n")
    for m, f in figures.items():
        u = f.get("unseen_to_copy_last", {})
        print(
            f"M={m}: unseen TEM / copy-last {u.get('mean', float('nan')):.3f} ± "
            f"{u.get('std', float('nan')):.3f}; below copy-last "
            f"{f.get('unseen_below_copy_last', {}).get('mean', float('nan')):.2f}; "
            f"alignment {f.get('unseen_alignment', {}).get('mean', float('nan')):.2f}; "
            f"source {f['source']['mean']:.5f}"
        )
    print(
        json.dumps(
            {
                "benchmark": "family",
                "protocol": base.name,
                "looks": looks,
                "seeds": seeds,
                "unseen": args.unseen,
                "matmul_gflops": round(gflops, 1),
                "seconds": round(time.perf_counter() - started, 1),
                "figures": figures,
            }
        )
    )


if __name__ == "__main__":
    main()
