"""The exploring policy that collects the datasets, and how much of the maze it covers.

The paper samples its data with an exploring A3C agent that covers the whole maze. Here the
exploration comes from the scenario itself and a simple persistent random policy:

* every episode starts from the scenario's random spawn (``my_way_home``: one of 17 spots and a
  random angle per engine seed) and lasts ``explore.episode_steps`` steps;
* the current action is kept for a geometric number of steps (mean ``explore.persistence``);
  a new action is forward with probability ``explore.forward_bias``, else a turn left or right;
* it does not walk into walls: when the way ahead (three rays, the body's centre and sides, on
  the map's blocking lines) is clear for less than half a free forward step plus the player's
  radius, a forward action becomes a turn, kept in one random direction until the way is clear,
  then forward again. Without this, ~70% of forward steps in ``my_way_home`` hit a wall and
  their next frame is nearly the same frame.

:func:`coverage` reports the share of reachable map cells that a set of poses visited. Cells
are squares of ``cell`` map units; a cell is reachable if any point of it at 4-unit spacing
lies inside a sector and at least 16 units (the player's radius) from every blocking wall.
"""

from __future__ import annotations

import functools
import json
import math

import numpy as np

from tem_continual.envs import FORWARD, TURN_LEFT, TURN_RIGHT, MapGeometry, map_geometry
from tem_continual.envs.vizdoom import FRICTION, MAX_UNITS, THRUST_PER_UNIT
from tem_continual.protocol import ExploreConfig

__all__ = [
    "POLICY_NAME",
    "ExplorePolicy",
    "clear_distance",
    "coverage",
    "describe_policy",
    "free_forward_distance",
    "reachable_cells",
]

POLICY_NAME = "persistent-random-avoid-walls-v1"
_PLAYER_RADIUS = 16.0
_SAMPLE_SPACING = 4.0
_CLEAR_SHARE = 0.5  # forward only if clear for this share of a free step (+ the radius)


def free_forward_distance(frame_skip: int) -> float:
    """Distance (map units) a forward step covers in open space: thrust, then brake to rest."""
    v = 0.0
    moved = 0.0
    thrust = MAX_UNITS * THRUST_PER_UNIT
    for _ in range(frame_skip):
        moved += v + thrust
        v = (v + thrust) * FRICTION
    while v > 1.0 / 16.0:
        b = min(v, thrust)
        moved += v - b
        v = (v - b) * FRICTION
    return moved + v


def clear_distance(geom: MapGeometry, x: float, y: float, angle: float) -> float:
    """How far the player can go straight ahead before a blocking wall (three rays: the centre
    and both sides of its 32-unit-wide body); ``inf`` if nothing is hit."""
    x1, y1, x2, y2 = geom.lines[geom.blocking].T
    th = math.radians(angle)
    dx, dy = math.cos(th), math.sin(th)
    ex, ey = x2 - x1, y2 - y1
    den = dx * ey - dy * ex
    ok = np.abs(den) > 1e-9
    den = np.where(ok, den, 1.0)
    offsets = np.array([[-_PLAYER_RADIUS], [0.0], [_PLAYER_RADIUS]])
    rx = (x1 - x) + dy * offsets  # line start relative to each ray's origin, (3, L)
    ry = (y1 - y) - dx * offsets
    t = (rx * ey - ry * ex) / den
    u = (rx * dy - ry * dx) / den
    hit = ok & (t >= 0.0) & (u >= 0.0) & (u <= 1.0)
    return float(np.where(hit, t, np.inf).min())


class ExplorePolicy:
    """Persistent random actions that turn away from walls; deterministic given its seed.

    ``act(info)`` takes the info of the latest observation (``info["pose"]``) and returns the
    next action. Call ``reset()`` at the start of each episode. The random stream draws the
    same numbers every step, whatever happens, so it depends only on the seed.
    """

    def __init__(
        self,
        config: ExploreConfig,
        seed: int | np.random.SeedSequence,
        frame_skip: int,
        geometry: MapGeometry | None = None,
    ):
        self.config = config
        self.rng = np.random.default_rng(seed)
        self.geometry = geometry
        self._needed = _CLEAR_SHARE * free_forward_distance(frame_skip) + _PLAYER_RADIUS
        self._action = FORWARD
        self._avoiding: int | None = None

    def reset(self) -> None:
        self._action = self._draw()
        self._avoiding = None

    def describe(self) -> str:
        """JSON naming the policy and its settings (stored as dataset provenance)."""
        return describe_policy(self.config)

    def _draw(self) -> int:
        if self.rng.random() < self.config.forward_bias:
            return FORWARD
        return TURN_LEFT if self.rng.random() < 0.5 else TURN_RIGHT

    def act(self, info: dict) -> int:
        switch = self.rng.random() < 1.0 / self.config.persistence
        forward = self.rng.random() < self.config.forward_bias
        turn = TURN_LEFT if self.rng.random() < 0.5 else TURN_RIGHT
        if switch:
            self._action = FORWARD if forward else turn
        pose = info.get("pose")
        if self.geometry is None or pose is None:
            return self._action
        clear = clear_distance(self.geometry, *pose) >= self._needed
        if self._action == FORWARD and not clear:
            # turn away from the wall, in the direction first drawn; a persistence switch to
            # the other turn is kept as it is (a wall is then left the other way round). Every
            # cached dataset and measured result was collected with this exact policy, so it
            # is not changed silently: describe_policy() names it in each file's provenance.
            self._avoiding = self._avoiding or turn
            self._action = self._avoiding
        elif self._avoiding is not None and clear:
            self._action = FORWARD
            self._avoiding = None
        return self._action


def describe_policy(config: ExploreConfig) -> str:
    """JSON naming the policy and its settings (stored as dataset provenance)."""
    return json.dumps(
        {
            "name": POLICY_NAME,
            "persistence": config.persistence,
            "forward_bias": config.forward_bias,
            "episode_steps": config.episode_steps,
            "clear_share": _CLEAR_SHARE,
        },
        sort_keys=True,
    )


@functools.lru_cache(maxsize=16)
def _reachable(scenario: str, cell: float) -> tuple[float, float, frozenset[tuple[int, int]]]:
    geom = map_geometry(scenario)
    x0, y0, x1, y1 = geom.bounds
    xs = np.arange(x0 + _SAMPLE_SPACING / 2, x1, _SAMPLE_SPACING)
    ys = np.arange(y0 + _SAMPLE_SPACING / 2, y1, _SAMPLE_SPACING)
    gx, gy = np.meshgrid(xs, ys)
    px, py = gx.ravel(), gy.ravel()
    keep = geom.sector_at(px, py) >= 0
    px, py = px[keep], py[keep]
    keep = geom.wall_distance(px, py) >= _PLAYER_RADIUS
    px, py = px[keep], py[keep]
    cells = frozenset(
        zip(
            np.floor(px / cell).astype(int).tolist(),
            np.floor(py / cell).astype(int).tolist(),
            strict=True,
        )
    )
    return x0, y0, cells


def reachable_cells(scenario: str, cell: float = 32.0) -> frozenset[tuple[int, int]]:
    """Grid cells ``(floor(x / cell), floor(y / cell))`` where the player can stand."""
    return _reachable(scenario, float(cell))[2]


def coverage(scenario: str, poses: np.ndarray, cell: float = 32.0) -> float:
    """Share of the scenario's reachable cells that contain at least one of ``poses`` (x, y)."""
    cells = reachable_cells(scenario, cell)
    p = np.asarray(poses, dtype=np.float64).reshape(-1, np.shape(poses)[-1])
    visited = set(
        zip(
            np.floor(p[:, 0] / cell).astype(int).tolist(),
            np.floor(p[:, 1] / cell).astype(int).tolist(),
            strict=True,
        )
    )
    return len(visited & cells) / max(1, len(cells))
