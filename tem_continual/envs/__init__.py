"""The environment family: ViZDoom scenarios with appearance variants, as Gymnasium envs.

``make_env(spec, seed)`` is the one entry point the rest of the library uses; it returns a
``gymnasium.Env`` with ``Box(0, 255, (S, S, 3), uint8)`` observations and ``Discrete(3)``
actions (:data:`ACTIONS`: 0 forward, 1 turn left, 2 turn right), ``info["pose"]`` and every
observation taken at rest. See :mod:`tem_continual.envs.vizdoom` and ``docs/environments.md``.
"""

from __future__ import annotations

from tem_continual.envs.colours import texture_colours
from tem_continual.envs.geometry import MapGeometry, map_geometry
from tem_continual.envs.pwad import available_scenarios
from tem_continual.envs.textmap import check_appearance
from tem_continual.envs.vizdoom import ACTIONS, FORWARD, TURN_LEFT, TURN_RIGHT, VizdoomEnv
from tem_continual.protocol import EnvSpec

__all__ = [
    "ACTIONS",
    "FORWARD",
    "TURN_LEFT",
    "TURN_RIGHT",
    "MapGeometry",
    "VizdoomEnv",
    "available_scenarios",
    "check_appearance",
    "make_env",
    "map_geometry",
    "texture_colours",
]


def make_env(
    spec: EnvSpec,
    seed: int | None = None,
    max_episode_steps: int | None = 1000,
    depth: bool = False,
) -> VizdoomEnv:
    """The Gymnasium environment for ``spec``; ``seed`` is the engine seed of the first reset().

    Later ``reset()`` calls without a seed use the previous seed + 1; ``reset(seed=s)`` uses
    ``s``. Raises :class:`~tem_continual.errors.EnvironmentSpecError` for an unknown scenario
    or texture name. ``depth`` renders the depth buffer too (``info["depth"]``).
    """
    return VizdoomEnv(spec, seed=seed, max_episode_steps=max_episode_steps, depth=depth)
