"""The family picture (the paper's Fig. 7): each environment's map from above, its first
observation and a few frames of one action sequence shared by all (same poses, other looks).

``tem-continual envs show`` draws it. Maps are drawn from the UDMF geometry with walls and floors
in their textures' mean colours, shaded by sector light; the shared path is drawn in red.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from tem_continual.errors import TemContinualError
from tem_continual.protocol import EnvSpec, Protocol

__all__ = ["draw_family"]


def _open_view_seed(spec: EnvSpec, first: int, tries: int = 32) -> int:
    """The seed in ``first .. first + tries - 1`` whose spawn looks furthest down the maze."""
    from tem_continual.data.explore import clear_distance
    from tem_continual.envs import make_env, map_geometry

    geom = map_geometry(spec.scenario)
    env = make_env(spec)
    try:
        best, best_seed = -1.0, first
        for s in range(first, min(first + tries, 2**31)):
            _, info = env.reset(seed=s)
            d = min(clear_distance(geom, *info["pose"]), 4096.0)
            if d > best:
                best, best_seed = d, s
    finally:
        env.close()
    return best_seed


def _shared_sequence(proto: Protocol, steps: int, seed: int) -> tuple[list[int], np.ndarray]:
    """One exploring trajectory in the source: its start seed and actions."""
    from tem_continual.data import collect_trajectories

    traj = collect_trajectories(proto.source, 1, steps, seed, proto.data.explore, progress=False)
    return traj.seeds, traj.actions.numpy()


def _first_frame(spec: EnvSpec, seed: int) -> np.ndarray:
    from tem_continual.envs import VizdoomEnv

    env = VizdoomEnv(spec, render_mode="rgb_array")
    try:
        env.reset(seed=seed)
        frame = env.render()
    finally:
        env.close()
    assert frame is not None
    return frame


def _draw_map(ax: Any, spec: EnvSpec, poses: np.ndarray) -> None:
    from tem_continual.envs import map_geometry, texture_colours

    geom = map_geometry(spec.scenario, spec.appearance)
    x0, y0, x1, y1 = geom.bounds
    step = 8.0
    xs = np.arange(x0 + step / 2, x1, step)
    ys = np.arange(y0 + step / 2, y1, step)
    gx, gy = np.meshgrid(xs, ys)
    sector = geom.sector_at(gx.ravel(), gy.ravel()).reshape(gx.shape)
    names = sorted({*geom.sector_floors, *(t for t in geom.line_textures if t)})
    colours = texture_colours(names)
    lights = np.asarray(geom.sector_lights, dtype=np.float64)
    shade = np.clip(lights / 192.0, 0.15, 1.3)
    image = np.ones((*sector.shape, 3))
    for s in range(len(geom.sector_floors)):
        mask = sector == s
        image[mask] = np.clip(np.asarray(colours[geom.sector_floors[s]]) * shade[s], 0, 1)
    ax.imshow(image, origin="lower", extent=(x0, x1, y0, y1), interpolation="nearest")
    for i, (ax1, ay1, ax2, ay2) in enumerate(geom.lines):
        if geom.blocking[i]:
            s = geom.front_sector[i]
            light = shade[s] if 0 <= s < len(shade) else 1.0
            c = np.clip(
                np.asarray(colours.get(geom.line_textures[i], (0.5, 0.5, 0.5))) * light, 0, 1
            )
            ax.plot([ax1, ax2], [ay1, ay2], color=c, lw=3.2, solid_capstyle="round")
            ax.plot([ax1, ax2], [ay1, ay2], color="black", lw=0.4)
    ax.plot(poses[:, 0], poses[:, 1], color="white", lw=1.6)
    ax.plot(poses[:, 0], poses[:, 1], color="red", lw=0.8)
    x, y, a = poses[0]
    th = np.radians(a)
    ax.annotate(
        "",
        xy=(x + 40 * np.cos(th), y + 40 * np.sin(th)),
        xytext=(x, y),
        arrowprops={"arrowstyle": "->", "color": "red", "lw": 1.5},
    )
    ax.set_xlim(x0 - 16, x1 + 16)
    ax.set_ylim(y0 - 16, y1 + 16)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def draw_family(
    proto: Protocol,
    out: Path,
    steps: int = 10,
    frames: int = 5,
    seed: int | None = None,
    looks: int = 4,
) -> Path:
    """Write the family picture: one row per environment (map, first observation, frames),
    then up to ``looks`` of the source's drawn family looks and of the unseen looks."""
    from matplotlib.figure import Figure

    from tem_continual.data import replay
    from tem_continual.envs import ACTIONS

    if seed is None:
        seed = _open_view_seed(proto.source, proto.seed)
    seeds, actions = _shared_sequence(proto, steps, seed)
    shown = sorted({round(float(t)) for t in np.linspace(1, steps, frames)})
    from tem_continual.family import family_looks, unseen_looks

    specs = [*proto.sequence, *family_looks(proto)[:looks], *unseen_looks(proto)[:looks]]
    rows = len(specs)
    cols = 2 + len(shown)
    fig = Figure(figsize=(2.1 * cols + 1.5, 2.2 * rows + 0.6))
    widths = [2.2, 1.9] + [1.0] * len(shown)
    grid = fig.add_gridspec(rows, cols, width_ratios=widths, wspace=0.06, hspace=0.16)
    for r, spec in enumerate(specs):
        traj = replay(spec, seeds, actions)
        poses = traj.poses[0].numpy()
        ax = fig.add_subplot(grid[r, 0])
        _draw_map(ax, spec, poses)
        label = spec.name + ("  (source)" if r == 0 else "")
        if spec.appearance.light is not None:
            label += f"\nlight {spec.appearance.light}"
        ax.set_ylabel(label, fontsize=9)
        ax = fig.add_subplot(grid[r, 1])
        ax.imshow(_first_frame(spec, seeds[0]))
        ax.set_xticks([])
        ax.set_yticks([])
        if r == 0:
            ax.set_title("first observation", fontsize=9)
        for c, t in enumerate(shown):
            ax = fig.add_subplot(grid[r, 2 + c])
            ax.imshow(traj.frames[0, t].numpy(), interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"t={t}: {ACTIONS[int(actions[0, t - 1])]}", fontsize=8)
    fig.suptitle(
        f"{proto.name}: {rows} environments of {proto.scenario}, one shared action sequence "
        f"(seed {seeds[0]}; map: walls and floors in their texture colours, path in red)",
        fontsize=10,
    )
    out = Path(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=110, bbox_inches="tight")
    except OSError as exc:
        raise TemContinualError(f"cannot write {out}: {exc}") from exc
    return out
