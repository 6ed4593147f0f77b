"""A ViZDoom scenario with an appearance variant, as a Gymnasium environment.

Observations are ``uint8`` RGB frames of shape ``(S, S, 3)``: the engine renders 160x120 with
no HUD, crosshair, weapon, decals, particles, effect sprites, messages or screen flashes, and
the frame is resized to ``S x S`` with ``cv2.INTER_AREA``. Actions (``Discrete(3)``):

* ``0`` forward: thrust forward at full power for ``frame_skip`` tics, then brake to rest;
* ``1`` turn left: turn ``turn_degrees`` counter-clockwise in one tic;
* ``2`` turn right: turn ``turn_degrees`` clockwise in one tic.

**Every observation is taken at rest** (``info["velocity"] == (0.0, 0.0)``), so the next frame
is a function of the pose and the action only. Doom's own keys are not like that: turning
accelerates while a key is held and forward motion carries momentum for ~40 tics after release.
This environment uses ViZDoom's delta buttons instead: a turn is one exact
``TURN_LEFT_RIGHT_DELTA`` tic (the player is at rest, so it moves nothing); a forward step holds
``MOVE_FORWARD_BACKWARD_DELTA`` at its maximum (50 units of 1/32 unit/tic of thrust per tic)
and then brakes: every tic it reads the velocity, converts it to the body frame and applies the
forward/side counter-thrust that cancels it (at most 50 units per axis), until the speed is
below 1/16 unit/tic; then one tic without input, in which Doom zeroes such a speed. If braking
has not reached rest after 16 tics, it falls back to idle tics (friction alone).
See ``docs/environments.md`` and ``benchmarks/wellposed.py`` for the measurements.

``info["pose"]`` is ``(x, y, angle)`` (map units, degrees counter-clockwise from east) from the
game variables. ``reset(seed=s)`` calls ``DoomGame.set_seed(s)`` and starts a new episode, so
the same seed and actions give the same frames, and every appearance variant of one scenario
gives the same poses. ``my_way_home`` picks one of 17 spawn spots and a random angle per seed.

The engine writes ``_vizdoom.ini`` and a ``_vizdoom/`` folder into its working directory; each
environment gives its engine a private temporary folder (the process changes directory there
around ``DoomGame.init()`` under a lock) and removes it on ``close()``.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
import threading
import weakref
from typing import Any, ClassVar

import cv2
import gymnasium as gym
import numpy as np
import vizdoom as vzd

from tem_continual.envs.pwad import freedoom_path, scenario_cfg
from tem_continual.envs.textmap import appearance_wad
from tem_continual.errors import EnvironmentSpecError
from tem_continual.protocol import EnvSpec

__all__ = [
    "ACTIONS",
    "FORWARD",
    "TURN_LEFT",
    "TURN_RIGHT",
    "VizdoomEnv",
]

ACTIONS: tuple[str, ...] = ("forward", "turn_left", "turn_right")
FORWARD, TURN_LEFT, TURN_RIGHT = 0, 1, 2

# Doom's player motion, measured with ViZDoom 1.3.2 (see benchmarks/wellposed.py):
FRICTION = 0.90625  # velocity factor per tic on the ground (0xE800 / 0x10000)
THRUST_PER_UNIT = 1.0 / 32.0  # units/tic of velocity added per unit of a move delta
MAX_UNITS = 50  # move deltas saturate at 50 units (1.5625 units/tic per tic)
STOP_SPEED = 1.0 / 16.0  # speeds below this are zeroed on a tic without move input
_MAX_BRAKES = 16  # braking tics before falling back to idle tics
_MAX_IDLE_TICS = 200

_RESOLUTION = vzd.ScreenResolution.RES_160X120
_VARIABLES = (
    vzd.GameVariable.POSITION_X,
    vzd.GameVariable.POSITION_Y,
    vzd.GameVariable.ANGLE,
    vzd.GameVariable.VELOCITY_X,
    vzd.GameVariable.VELOCITY_Y,
)
_BUTTONS = (
    vzd.Button.TURN_LEFT_RIGHT_DELTA,
    vzd.Button.MOVE_FORWARD_BACKWARD_DELTA,
    vzd.Button.MOVE_LEFT_RIGHT_DELTA,
)
_INIT_LOCK = threading.Lock()


def _close_game(game: vzd.DoomGame, folder: str) -> None:
    try:
        game.close()
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _start_game(
    spec: EnvSpec, buttons: tuple[vzd.Button, ...] = _BUTTONS, depth: bool = False
) -> tuple[vzd.DoomGame, str]:
    """A configured, initialised DoomGame whose engine runs in a private temporary folder.

    ``buttons`` exists for the benchmark that compares against Doom's ordinary held keys;
    ``depth`` turns the engine's depth buffer on (:class:`VizdoomEnv`'s ``depth``).
    """
    cfg = scenario_cfg(spec.scenario)
    wad_path = appearance_wad(spec.scenario, spec.appearance)
    folder = tempfile.mkdtemp(prefix="tem-vizdoom-")
    game = vzd.DoomGame()
    try:
        game.load_config(str(cfg))
        game.set_doom_game_path(str(freedoom_path()))
        game.set_doom_scenario_path(str(wad_path))
        game.set_doom_config_path(os.path.join(folder, "_vizdoom.ini"))
        game.set_window_visible(False)
        game.set_sound_enabled(False)
        game.set_mode(vzd.Mode.PLAYER)
        game.set_screen_resolution(_RESOLUTION)
        game.set_screen_format(vzd.ScreenFormat.RGB24)
        game.set_depth_buffer_enabled(depth)
        game.set_labels_buffer_enabled(False)
        game.set_automap_buffer_enabled(False)
        game.set_render_hud(False)
        game.set_render_minimal_hud(False)
        game.set_render_crosshair(False)
        game.set_render_weapon(False)
        game.set_render_decals(False)
        game.set_render_particles(False)
        game.set_render_effects_sprites(False)
        game.set_render_messages(False)
        game.set_render_screen_flashes(False)
        game.set_render_corpses(False)
        game.set_available_buttons(list(buttons))
        game.set_available_game_variables(list(_VARIABLES))
        game.set_episode_timeout(0)  # no engine timeout: the environment truncates
        with _INIT_LOCK:
            # The engine creates ./_vizdoom/ in its working directory, which it inherits.
            try:
                old = os.getcwd()
            except OSError:
                old = None
            os.chdir(folder)
            try:
                game.init()
            finally:
                if old is not None:
                    os.chdir(old)
    except _start_errors(vzd) as exc:
        _close_game(game, folder)
        raise EnvironmentSpecError(
            f"{spec.name}: ViZDoom failed to start ({type(exc).__name__}: {exc})"
        ) from exc
    except BaseException:
        _close_game(game, folder)
        raise
    return game, folder


def _start_errors(vzd: Any) -> tuple[type[BaseException], ...]:
    """The engine's own exception classes (they share no base class but Exception): a missing
    WAD, a crashed engine or no shared memory is a one-line error, not a traceback."""
    names = (
        "ViZDoomErrorException", "FileDoesNotExistException", "ViZDoomUnexpectedExitException",
        "SharedMemoryException", "MessageQueueException", "ViZDoomIsNotRunningException",
    )  # fmt: skip
    return tuple(getattr(vzd, n) for n in names if hasattr(vzd, n))


class VizdoomEnv(gym.Env):
    """One environment of the family: a scenario (layout, dynamics) plus an appearance.

    ``max_episode_steps`` truncates episodes (``truncated=True``); ``None`` never truncates.
    ``depth=True`` also renders the engine's depth buffer: ``info["depth"]`` is the frame's
    depth (S, S) uint8, resized as the frame is. The pose alone fixes it, whatever the look
    (textures and light move no surface), so it is the geometry a look-invariant key can be
    taught from (``benchmarks/align_probe.py --depth``).
    ``terminated`` is True when the scenario ends the episode (``my_way_home``: the agent
    picked up the armour); the returned observation then repeats the last one.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        spec: EnvSpec,
        seed: int | None = None,
        max_episode_steps: int | None = 1000,
        render_mode: str | None = None,
        depth: bool = False,
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise EnvironmentSpecError(
                f"render_mode: expected 'rgb_array' or None, got {render_mode!r}"
            )
        self.env_spec = spec
        self.render_mode = render_mode
        self.max_episode_steps = max_episode_steps
        size = spec.frame_size
        self.observation_space = gym.spaces.Box(0, 255, (size, size, 3), np.uint8)
        self.action_space = gym.spaces.Discrete(len(ACTIONS))
        self._turn = float(spec.turn_degrees)
        self._skip = int(spec.frame_skip)
        self._next_seed = _check_seed(seed) if seed is not None else None
        self._depth_on = bool(depth)
        self._depth: np.ndarray | None = None
        self._game, self._folder = _start_game(spec, depth=self._depth_on)
        self._finalizer = weakref.finalize(self, _close_game, self._game, self._folder)
        self._vars = np.zeros(len(_VARIABLES))
        self._screen: np.ndarray | None = None
        self._obs: np.ndarray | None = None
        self._steps = 0
        self._idle_tics = 0
        self._episode_seed: int | None = None
        self._done = True

    # -- Gymnasium API -------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode with engine seed ``seed`` (else the next one: previous seed + 1)."""
        if not self._finalizer.alive:
            raise EnvironmentSpecError(f"{self.env_spec.name}: reset() after close()")
        if seed is None:
            seed = self._next_seed
            if seed is None:
                seed = int(np.random.SeedSequence().generate_state(1)[0] >> 1)
        seed = _check_seed(seed)
        super().reset(seed=seed)
        self._next_seed = (seed + 1) % 2**32
        self._episode_seed = seed
        self._game.set_seed(seed)
        self._game.new_episode()
        self._steps = 0
        self._done = False
        tics = self._settle()
        self._observe()
        return self._obs, self._info(tics)  # type: ignore[return-value]

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._done:
            raise EnvironmentSpecError(
                f"{self.env_spec.name}: step() called before reset() or after the episode ended"
            )
        a = int(action)
        if not 0 <= a < len(ACTIONS):
            raise EnvironmentSpecError(
                f"{self.env_spec.name}: action {action!r} is not in 0..{len(ACTIONS) - 1} "
                f"({', '.join(f'{i} {n}' for i, n in enumerate(ACTIONS))})"
            )
        game = self._game
        before = game.get_total_reward()
        if a == FORWARD:
            game.set_action([0.0, float(MAX_UNITS), 0.0])
            game.advance_action(self._skip, True)
            tics = self._skip
        else:
            delta = -self._turn if a == TURN_LEFT else self._turn
            game.set_action([delta, 0.0, 0.0])
            game.advance_action(1, True)
            tics = 1
        terminated = game.is_episode_finished()
        if not terminated:
            tics += self._settle()
            terminated = game.is_episode_finished()
        self._steps += 1
        if terminated:
            self._done = True
        else:
            self._observe()
        truncated = (
            not terminated
            and self.max_episode_steps is not None
            and self._steps >= self.max_episode_steps
        )
        if truncated:
            self._done = True
        reward = game.get_total_reward() - before
        return self._obs, float(reward), terminated, truncated, self._info(tics)  # type: ignore[return-value]

    def render(self) -> np.ndarray | None:
        """The last engine frame at 160x120 (``rgb_array`` mode), before resizing."""
        if self.render_mode != "rgb_array":
            return None
        return None if self._screen is None else self._screen.copy()

    def close(self) -> None:
        self._finalizer()
        self._done = True

    # -- extras -------------------------------------------------------------------------------

    @property
    def pose(self) -> tuple[float, float, float]:
        """``(x, y, angle)`` of the player now (angle in degrees, counter-clockwise from east)."""
        v = self._vars
        return (float(v[0]), float(v[1]), float(v[2]))

    @property
    def episode_seed(self) -> int | None:
        return self._episode_seed

    # -- internals ----------------------------------------------------------------------------

    def _read(self) -> np.ndarray:
        state = self._game.get_state()
        if state is not None:
            self._vars = state.game_variables
        return self._vars

    def _settle(self) -> int:
        """Brake to rest (velocity exactly zero); returns the tics it took.

        Each braking tic applies the forward/side thrust that cancels the body-frame velocity,
        clamped to ``MAX_UNITS`` per axis, and re-reads the velocity (so a collision during
        braking is seen at once). Below ``STOP_SPEED`` one tic without input stops the player.
        """
        game = self._game
        v = self._read()
        tics = 0
        self._idle_tics = 0
        for _ in range(_MAX_BRAKES):
            vx, vy = float(v[3]), float(v[4])
            if (vx == 0.0 and vy == 0.0) or game.is_episode_finished():
                return tics
            if abs(vx) < STOP_SPEED and abs(vy) < STOP_SPEED:
                game.set_action([0.0, 0.0, 0.0])
            else:
                game.set_action([0.0, *_brake(vx, vy, float(v[2]))])
            game.advance_action(1, True)
            tics += 1
            v = self._read()
        # Fallback: let friction stop the player.
        game.set_action([0.0, 0.0, 0.0])
        for _ in range(_MAX_IDLE_TICS):
            if (float(v[3]) == 0.0 and float(v[4]) == 0.0) or game.is_episode_finished():
                return tics
            game.advance_action(1, True)
            tics += 1
            self._idle_tics += 1
            v = self._read()
        return tics

    def _observe(self) -> None:
        state = self._game.get_state()
        self._vars = state.game_variables
        self._screen = state.screen_buffer
        size = self.env_spec.frame_size
        self._obs = cv2.resize(self._screen, (size, size), interpolation=cv2.INTER_AREA)
        if self._depth_on:
            self._depth = cv2.resize(state.depth_buffer, (size, size), interpolation=cv2.INTER_AREA)

    def _info(self, tics: int) -> dict[str, Any]:
        v = self._vars
        return {
            "pose": (float(v[0]), float(v[1]), float(v[2])),
            "velocity": (float(v[3]), float(v[4])),
            "tics": tics,
            "idle_tics": self._idle_tics,
            "seed": self._episode_seed,
            "step": self._steps,
            **({"depth": self._depth} if self._depth_on else {}),
        }


def _check_seed(seed: Any) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**32:
        raise EnvironmentSpecError(f"seed: expected an integer in 0..2**32-1, got {seed!r}")
    return int(seed)


def _brake(vx: float, vy: float, angle: float) -> tuple[float, float]:
    """Forward and side deltas (whole units, clamped) that cancel the world velocity (vx, vy).

    ``angle`` is the view angle in degrees; forward is along it, side is to its right. A thrust
    of ``u`` units adds ``u * THRUST_PER_UNIT`` units/tic before friction acts.
    """
    th = math.radians(angle)
    c, s = math.cos(th), math.sin(th)
    vf = vx * c + vy * s
    vs = vx * s - vy * c
    forward = max(-MAX_UNITS, min(MAX_UNITS, round(-vf / THRUST_PER_UNIT)))
    side = max(-MAX_UNITS, min(MAX_UNITS, round(-vs / THRUST_PER_UNIT)))
    return float(forward), float(side)
