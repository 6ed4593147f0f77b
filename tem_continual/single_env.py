"""Train TEM (phase I + II) and the Oh baseline on one environment and score them (Fig. 8).

``tem-continual train`` calls :func:`train_and_evaluate`.

Writes into ``--out``: ``metrics.json`` (K-step and one-step MSE per pixel in [0, 1], PSNR,
SSIM for TEM's pixel and latent unrolls, the Oh baseline and the two trivial predictors, the
ratios, wall times, the parameter split and the training histories), ``curves.png`` (Fig. 8a),
``strip.png`` (Fig. 8b) and each model as ``<name>.safetensors``, a checkpoint with its
architecture inside (:mod:`tem_continual.models.checkpoint`), so it can be rebuilt without pickle.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from tem_continual.atomic import write_atomic
from tem_continual.device import resolve_device
from tem_continual.errors import TemContinualError
from tem_continual.evaluation.metrics import (
    evaluate,
    kstep_markdown,
    kstep_table,
    unroll_predictions,
)
from tem_continual.evaluation.plots import error_curves_png, trajectory_strip_png
from tem_continual.models import TEM, OhModel, checkpoint
from tem_continual.models.oh import OhArchitecture
from tem_continual.models.pose import PosePredictor
from tem_continual.models.tem import TEMArchitecture
from tem_continual.protocol import EnvSpec, ModelConfig, Protocol
from tem_continual.seeds import seed_for, seed_torch
from tem_continual.training.baseline import train_oh
from tem_continual.training.phases import train_phase1, train_phase2
from tem_continual.typed import JsonObject, to_mapping

N_ACTIONS = 3


def load_trained(out: Path, name: str, expected: Any = None) -> TEM | OhModel:
    """A model an earlier ``train`` wrote into ``out``: the kind its name says and, given
    ``expected`` (the protocol's architecture), built for it, so ``--reuse`` never scores a
    model of another protocol as this one's. Refuses the old sidecar-JSON layout."""
    path = out / f"{name}.safetensors"
    try:
        model = checkpoint.load(path, TEM if name == "tem" else OhModel)
    except TemContinualError as exc:
        if (out / f"{name}.json").exists():
            raise TemContinualError(
                f"{path}: written by an older tem-continual train (architecture in {name}.json); "
                f"run train again without --reuse to retrain it ({exc})"
            ) from None
        raise
    if expected is not None:
        where = _first_difference(_learnt(model.arch.to_dict()), _learnt(expected.to_dict()))
        if where is not None:
            key, had, wants = where
            raise TemContinualError(
                f"{path}: trained for other settings ({key}: {had!r} there, {wants!r} in this "
                "protocol); run train without --reuse, or give another --out"
            )
        if isinstance(model, TEM) and model.arch != expected:
            use_as(model, expected.model)  # only how it is used differs: see USE_ONLY
    return model


#: ModelConfig keys that say how a trained core is used, not what it learnt: a pose core's
#: localisation candidates and hypotheses, and whether its renders take the context's offset.
#: ``--reuse`` re-scores a core with other values.
USE_ONLY = ("pose_candidates", "pose_hypotheses", "pose_offset", "pose_offset_decay")


def use_as(model: TEM, wanted: ModelConfig) -> None:
    """Give a trained TEM the :data:`USE_ONLY` settings of ``wanted``, in its architecture
    record and in its pose core, so it is scored (and recorded) as ``wanted`` says. The caller
    has checked that everything it learnt from is the same."""
    model.arch = dataclasses.replace(model.arch, model=wanted)
    if isinstance(model.core.predictor, PosePredictor):
        model.core.predictor.candidates = wanted.pose_candidates
        model.core.predictor.hypotheses = wanted.pose_hypotheses
        model.core.predictor.offset = wanted.pose_offset
        model.core.predictor.offset_decay = wanted.pose_offset_decay


def _learnt(arch: JsonObject) -> JsonObject:
    """An architecture record without the :data:`USE_ONLY` keys."""
    model = arch.get("model")
    if not isinstance(model, dict):
        return arch
    return {**arch, "model": {k: v for k, v in model.items() if k not in USE_ONLY}}


def trained_with(protocol: Protocol, spec: EnvSpec, name: str) -> JsonObject:
    """What decides a trained model beyond its architecture: the environment, the seed, the data
    and its training settings (phase I/II for TEM, the curriculum for Oh). Recorded in
    metrics.json so ``--reuse`` can refuse a model trained otherwise."""
    d = protocol.to_dict()
    section = "training" if name == "tem" else "baseline"
    record = {"environment": to_mapping(spec), "seed": protocol.seed, "data": d["data"]}
    return json.loads(json.dumps({**record, section: d[section]}))  # as metrics.json reads back


def _check_reused(previous: JsonObject, out: Path, name: str, wants: JsonObject) -> None:
    """Refuse to reuse ``name`` unless metrics.json says it was trained with ``wants``."""
    had = previous.get("trained_with", {})
    had = had.get(name) if isinstance(had, dict) else None
    if not isinstance(had, dict):
        raise TemContinualError(
            f"{out / 'metrics.json'}: no record of the settings {name}.safetensors was trained "
            "with (missing, or written by an older train); run train without --reuse"
        )
    where = _first_difference(had, wants)
    if where is not None:
        key, was, now = where
        raise TemContinualError(
            f"{out / f'{name}.safetensors'}: trained for other settings ({key}: {was!r} there, "
            f"{now!r} in this protocol); run train without --reuse, or give another --out"
        )


def _first_difference(a: Any, b: Any, path: str = "") -> tuple[str, Any, Any] | None:
    """The first key path where two JSON values differ, with both values (None if equal)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b)):
            found = _first_difference(a.get(key), b.get(key), f"{path}.{key}" if path else key)
            if found is not None:
                return found
        return None
    return None if a == b else (path or "architecture", a, b)


def train_and_evaluate(
    protocol: Protocol,
    spec: EnvSpec,
    transitions: Any,
    observations: Any,
    trajectories: Any,
    out: Path,
    *,
    models: tuple[str, ...] = ("tem", "oh"),
    reuse: bool = False,
    progress: bool = True,
    log: Any = print,
) -> JsonObject:
    """Train the chosen models on D_T / D_O of ``spec``, score them on ``trajectories``
    (``frames`` (N, K+1, S, S, 3), ``actions`` (N, K)) and write the outputs into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    device = resolve_device(protocol.device)
    context = protocol.evaluation.context
    size = spec.frame_size
    seed = protocol.seed
    timings: dict[str, float] = {}
    histories: JsonObject = {}
    previous = _previous_metrics(out) if reuse else {}
    trained: dict[str, TEM | OhModel] = {}
    if "tem" in models:
        if reuse and (out / "tem.safetensors").exists():
            log(f"reusing {out / 'tem.safetensors'}")
            expected = TEMArchitecture(protocol.model, N_ACTIONS, size)
            trained["tem"] = load_trained(out, "tem", expected)
            _check_reused(previous, out, "tem", trained_with(protocol, spec, "tem"))
            _carry_over(previous, "tem", timings, histories)
        else:
            seed_torch(seed_for("tem_init", seed))
            tem = TEM.build(protocol.model, N_ACTIONS, size).to(device)
            split = tem.parameter_split()
            log(
                f"TEM: {split['total']:,} parameters, head {split['head']:,} "
                f"({split['head'] / split['total']:.1%}), core {split['core']:,}"
            )
            start = time.perf_counter()
            s1 = seed_for("phase1", seed)
            h1 = train_phase1(
                tem, observations, protocol.training.phase1, seed=s1, progress=progress
            )
            timings["tem_phase1_s"] = time.perf_counter() - start
            log(f"phase I: {timings['tem_phase1_s']:.0f} s, last epoch {_fmt(h1.epochs[-1])}")
            start = time.perf_counter()
            s2 = seed_for("phase2", seed)
            h2 = train_phase2(
                tem,
                transitions,
                protocol.training.phase2,
                seed=s2,
                progress=progress,
                context=protocol.phase2_context,
            )
            timings["tem_phase2_s"] = time.perf_counter() - start
            log(f"phase II: {timings['tem_phase2_s']:.0f} s, last epoch {_fmt(h2.epochs[-1])}")
            histories["tem"] = [h1.to_dict(), h2.to_dict()]
            _save(tem.cpu(), out, "tem")
            trained["tem"] = tem.eval()
    if "oh" in models:
        if reuse and (out / "oh.safetensors").exists():
            log(f"reusing {out / 'oh.safetensors'}")
            expected = OhArchitecture(protocol.baseline, N_ACTIONS, size)
            trained["oh"] = load_trained(out, "oh", expected)
            _check_reused(previous, out, "oh", trained_with(protocol, spec, "oh"))
            _carry_over(previous, "oh", timings, histories)
        else:
            s_oh = seed_for("oh_source", seed)
            seed_torch(s_oh)
            oh = OhModel.build(protocol.baseline, N_ACTIONS, size).to(device)
            log(f"Oh et al. baseline: {oh.parameter_count():,} parameters")
            start = time.perf_counter()
            hs = train_oh(oh, transitions, protocol.baseline, seed=s_oh, progress=progress)
            timings["oh_s"] = time.perf_counter() - start
            for h in hs:
                if h.epochs:
                    log(f"{h.desc}: {h.seconds:.0f} s, last epoch {_fmt(h.epochs[-1])}")
            histories["oh"] = [h.to_dict() for h in hs]
            _save(oh.cpu(), out, "oh")
            trained["oh"] = oh.eval()

    frames = np.asarray(trajectories.frames)
    actions = np.asarray(trajectories.actions)
    scored: dict[str, tuple[Any, str]] = {}
    for model in trained.values():
        model.to(device)
    if "tem" in trained:
        scored["tem"] = (trained["tem"], "pixel")
        scored["tem_latent"] = (trained["tem"], "latent")
    if "oh" in trained:
        scored["oh"] = (trained["oh"], "pixel")
    start = time.perf_counter()
    metrics = evaluate(scored, frames, actions, observations, context=context)
    timings["evaluation_s"] = time.perf_counter() - start
    report = protocol.evaluation.unroll
    metrics["environment"] = spec.name
    metrics["tem_unroll_reported"] = report
    if "tem" in trained and "oh" in trained:
        tem_key = "tem" if report == "pixel" else "tem_latent"
        metrics["c1_tem_over_oh"] = (
            metrics["models"][tem_key]["k_step"]["mean_mse"]
            / metrics["models"]["oh"]["k_step"]["mean_mse"]
        )
    if "tem" in trained:
        metrics["parameter_split"] = trained["tem"].parameter_split()  # type: ignore[union-attr]
    if "oh" in trained:
        metrics["oh_parameters"] = trained["oh"].parameter_count()  # type: ignore[union-attr]
    metrics["kstep_table"] = kstep_table(metrics["models"])
    metrics["device"] = str(device)
    metrics["wall_seconds"] = {k: round(v, 1) for k, v in timings.items()}
    metrics["histories"] = histories
    metrics["trained_with"] = {name: trained_with(protocol, spec, name) for name in trained}
    write_atomic(out / "metrics.json", (json.dumps(metrics, indent=2) + "\n").encode())
    title = f"{spec.name}: {metrics['horizon']}-step error, {metrics['trajectories']} trajectories"
    error_curves_png(metrics, out / "curves.png", title=title)
    preds = {}
    n = min(protocol.evaluation.strips, len(frames))
    for name, (model, unroll) in scored.items():
        if name == "tem_latent" and report == "pixel":
            continue
        preds[name] = unroll_predictions(
            model, frames[:n], actions[:n], unroll=unroll, context=context
        )
    if n:
        trajectory_strip_png(
            frames[:n, context - 1 :], preds, out / "strip.png",
            steps=protocol.evaluation.strip_steps,
            trajectories=n,
        )  # fmt: skip
    return metrics


def _save(model: TEM | OhModel, out: Path, name: str) -> None:
    checkpoint.save(model, out / f"{name}.safetensors")
    (out / f"{name}.json").unlink(missing_ok=True)  # the sidecar of the old layout, now stale


def _previous_metrics(out: Path) -> JsonObject:
    """The earlier metrics.json ({} when there is none), or an error naming the file."""
    path = out / "metrics.json"
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise TemContinualError(f"{path}: unreadable ({exc}); remove it or drop --reuse") from None
    ok = isinstance(data, dict) and all(
        isinstance(data.get(k, {}), dict) for k in ("wall_seconds", "histories")
    )
    if not ok:
        raise TemContinualError(f"{path}: not the metrics train writes; remove it or drop --reuse")
    return data


def _carry_over(
    previous: JsonObject, name: str, timings: dict[str, float], histories: JsonObject
) -> None:
    """Keep a reused model's training wall times and history from the earlier metrics.json."""
    for key, value in previous.get("wall_seconds", {}).items():
        if key.startswith(f"{name}_"):
            timings[key] = float(value)
    if name in previous.get("histories", {}):
        histories[name] = previous["histories"][name]


def _fmt(terms: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.4g}" for k, v in terms.items())


def summary(metrics: JsonObject) -> str:
    lines = [f"{'model':<16} {'1-step MSE':>11} {'mean K-step':>12} {'K-step at K':>12}"]
    for name, res in metrics["models"].items():
        k = res["k_step"]["mse"]
        lines.append(
            f"{name:<16} {res['one_step']['mse']:>11.5f} {res['k_step']['mean_mse']:>12.5f} "
            f"{(k[-1] if k else 0.0):>12.5f}"
        )
    if metrics.get("kstep_table"):
        lines.append("per step k (ratios: MSE over copy-last's and the mean image's):")
        lines.append(kstep_markdown(metrics["kstep_table"]))
    if "c1_tem_over_oh" in metrics:
        lines.append(f"C1 ratio TEM/Oh (mean K-step MSE): {metrics['c1_tem_over_oh']:.3f}")
    for name, r in metrics["ratios"].items():
        lines.append(
            f"{name} / copy-last: mean {r['mean_mse_to_copy_last']:.3f}, "
            f"worst step {r['max_step_ratio_to_copy_last']:.3f}; "
            f"/ mean image: mean {r['mean_mse_to_mean_image']:.3f}"
        )
    return "\n".join(lines)
