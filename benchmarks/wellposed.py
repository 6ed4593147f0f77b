"""Is one-step prediction well posed? Motion statistics of three ways to step ViZDoom.

* ``held``: Doom's own keys (MOVE_FORWARD, TURN_LEFT, TURN_RIGHT) held for ``frame_skip`` tics,
  the usual ViZDoom setup. Turning accelerates and forward motion carries momentum.
* ``held+idle``: the same, then idle tics until the velocity reads exactly 0 (the slow fix).
* ``braked``: this library's environment (delta buttons: exact one-tic turns, forward thrust
  then active braking to rest).

A uniformly random action is taken at every step (so every previous action is well sampled),
in episodes of ``--episode-steps`` from seeds 0, 1, ... For each method it reports, grouped by
the previous action: the spread (std) of the forward displacement over forward steps whose
path stays clear of walls (so collisions do not add spread), the spread of the angle turned,
the distance moved during turns, the share of observations taken at zero velocity, the tics
and wall time per step, and the copy-last-frame MSE per action (per-pixel, [0, 1], S x S).
Ends with one JSON line.

    python benchmarks/wellposed.py [--steps 3000] [--frame-skip 6]
"""

from __future__ import annotations

import argparse
import json
import time

import cv2
import numpy as np
import vizdoom as vzd

from tem_continual.envs import make_env, map_geometry
from tem_continual.envs.vizdoom import _start_game
from tem_continual.protocol import EnvSpec

_CLEAR = 24.0  # clear of walls: beyond the player's 16-unit square box (16 * sqrt 2 = 22.6)


def _clear(geom, p0, p1) -> bool:
    t = np.linspace(0.0, 1.0, 9)
    xs = p0[0] + t * (p1[0] - p0[0])
    ys = p0[1] + t * (p1[1] - p0[1])
    return bool(geom.wall_distance(xs, ys).min() > _CLEAR)


def _angle_delta(a0: float, a1: float) -> float:
    return (a1 - a0 + 180.0) % 360.0 - 180.0


def run_braked(spec: EnvSpec, steps: int, episode_steps: int) -> tuple[list[dict], float]:
    env = make_env(spec, max_episode_steps=None)
    rows = []
    t0 = time.perf_counter()
    episode = 0
    while len(rows) < steps:
        rng = np.random.default_rng(episode)
        obs, info = env.reset(seed=episode)
        prev = -1
        for _ in range(episode_steps):
            a = int(rng.integers(3))
            obs2, _, term, _, info2 = env.step(a)
            if term:
                break
            rows.append(
                _row(
                    prev,
                    a,
                    info["pose"],
                    info2["pose"],
                    info2["velocity"],
                    info2["tics"],
                    obs,
                    obs2,
                    info2.get("idle_tics", 0),
                )
            )
            obs, info, prev = obs2, info2, a
        episode += 1
    wall = time.perf_counter() - t0
    env.close()
    return rows[:steps], wall


def run_held(spec: EnvSpec, steps: int, episode_steps: int, idle: bool) -> tuple[list[dict], float]:
    buttons = (vzd.Button.MOVE_FORWARD, vzd.Button.TURN_LEFT, vzd.Button.TURN_RIGHT)
    game, folder = _start_game(spec, buttons=buttons)
    size = spec.frame_size
    keys = ([1, 0, 0], [0, 1, 0], [0, 0, 1])

    def observe():
        s = game.get_state()
        frame = cv2.resize(s.screen_buffer, (size, size), interpolation=cv2.INTER_AREA)
        v = s.game_variables
        return frame, (v[0], v[1], v[2]), (v[3], v[4])

    rows = []
    t0 = time.perf_counter()
    episode = 0
    while len(rows) < steps:
        rng = np.random.default_rng(episode)
        game.set_seed(episode)
        game.new_episode()
        obs, pose, _ = observe()
        prev = -1
        for _ in range(episode_steps):
            a = int(rng.integers(3))
            game.make_action(keys[a], spec.frame_skip)
            tics = spec.frame_skip
            if idle:
                while not game.is_episode_finished():
                    v = game.get_state().game_variables
                    if v[3] == 0.0 and v[4] == 0.0:
                        break
                    game.make_action([0, 0, 0], 1)
                    tics += 1
            if game.is_episode_finished():
                break
            obs2, pose2, vel2 = observe()
            rows.append(_row(prev, a, pose, pose2, vel2, tics, obs, obs2))
            obs, pose, prev = obs2, pose2, a
        episode += 1
    wall = time.perf_counter() - t0
    from tem_continual.envs.vizdoom import _close_game

    _close_game(game, folder)
    return rows[:steps], wall


def _row(prev, a, p0, p1, vel, tics, obs, obs2, idle=0) -> dict:
    d = float(np.hypot(p1[0] - p0[0], p1[1] - p0[1]))
    mse = float(((obs.astype(np.float32) - obs2.astype(np.float32)) / 255.0).__pow__(2).mean())
    return {
        "prev": prev,
        "action": a,
        "p0": p0,
        "p1": p1,
        "disp": d,
        "turn": _angle_delta(p0[2], p1[2]),
        "at_rest": vel[0] == 0.0 and vel[1] == 0.0,
        "tics": tics,
        "idle": idle,
        "mse": mse,
    }


def summarise(rows: list[dict], wall: float, geom) -> dict:
    names = {-1: "start", 0: "forward", 1: "left", 2: "right"}
    out: dict = {
        "steps_per_s": len(rows) / wall,
        "tics_per_step": float(np.mean([r["tics"] for r in rows])),
        "tics_per_forward_step": float(np.mean([r["tics"] for r in rows if r["action"] == 0])),
        "max_tics": int(max(r["tics"] for r in rows)),
        "idle_fallback_share": float(np.mean([r["idle"] > 0 for r in rows])),
        "at_rest": float(np.mean([r["at_rest"] for r in rows])),
        "copy_last_mse": {
            names[a]: float(np.mean([r["mse"] for r in rows if r["action"] == a]))
            for a in (0, 1, 2)
        },
        "forward_clear": {},
        "turn_left": {},
    }
    for prev in (0, 1, 2):
        fw = [
            r["disp"]
            for r in rows
            if r["action"] == 0 and r["prev"] == prev and _clear(geom, r["p0"], r["p1"])
        ]
        tl = [r for r in rows if r["action"] == 1 and r["prev"] == prev]
        out["forward_clear"][names[prev]] = {
            "n": len(fw),
            "mean": float(np.mean(fw)) if fw else float("nan"),
            "std": float(np.std(fw)) if fw else float("nan"),
        }
        out["turn_left"][names[prev]] = {
            "n": len(tl),
            "angle_mean": float(np.mean([r["turn"] for r in tl])) if tl else float("nan"),
            "angle_std": float(np.std([r["turn"] for r in tl])) if tl else float("nan"),
            "moved_mean": float(np.mean([r["disp"] for r in tl])) if tl else float("nan"),
        }
    fw_all = [r["disp"] for r in rows if r["action"] == 0 and _clear(geom, r["p0"], r["p1"])]
    out["forward_clear_std_all"] = float(np.std(fw_all)) if fw_all else float("nan")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--episode-steps", type=int, default=100)
    ap.add_argument("--frame-skip", type=int, default=6)
    ap.add_argument("--turn-degrees", type=float, default=30.0)
    ap.add_argument("--frame-size", type=int, default=64)
    ap.add_argument("--methods", default="held,held+idle,braked")
    args = ap.parse_args()
    spec = EnvSpec(
        name="source",
        frame_skip=args.frame_skip,
        turn_degrees=args.turn_degrees,
        frame_size=args.frame_size,
    )
    geom = map_geometry(spec.scenario)
    result = {"frame_skip": args.frame_skip, "turn_degrees": args.turn_degrees}
    for method in args.methods.split(","):
        if method == "braked":
            rows, wall = run_braked(spec, args.steps, args.episode_steps)
        elif method in ("held", "held+idle"):
            rows, wall = run_held(spec, args.steps, args.episode_steps, idle=method != "held")
        else:
            raise SystemExit(f"unknown method {method!r}")
        s = summarise(rows, wall, geom)
        result[method] = s
        print(
            f"== {method}: {s['steps_per_s']:.0f} steps/s, {s['tics_per_step']:.2f} tics/step, "
            f"at rest {100 * s['at_rest']:.1f}% of observations; forward steps take "
            f"{s['tics_per_forward_step']:.2f} tics (max {s['max_tics']}); idle fallback in "
            f"{100 * s['idle_fallback_share']:.2f}% of steps"
        )
        for prev, f in s["forward_clear"].items():
            print(
                f"   forward after {prev:7s}: clear-path displacement {f['mean']:6.2f} "
                f"+- {f['std']:.3f} (n={f['n']})"
            )
        for prev, t in s["turn_left"].items():
            print(
                f"   turn left after {prev:7s}: {t['angle_mean']:7.3f} +- {t['angle_std']:.3f} "
                f"deg, moved {t['moved_mean']:.2f} (n={t['n']})"
            )
        print(
            "   copy-last MSE: " + ", ".join(f"{k} {v:.4f}" for k, v in s["copy_last_mse"].items())
        )
    print(json.dumps(result))


if __name__ == "__main__":
    main()
