"""Does anything locate a target frame in the source's map? A yardstick for latent alignment.

A pose core localises a target's context by comparing the target head's latents with the
latents of the source's map (D_T). That works only if a target frame's latent lies near the
latents of source frames seen from the same pose. This benchmark asks it directly: each scored
test frame of a target (o_1..o_K) is matched to its nearest source D_T frame, and the matched
frame's recorded pose is compared with the test frame's. Matches are made

- by latent: the target's stored head F_Y(y) against the source head's F_X(x), as the core
  localises;
- by fixed image features, for reference: raw pixels, a blurred grey image standardised per
  frame (a look's overall colour and light removed), and the gradient magnitude of a blurred
  grey image (where the walls, floor and ceiling meet, which a retexture keeps);
- at random (chance);
- and, as a second control, by latent within the target's own look: its test frames against
  its own D_T through its own head (`own look`). A head whose latent locates a frame in its own
  look but not in the source's map is misaligned; one that does neither carries no pose.

For each it prints the median position error (map units; a forward step is about 38) and angle
error (degrees), and the share of frames matched within 50 units and 45 degrees ("found", the
threshold `pose_error_budget.py` calls a context lost beyond). The source's own test frames
come first, matched in their own look: the control that says what the matchers can do when
the look is the same. Ends with one JSON line.

    python benchmarks/cross_look.py PROTOCOL --store STORE [--envs target1,target2] [--map 5000]

``STORE`` is a `tem-continual run` store holding a head for the source and for each env. On a
family core, ``--envs`` may name the family's own looks (``source.look01``: the looks the core
trained on), whose own D_T is the source's replayed in them.
"""

from __future__ import annotations

import argparse
import json
import time

import cv2
import numpy as np
import torch

from tem_continual.device import matmul_gflops
from tem_continual.errors import TemContinualError
from tem_continual.evaluation.alignment import encode_frames
from tem_continual.family import EnvironmentFamily
from tem_continual.models import TEM
from tem_continual.protocol import load_protocol
from tem_continual.store import HeadStore

FOUND_UNITS = 50.0
FOUND_DEGREES = 45.0
FEATURES = ("pixels", "grey", "edges")


def image_features(frames: torch.Tensor, kind: str) -> torch.Tensor:
    """Fixed features (N, F) of uint8 frames (N, S, S, 3); ``kind`` in FEATURES."""
    if kind == "pixels":
        return frames.flatten(1).float() / 255
    out = []
    for f in frames.numpy():
        g = cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2GRAY).astype(np.float32) / 255
        if kind == "grey":
            b = cv2.GaussianBlur(g, (5, 5), 1.5)
            v = (b - b.mean()) / (b.std() + 0.05)
        elif kind == "edges":
            b = cv2.GaussianBlur(g, (7, 7), 2.0)
            m = np.hypot(cv2.Sobel(b, cv2.CV_32F, 1, 0), cv2.Sobel(b, cv2.CV_32F, 0, 1))
            m = cv2.resize(m, (16, 16), interpolation=cv2.INTER_AREA)
            v = m / (np.linalg.norm(m) + 1e-6)
        else:
            raise ValueError(f"image_features: unknown kind {kind!r}; expected one of {FEATURES}")
        out.append(v.ravel())
    return torch.from_numpy(np.stack(out))


def pose_errors(want: torch.Tensor, got: torch.Tensor) -> dict[str, float]:
    """Median position and angle errors, and the share found, of matched poses (N, 3)."""
    position = (want[:, :2] - got[:, :2]).norm(dim=1)
    turn = (want[:, 2] - got[:, 2]).remainder(360.0)
    angle = torch.minimum(turn, 360.0 - turn)
    found = (position <= FOUND_UNITS) & (angle <= FOUND_DEGREES)
    return {
        "position": round(float(position.median()), 1),
        "angle": round(float(angle.median()), 1),
        "found": round(float(found.double().mean()), 3),
    }


def localise(
    source: TEM,
    target: TEM,
    frames: torch.Tensor,
    poses: torch.Tensor,
    map_obs: torch.Tensor,
    map_poses: torch.Tensor,
) -> dict[str, dict[str, float]]:
    """Per matcher: the pose errors of each target frame's nearest source map frame."""
    source.eval()
    target.eval()
    zy, zx = encode_frames(target, frames), encode_frames(source, map_obs)
    matches = {"latent": torch.cdist(zy, zx).argmin(1)}
    for kind in FEATURES:
        fx, fy = image_features(map_obs, kind), image_features(frames, kind)
        matches[kind] = torch.cdist(fy, fx).argmin(1)
    drawn = torch.Generator().manual_seed(0)
    matches["chance"] = torch.randint(0, len(map_obs), (len(frames),), generator=drawn)
    return {name: pose_errors(poses, map_poses[m]) for name, m in matches.items()}


def parse_versions(items: list[str]) -> dict[str, int]:
    """``ENV=V`` options -> {env: version}; a malformed one is a clear error."""
    out: dict[str, int] = {}
    for item in items:
        env, sep, version = item.partition("=")
        if not sep or not env or not (version.isascii() and version.isdigit()) or int(version) < 1:
            raise TemContinualError(f"--version {item!r}: expected ENV=V with V a version >= 1")
        out[env] = int(version)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("protocol")
    ap.add_argument("--store", required=True, help="a `tem-continual run` store")
    ap.add_argument("--envs", default=None, help="comma-separated; default: source and targets")
    ap.add_argument("--map", type=int, default=5000, help="source D_T frames to match against")
    ap.add_argument(
        "--version",
        action="append",
        default=[],
        metavar="ENV=V",
        help="score version V of ENV's head (repeatable); default: each env's newest",
    )
    args = ap.parse_args()
    started = time.perf_counter()
    rate = matmul_gflops()
    try:
        p = load_protocol(args.protocol)
        envs = args.envs.split(",") if args.envs else [s.name for s in p.sequence]
        chosen = parse_versions(args.version)
        store = HeadStore(args.store)
        source_name = p.sequence[0].name
        source = store.load(source_name)
        family = EnvironmentFamily(p, progress=False)
        d_t = family.transitions(source_name)
        count = min(args.map, len(d_t))
        map_obs = torch.as_tensor(d_t.obs)[:count]
        map_poses = torch.as_tensor(d_t.poses, dtype=torch.float64)[:count]
        rows, heads = {}, {}
        for env in envs:
            info = store.show(env, chosen.get(env))
            heads[env] = {"version": info.version, "method": info.provenance.get("method")}
            target = store.load(env, info.version)
            test = family.test(env)
            frames = torch.as_tensor(test.frames)[:, 1:].flatten(0, 1)
            poses = torch.as_tensor(test.poses, dtype=torch.float64)[:, 1:].flatten(0, 1)
            rows[env] = localise(source, target, frames, poses, map_obs, map_poses)
            seen = env in family.look_names  # a family look: its D_T is the replayed one
            own = family.look_transitions(env) if seen else family.transitions(env)
            own_obs = torch.as_tensor(own.obs)[:count]
            own_poses = torch.as_tensor(own.poses, dtype=torch.float64)[:count]
            own_z = encode_frames(target.eval(), own_obs)
            near = torch.cdist(encode_frames(target, frames), own_z).argmin(1)
            rows[env]["own look"] = pose_errors(poses, own_poses[near])
    except TemContinualError as exc:
        raise SystemExit(f"error: {exc}") from None
    names = ["latent", *FEATURES, "chance", "own look"]
    print(f"{p.name}: each test frame's nearest of {count} source D_T frames (own look: its own)")
    print("| env | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for env, row in rows.items():
        cells = [f"{r['position']} u, {r['angle']}°, {r['found']:.0%}" for r in map(row.get, names)]
        print(f"| {env} | " + " | ".join(cells) + " |")
    seconds = round(time.perf_counter() - started, 1)
    print(
        json.dumps(
            {
                "benchmark": "cross_look",
                "protocol": p.name,
                "store": args.store,
                "map": count,
                "found_units": FOUND_UNITS,
                "found_degrees": FOUND_DEGREES,
                "heads": heads,
                "rows": rows,
                "seconds": seconds,
                "matmul_gflops": round(rate, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
