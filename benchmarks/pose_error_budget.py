"""Where a trained pose core's K-step error comes from: rendering, moving, or localising.

A pose core predicts o_k as G(r(p_k)): localise p_0 from the context, carry it along the
actions with m, render with r, decode. Each stage can be swapped for the truth ViZDoom recorded
with the test trajectories, so the error splits into steps, every one a ratio to the mean D_T
image on the same frames:

- ``reconstruction``: G(F(o_k)), the abstractor's ceiling;
- ``render``: G(r(true p_k)), what r draws from the true pose;
- ``move``: m carried from the true p_0 (no localisation error);
- ``localised``: the core as it predicts, from the pose it localises (``model.pose_hypotheses``
  of 1); then the same with H hypotheses averaged, for each H of ``--hypotheses``.

Per context it prints how far the localised pose lies from the truth and whether the true
path's render error (summed over the context, the search's own score) is lower than the chosen
path's: where it is not, the objective prefers the wrong pose and more candidates cannot help.
A keyed core (``model.localiser: edges``) is scored as it localises: by the context frames'
keys against r_k.

    python benchmarks/pose_error_budget.py PROTOCOL OUT [--env source] [--hypotheses 1 2 4 8]
    python benchmarks/pose_error_budget.py PROTOCOL --store STORE --env target2

``OUT`` is a ``tem-continual train PROTOCOL --out OUT`` folder holding a pose core's
``tem.safetensors``; ``--store`` instead loads ``--env``'s newest head on its stored core from a
``tem-continual run`` store, so a target's error splits the same way (its head's
reconstruction, the core's render through that head, localising from that head's latents). The
test trajectories are the protocol's (``data.test_trajectories``),
scored after ``evaluation.context`` frames with the latent unroll (a pose core's pose does not
depend on re-encoded frames). Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np
import torch

from tem_continual.errors import TemContinualError
from tem_continual.evaluation.metrics import MeanImage, mse_per_frame
from tem_continual.family import EnvironmentFamily
from tem_continual.models import TEM, checkpoint
from tem_continual.models.base import to_float, to_uint8
from tem_continual.models.pose import PosePredictor, wrap_degrees
from tem_continual.protocol import load_protocol
from tem_continual.store import HeadStore


def errors(frames: torch.Tensor, truth: np.ndarray) -> np.ndarray:
    """Per-pixel MSE (N, K) of uint8 frames against uint8 truth, both (N, K, S, S, 3)."""
    return mse_per_frame(frames, truth).view(truth.shape[:2]).numpy()


@torch.no_grad()
def decoded(model: TEM, z: torch.Tensor) -> torch.Tensor:
    """uint8 frames (N, K, S, S, 3) of latents (N, K, d)."""
    s = model.frame_size
    return to_uint8(model.decode(z.flatten(0, 1))).view(*z.shape[:2], s, s, 3)


@torch.no_grad()
def carried(pred: PosePredictor, start: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """The poses (N, K, 3) m reaches from ``start`` (N, 3) along ``actions`` (N, K)."""
    out, pose = [], start
    for k in range(actions.shape[1]):
        pose = pred.moved(pose, actions[:, k])
        out.append(pose)
    return torch.stack(out, dim=1)


@torch.no_grad()
def rendered(pred: PosePredictor, poses: torch.Tensor, d: int) -> torch.Tensor:
    """r of poses (N, K, 3): latents (N, K, d)."""
    return pred.rendered(poses.flatten(0, 1)).view(*poses.shape[:2], d)


@torch.no_grad()
def path_error(pred: PosePredictor, path: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """The search's score of poses (N, C, 3) against the context's queries (N, C, d): its
    latents, or a keyed core's keys (rendered by r_k)."""
    render = pred.rendered_key if pred.keyed else pred.rendered
    r = render(path.flatten(0, 1)).view(*q.shape)
    return (r - q).pow(2).sum(dim=(1, 2))


def ratios(e: np.ndarray, mean: np.ndarray) -> dict[str, float]:
    """A stage's mean error and worst step as ratios to the mean image's, and its mean MSE."""
    curve = e.mean(axis=0) / mean.mean(axis=0)
    return {"mean": float(e.mean() / mean.mean()), "worst_k": float(curve.max()),
            "mse": float(e.mean())}  # fmt: skip


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("protocol")
    ap.add_argument(
        "out", nargs="?", help="a train --out folder with a pose core's tem.safetensors"
    )
    ap.add_argument("--store", help="a run's store: score --env's stored model instead")
    ap.add_argument("--env", default="source")
    ap.add_argument("--hypotheses", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if (args.out is None) == (args.store is None):
        ap.error("give either OUT (a train folder) or --store STORE, not both")
    protocol = load_protocol(args.protocol)
    where = f"{args.store}: {args.env}" if args.store else f"{args.out}/tem.safetensors"
    try:
        if args.store:
            model = HeadStore(args.store).load(args.env)
        else:
            model = checkpoint.load(where, TEM).eval()
    except TemContinualError as exc:  # a missing store, environment or file: one line
        raise SystemExit(f"error: {exc}") from None
    pred = model.core.predictor
    if not isinstance(pred, PosePredictor):
        raise SystemExit(f"{where}: not a pose core ({type(pred).__name__})")
    c = protocol.evaluation.context
    family = EnvironmentFamily(protocol, progress=False)
    test, d_t = family.test(args.env), family.transitions(args.env)
    frames, actions = np.asarray(test.frames), torch.as_tensor(np.asarray(test.actions))
    poses = test.poses.to(torch.float32)
    n, length = frames.shape[:2]
    truth = frames[:, c:]
    ahead = actions[:, c - 1 :]
    t0 = time.perf_counter()
    with torch.no_grad():
        x = to_float(torch.as_tensor(frames).flatten(0, 1))
        z = torch.cat([model.encode(x[i : i + 256]) for i in range(0, len(x), 256)])
        z = z.view(n, length, -1)
        keys = model.localiser_keys(x)  # a keyed core localises by these (None: by z)
        keys = keys.view(n, length, -1) if keys is not None else None
    mean = errors(torch.as_tensor(MeanImage(d_t.obs).predict(frames[:, 0], ahead.numpy())), truth)
    d = z.shape[-1]
    from_truth = carried(pred, poses[:, c - 1], ahead)  # m from the true pose, no localising
    stages = {
        "reconstruction": errors(decoded(model, z[:, c:]), truth),
        "render": errors(decoded(model, rendered(pred, poses[:, c:], d)), truth),
        "move": errors(decoded(model, rendered(pred, from_truth, d)), truth),
    }
    context_frames = torch.as_tensor(frames[:, :c])
    past = actions[:, : c - 1]
    kept = pred.hypotheses
    try:
        for h in args.hypotheses:
            pred.hypotheses = h
            with torch.no_grad():
                out = model.rollout(to_float(context_frames), ahead, "latent", past)
            stages[f"localised_h{h}"] = errors(to_uint8(out), truth)
    finally:
        pred.hypotheses = kept
    with torch.no_grad():
        q = z[:, :c] if keys is None else keys[:, :c]
        chosen = pred.localise_path(z[:, :c], past, None if keys is None else q)
        true_score = path_error(pred, poses[:, :c], q)
        chosen_score = path_error(pred, chosen, q)
    off_position = (chosen[:, -1, :2] - poses[:, c - 1, :2]).norm(dim=1)
    off_heading = wrap_degrees(chosen[:, -1, 2] - poses[:, c - 1, 2]).abs()
    seconds = time.perf_counter() - t0
    print(f"{args.env}: {n} test trajectories, {truth.shape[1]} steps after {c} context frames")
    print(f"{'stage':<16} {'/ mean image':>12} {'worst k':>8}")
    figures: dict[str, Any] = {}
    for name, e in stages.items():
        figures[name] = ratios(e, mean)
        print(f"{name:<16} {figures[name]['mean']:>12.3f} {figures[name]['worst_k']:>8.3f}")
    print("per context: the single best localisation's pose off by (units, degrees), true-path /")
    print(f"chosen-path score, error with H = {args.hypotheses[0]} / mean image")
    single = stages[f"localised_h{args.hypotheses[0]}"]
    lost = []
    for i in range(n):
        ratio = float(single[i].mean() / mean[i].mean())
        off = f"{float(off_position[i]):8.1f} {float(off_heading[i]):6.1f}"
        scores = f"{float(true_score[i]):8.1f} / {float(chosen_score[i]):8.1f}"
        print(f"{i:3d} {off} {scores} {ratio:6.2f}")
        lost.append(bool(off_position[i] > 50 or off_heading[i] > 45))
    wrong_preferred = sum(
        1 for i in range(n) if lost[i] and float(true_score[i]) > float(chosen_score[i])
    )
    result = {
        "benchmark": "pose_error_budget",
        "protocol": args.protocol,
        "out": args.out,
        "store": args.store,
        "env": args.env,
        "trajectories": n,
        "context": c,
        "stages": figures,
        "lost": int(sum(lost)),
        "lost_where_the_wrong_path_scores_better": wrong_preferred,
        "seconds": round(seconds, 1),
    }
    print(
        f"lost (over 50 units or 45 degrees off): {sum(lost)} of {n}; the wrong path scores "
        f"better than the true one in {wrong_preferred} of them"
    )
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
