"""The pose oracle: how well could a perfect state tracker do through this abstractor?

Issue 11's source cores fall to the mean training image by k = 10-15 (docs/results.md section
9). Two things could be missing: knowing where the agent is after k steps (state estimation,
dynamics), or drawing what it sees from there (rendering a maze learnt from D_T). This
benchmark removes the first: a network is handed the TRUE pose (x, y, heading) of every frame
and trained to give that frame's latent (the abstractor's posterior mean) on D_T; on the test
trajectories it decodes the latent of each true pose, so no error compounds. Its error on the
scored frames is what any model that tracked the pose exactly, and rendered the way this
network can from 5000 frames, would get. Near the VAE ceiling: the pose is what is missing.
Near the mean image: rendering a new view of the maze from this data is.

    python benchmarks/pose_oracle.py protocols/quick-markov.yaml --abstractors OUT/abstractors

``--abstractors`` is a folder of ``benchmarks/source_quality.py``'s phase-I abstractors
(``T<n>-s<seed>.safetensors``), so the frames and the latents are those of its ablation; the
scored frames are its test frames (``--test`` trajectories, ``--horizon`` steps after
``--align`` - 1 context steps) and the same cuts of D_T that ``--score-train`` uses. The pose
is fed as Fourier features (``--frequencies``) of x and y scaled to D_T's range, and the
heading's sine and cosine. Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
import source_quality as sq

from tem_continual.evaluation.metrics import MeanImage, frame_scores, k_step_errors
from tem_continual.family import EnvironmentFamily
from tem_continual.models.base import to_uint8
from tem_continual.models.pose import PoseFeatures, pose_mlp
from tem_continual.protocol import load_protocol
from tem_continual.seeds import seed_torch
from tem_continual.training.loop import train
from tem_continual.training.phases import encode_frames


def oracle(features: PoseFeatures, width: int, latent_dim: int) -> nn.Module:
    return nn.Sequential(features, pose_mlp(features.size, width, latent_dim))


@torch.no_grad()
def decode_poses(model: Any, net: nn.Module, poses: np.ndarray) -> np.ndarray:
    """Frames (uint8) decoded from the latents the oracle gives for poses (N, K, 3)."""
    flat = torch.as_tensor(poses.reshape(-1, 3), dtype=torch.float32)
    frames = [to_uint8(model.decode(net(flat[i : i + 256]))) for i in range(0, len(flat), 256)]
    return torch.cat(frames).numpy().reshape(*poses.shape[:2], *frames[0].shape[1:])


def scores_on(pred: np.ndarray, truth: np.ndarray) -> dict[str, Any]:
    s = frame_scores(pred, truth)
    n, k = truth.shape[:2]
    out = {name: [float(v) for v in t.view(n, k).mean(dim=0)] for name, t in s.items()}
    out["mean_mse"] = float(np.mean(out["mse"]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("protocol")
    ap.add_argument("--abstractors", required=True, help="source_quality.py's abstractors/")
    ap.add_argument("--transitions", type=int, default=5000)
    ap.add_argument("--seeds", type=lambda s: [int(v) for v in s.split(",") if v], default=[0])
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--align", type=int, default=16)
    ap.add_argument("--test", type=int, default=20)
    ap.add_argument("--updates", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--frequencies", type=int, default=6)
    ap.add_argument("--lr", type=float, default=0.002)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    if args.updates < 1 or args.width < 1 or args.frequencies < 0:
        ap.error("--updates and --width take a positive number, --frequencies 0 or more")
    torch.set_num_threads(args.threads)
    started = time.perf_counter()
    ns = argparse.Namespace(horizon=args.horizon, test=args.test, align=args.align, device="cpu")
    p = sq.derived_protocol(load_protocol(args.protocol), ns)
    family = EnvironmentFamily(p)
    test = family.test(p.source.name)
    start = args.align  # o_1 of the longest context: the frames every ablation row scores
    truth = np.asarray(test.frames)[:, start : start + args.horizon]
    poses = np.asarray(test.poses)[:, start : start + args.horizon]
    base_f, base_a = sq.aligned(np.asarray(test.frames), np.asarray(test.actions), 1, args.align)
    data = family.transitions(p.source.name, args.transitions)
    length = args.horizon + args.align - 1
    cut_frames, _ = sq.train_trajectories(data, args.test, length)
    cuts = sq.train_cuts(data, args.test, length)
    # a transition records the pose of its first frame, so a cut's last frame has none: the
    # cuts are scored on frames align .. length - 1 (one fewer than the test's)
    cut_poses = cuts.poses.numpy().reshape(args.test, length, 3)[:, args.align :]
    cut_truth = cut_frames[:, args.align : length]
    mean_image = MeanImage(data.obs)
    refs = {
        "test": k_step_errors(mean_image, base_f, base_a)["mean_mse"],
        "cuts": scores_on(np.broadcast_to(mean_image.image, cut_truth.shape).copy(), cut_truth)[
            "mean_mse"
        ],
    }
    rows = []
    for seed in args.seeds:
        path = Path(args.abstractors) / f"T{args.transitions}-s{seed}.safetensors"
        if not path.exists():
            raise SystemExit(f"{path}: no abstractor (run source_quality.py for this seed)")
        model, _ = sq.abstractor(  # loads the kept file (images=0: it never trains here)
            p, family, args.transitions, seed, path.parent.parent, 0, torch.device("cpu")
        )
        target = encode_frames(model, data.obs)  # posterior means, as phase II's latents
        pose = data.poses.to(torch.float32)
        seed_torch(seed)
        features = PoseFeatures(args.frequencies)  # the pose core's features
        features.set_box(pose)
        net = oracle(features, args.width, target.shape[1])

        def loss_fn(idx: torch.Tensor, net=net, pose=pose, target=target):
            err = (net(pose[idx]) - target[idx]).pow(2).sum(dim=1).mean()
            return err, {}

        t = time.perf_counter()
        epochs = max(1, round(args.updates * args.batch / len(pose)))  # about --updates
        train(
            loss_fn, list(net.parameters()), len(pose), epochs=epochs, batch_size=args.batch,
            lr=args.lr, seed=seed, progress=False, desc="pose oracle", model=net,
        )  # fmt: skip
        train_s = time.perf_counter() - t
        net.eval()
        recon = sq.reconstruction(model, base_f)
        got_test = scores_on(decode_poses(model, net, poses), truth)
        got_cuts = scores_on(decode_poses(model, net, cut_poses), cut_truth)
        row = {
            "seed": seed,
            "train_s": round(train_s, 1),
            "test_mean_mse": got_test["mean_mse"],
            "test_over_mean_image": got_test["mean_mse"] / refs["test"],
            "cuts_mean_mse": got_cuts["mean_mse"],
            "cuts_over_mean_image": got_cuts["mean_mse"] / refs["cuts"],
            "ceiling_over_mean_image": float(np.mean(recon["mse"])) / refs["test"],
            "test_psnr": float(np.mean(got_test["psnr"])),
        }
        rows.append(row)
        print(
            f"seed {seed}: pose oracle {row['test_mean_mse']:.5f} on the test "
            f"({row['test_over_mean_image']:.3f} of the mean image; VAE ceiling "
            f"{row['ceiling_over_mean_image']:.3f}), {row['cuts_mean_mse']:.5f} on D_T's cuts "
            f"({row['cuts_over_mean_image']:.3f}); {train_s:.0f} s",
            flush=True,
        )

    def pm(key: str) -> list[float]:
        v = np.array([r[key] for r in rows])
        return [round(float(v.mean()), 4), round(float(v.std(ddof=1)) if len(v) > 1 else 0.0, 4)]

    print(
        json.dumps(
            {
                "benchmark": "pose_oracle",
                "seeds": args.seeds,
                "test_over_mean_image": pm("test_over_mean_image"),
                "cuts_over_mean_image": pm("cuts_over_mean_image"),
                "ceiling_over_mean_image": pm("ceiling_over_mean_image"),
                "mean_image_mse": refs,
                "rows": rows,
                "seconds": round(time.perf_counter() - started, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
