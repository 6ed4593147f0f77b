"""The environment family: Gymnasium interface, determinism, shared dynamics, clean WADs."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tem_continual.envs import ACTIONS, make_env, map_geometry, pwad, textmap
from tem_continual.errors import EnvironmentSpecError, ProtocolError, TemContinualError
from tem_continual.protocol import Appearance, EnvSpec
from tem_continual.typed import from_mapping

SOURCE = EnvSpec(name="source")
TARGET = EnvSpec(
    name="target",
    appearance=Appearance(
        textures={"BIGBRIK1": "PBLUE", "CEIL4_2": "REDWALL1", "FLAT1_1": "FLOOR1_7"}, light=128
    ),
)


def _run(spec: EnvSpec, seed: int, actions: list[int]):
    env = make_env(spec)
    try:
        obs, info = env.reset(seed=seed)
        frames, poses, velocities = [obs], [info["pose"]], [info["velocity"]]
        for a in actions:
            obs, _, terminated, _, info = env.step(a)
            assert not terminated
            frames.append(obs)
            poses.append(info["pose"])
            velocities.append(info["velocity"])
    finally:
        env.close()
    return np.stack(frames), np.asarray(poses), np.asarray(velocities)


ACTIONS_40 = [int(a) for a in np.random.default_rng(7).integers(0, 3, 40)]


def test_spaces_are_pixels_and_three_discrete_actions():
    env = make_env(EnvSpec(name="s", frame_size=32))
    try:
        assert env.observation_space.shape == (32, 32, 3)
        assert env.observation_space.dtype == np.uint8
        assert env.action_space.n == 3 == len(ACTIONS)
        obs, info = env.reset(seed=1)
        assert env.observation_space.contains(obs)
        assert len(info["pose"]) == 3
    finally:
        env.close()


def test_passes_the_gymnasium_environment_checker():
    import warnings

    from gymnasium.utils.env_checker import check_env

    env = make_env(SOURCE)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            check_env(env, skip_render_check=True)
    finally:
        env.close()


def test_same_seed_and_actions_give_identical_frames():
    f1, p1, _ = _run(SOURCE, 3, ACTIONS_40)
    f2, p2, _ = _run(SOURCE, 3, ACTIONS_40)
    assert np.array_equal(f1, f2)
    assert np.array_equal(p1, p2)


def test_variants_share_poses_but_not_frames():
    f1, p1, _ = _run(SOURCE, 5, ACTIONS_40)
    f2, p2, _ = _run(TARGET, 5, ACTIONS_40)
    assert np.array_equal(p1, p2)
    diff = np.abs(f1.astype(np.int16) - f2.astype(np.int16)).mean(axis=(1, 2, 3))
    assert (diff > 1).all()
    assert diff.mean() > 10


def test_every_observation_is_taken_at_rest():
    _, _, v = _run(SOURCE, 11, ACTIONS_40 + [0] * 20)
    assert (v == 0.0).all()


def test_turns_are_exact_and_move_nothing():
    _, poses, _ = _run(SOURCE, 2, [1, 1, 2, 2, 2])
    turned = (np.diff(poses[:, 2]) + 180.0) % 360.0 - 180.0
    assert np.allclose(turned, [30, 30, -30, -30, -30], atol=0.01)
    assert np.allclose(poses[:, :2], poses[0, :2])


def test_forward_in_open_space_always_moves_the_same_distance():
    from tem_continual.data.explore import clear_distance, free_forward_distance

    geom = map_geometry("my_way_home")
    env = make_env(SOURCE)
    try:
        moved = []
        for seed in range(40):
            _, info = env.reset(seed=seed)
            if clear_distance(geom, *info["pose"]) > 120:
                x0, y0, _ = info["pose"]
                _, _, _, _, info = env.step(0)
                moved.append(math.hypot(info["pose"][0] - x0, info["pose"][1] - y0))
    finally:
        env.close()
    assert len(moved) >= 3
    assert np.allclose(moved, free_forward_distance(SOURCE.frame_skip), atol=0.05)


def test_motion_constants_match_the_engine():
    from tem_continual.envs.vizdoom import FRICTION, MAX_UNITS, THRUST_PER_UNIT

    env = make_env(SOURCE)
    try:
        for units in (20, MAX_UNITS, 2 * MAX_UNITS):  # seed 4 spawns with open space ahead
            env.reset(seed=4)
            game = env._game
            game.set_action([0.0, float(units), 0.0])
            game.advance_action(1, True)
            vx, vy = game.get_state().game_variables[3:5]
            expected = min(units, MAX_UNITS) * THRUST_PER_UNIT * FRICTION
            assert math.hypot(vx, vy) == pytest.approx(expected, rel=2e-3)
    finally:
        env.close()


def test_episode_is_truncated_by_the_wrapper_not_the_engine():
    env = make_env(SOURCE, max_episode_steps=3)
    try:
        env.reset(seed=0)
        results = [env.step(1) for _ in range(3)]
        assert [r[3] for r in results] == [False, False, True]
        with pytest.raises(EnvironmentSpecError, match="after the episode ended"):
            env.step(1)
        env.max_episode_steps = None
        env.reset(seed=0)
        for _ in range(2200):  # the scenario's own timeout is 2100 tics
            assert env.step(1)[2:4] == (False, False)
    finally:
        env.close()


def test_invalid_action_and_seed_are_errors():
    env = make_env(SOURCE)
    try:
        env.reset(seed=0)
        with pytest.raises(EnvironmentSpecError, match="action 3"):
            env.step(3)
        with pytest.raises(EnvironmentSpecError, match="seed"):
            env.reset(seed=-1)
    finally:
        env.close()


def test_reset_without_seed_continues_from_the_make_env_seed():
    env = make_env(SOURCE, seed=9)
    try:
        _, a = env.reset()
        _, b = env.reset()
        _, c = env.reset(seed=9)
        assert (a["seed"], b["seed"]) == (9, 10)
        assert a["pose"] == c["pose"]
    finally:
        env.close()


def test_a_closed_environment_refuses_to_reset():
    env = make_env(SOURCE)
    env.close()
    env.close()  # closing twice is harmless
    with pytest.raises(EnvironmentSpecError, match="after close"):
        env.reset(seed=0)


def test_no_vizdoom_files_litter_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    env = make_env(SOURCE)
    private = env._folder
    env.reset(seed=0)
    env.step(0)
    env.close()
    assert os.listdir(tmp_path) == []
    assert not os.path.exists(private)


def test_unknown_texture_names_it_and_suggests_close_matches():
    spec = EnvSpec(name="t", appearance=Appearance(textures={"BIGBRIK1": "STONE22"}))
    with pytest.raises(EnvironmentSpecError, match=r"'STONE22'.*close matches: STONE2"):
        make_env(spec)


def test_texture_not_in_the_scenario_is_an_error():
    with pytest.raises(EnvironmentSpecError, match=r"'BIGBRIK' is not a texture.*BIGBRIK1"):
        textmap.check_appearance("my_way_home", Appearance(textures={"BIGBRIK": "STONE2"}))


def test_unknown_scenario_lists_the_bundled_ones():
    with pytest.raises(EnvironmentSpecError, match=r"my_way_hom.*my_way_home.*health_gathering"):
        make_env(EnvSpec(name="t", scenario="my_way_hom"))


def test_flats_and_wall_textures_come_from_freedoom2():
    assert {"STONE2", "PBLUE", "BIGBRIK1"} <= pwad.wall_texture_names()
    assert {"FLAT1_1", "FLOOR1_7", "NUKAGE1"} <= pwad.flat_names()


def test_unchanged_repack_is_byte_identical():
    original = pwad.scenario_wad("my_way_home").read_bytes()
    assert pwad.Wad.read(original).pack() == original
    assert textmap.build_wad("my_way_home", Appearance()) == original


def test_rewrite_touches_only_texture_names_and_light():
    original = pwad.Wad.read(pwad.scenario_wad("my_way_home").read_bytes())
    new = pwad.Wad.read(textmap.build_wad("my_way_home", TARGET.appearance))
    assert [n for n, _ in new.lumps] == [n for n, _ in original.lumps]
    for (name, a), (_, b) in zip(original.lumps, new.lumps, strict=True):
        if name != "TEXTMAP":
            assert a == b
    text = new.lump("TEXTMAP").decode()
    assert "BIGBRIK1" not in text and "CEIL4_2" not in text and "FLAT1_1" not in text
    assert text.count('"PBLUE"') == 26
    assert text.count("lightlevel = 128;") == 18
    assert "lightlevel = 192;" not in text


def test_a_wad_of_several_maps_keeps_every_other_map_whole() -> None:
    """cig.wad holds MAP01 and MAP02, a TEXTMAP each: the look rewrites the first (the map
    read), and MAP02 keeps its own geometry (it was overwritten with MAP01's)."""
    original = pwad.Wad.read(pwad.scenario_wad("cig").read_bytes())
    maps = [d for n, d in original.lumps if n == "TEXTMAP"]
    assert len(maps) == 2 and maps[0] != maps[1]
    new = pwad.Wad.read(textmap.build_wad("cig", Appearance(light=200)))
    rewritten = [d for n, d in new.lumps if n == "TEXTMAP"]
    assert rewritten[0] != maps[0] and rewritten[1] == maps[1]
    assert [n for n, _ in new.lumps] == [n for n, _ in original.lumps]


def test_generated_wads_are_cached_by_a_hash_of_the_appearance(tmp_path):
    a = textmap.appearance_wad("my_way_home", TARGET.appearance, cache=tmp_path)
    b = textmap.appearance_wad("my_way_home", TARGET.appearance, cache=tmp_path)
    c = textmap.appearance_wad("my_way_home", Appearance(light=100), cache=tmp_path)
    assert a == b != c
    assert a.parent == tmp_path / "wads"
    assert sorted(p.name for p in (tmp_path / "wads").iterdir()) == sorted([a.name, c.name])


def test_map_geometry_has_the_maze_layout():
    geom = map_geometry("my_way_home")
    assert geom.lines.shape == (94, 4)
    assert int(geom.blocking.sum()) == 76
    assert len(geom.sector_floors) == 18
    x0, y0, _, _ = geom.bounds
    assert geom.sector_at(np.array([x0 - 10.0]), np.array([y0 - 10.0]))[0] == -1


# --- property tests: any appearance either loads or raises a TemContinualError ---------------

_KNOWN = [*sorted(textmap.scenario_textures("my_way_home")), "STONE2", "PBLUE", "FLOOR1_7", "SKY1"]
_names = st.one_of(st.sampled_from(_KNOWN), st.text(max_size=12))
_lights = st.one_of(
    st.none(), st.integers(-5, 300), st.booleans(), st.floats(allow_nan=True), st.text(max_size=3)
)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(textures=st.dictionaries(_names, _names, max_size=4), light=_lights)
def test_any_appearance_builds_or_raises_a_clear_error(textures, light):
    try:
        data = textmap.build_wad("my_way_home", Appearance(textures=textures, light=light))
    except TemContinualError as exc:
        assert str(exc)
    else:
        assert pwad.Wad.read(data).lump("TEXTMAP")


@settings(max_examples=200, deadline=None)
@given(
    data=st.one_of(
        st.dictionaries(
            st.sampled_from(["textures", "light", "other"]),
            st.one_of(st.dictionaries(_names, _names, max_size=3), _lights, st.lists(_names)),
            max_size=3,
        ),
        st.text(max_size=5),
        st.none(),
    )
)
def test_any_appearance_mapping_validates_or_raises_a_clear_error(data):
    try:
        appearance = from_mapping(Appearance, data, source="test.yaml", path="appearance")
        textmap.check_appearance("my_way_home", appearance)
    except (ProtocolError, EnvironmentSpecError) as exc:
        assert str(exc)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_any_bytes_read_as_a_wad_or_raise_a_clear_error(data):
    try:
        w = pwad.Wad.read(data)
    except EnvironmentSpecError as exc:
        assert str(exc)
    else:
        assert w.pack()[:4] in (b"PWAD", b"IWAD")


def test_a_vizdoom_start_failure_of_any_kind_is_a_one_line_error(monkeypatch) -> None:
    """FileDoesNotExistException is no subclass of ViZDoomErrorException: a WAD gone before
    the engine starts must still be the project's error, naming the environment."""
    from pathlib import Path

    import tem_continual.envs.vizdoom as vz

    monkeypatch.setattr(vz, "appearance_wad", lambda *_: Path("/nonexistent/missing.wad"))
    with pytest.raises(EnvironmentSpecError, match=r"^gone: ViZDoom failed to start \(FileDoes"):
        vz._start_game(EnvSpec(name="gone", frame_size=32))
