"""Input that costs no more than it says: alias bombs, deep nesting, duplicate keys, huge values,
sizes with sanity limits, shapes checked, all before anything is created (the store, out/)."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import yaml
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tem_continual import load_protocol
from tem_continual.cli import main
from tem_continual.errors import DatasetError, EnvironmentSpecError, ProtocolError
from tem_continual.protocol import MAX_NODES, parse_yaml, protocol_from_mapping
from tem_continual.typed import NO_LIMITS_VAR, excerpt

MINIMAL = "name: t\nsequence: [{name: source}]\n"
SHORT = 400  # an error line is at most this long, whatever the input


def _load(tmp_path: Path, text: str):
    f = tmp_path / "p.yaml"
    f.write_text(text, encoding="utf-8")
    return load_protocol(f)


def _refused(tmp_path: Path, text: str, match: str) -> str:
    t = time.perf_counter()
    with pytest.raises(ProtocolError, match=match) as err:
        _load(tmp_path, text)
    assert time.perf_counter() - t < 5
    message = str(err.value)
    assert len(message) < SHORT and "\n" not in message and "p.yaml" in message
    return message


def _bomb(levels: int = 9) -> str:
    lines = [MINIMAL, "model:", "  core_channels: &a0 [8, 8, 8, 8, 8, 8, 8, 8, 8, 8]"]
    for i in range(1, levels):
        refs = ", ".join([f"*a{i - 1}"] * 10)
        lines.append(f"  latent_dim{i}: &a{i} [{refs}]")
    return "\n".join(lines) + "\n"


def test_an_alias_bomb_is_refused_quickly_with_a_short_message(tmp_path: Path) -> None:
    text = _bomb()
    assert len(text) < 1000  # about a billion values once expanded
    _refused(tmp_path, text, f"aliases expand to more than {MAX_NODES}")


def test_an_alias_bomb_under_a_known_key_is_refused_too(tmp_path: Path) -> None:
    text = (
        MINIMAL
        + "x: &a [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]\n"
        + "".join(
            f"y{i}: &a{i} [{', '.join(['*a' if i == 0 else f'*a{i - 1}'] * 10)}]\n"
            for i in range(7)
        )
        + "model: {core_channels: *a6}\n"
    )
    _refused(tmp_path, text, "aliases expand")


def test_modest_aliases_still_load(tmp_path: Path) -> None:
    text = (
        "name: t\nstage: &s {steps: 1, epochs: 1, lr: 0.001, batch_size: 4}\n"
        "sequence: [{name: source}]\n"
    )
    with pytest.raises(ProtocolError, match="stage: unknown key"):  # the alias itself is fine
        _load(tmp_path, text)
    ok = (
        MINIMAL
        + "baseline: {curriculum: [&s {steps: 1, epochs: 1, lr: 0.001, batch_size: 4}, *s]}\n"
    )
    assert len(_load(tmp_path, ok).baseline.curriculum) == 2


@pytest.mark.parametrize("opener, closer", [("[", "]"), ("{a: ", "}")])
def test_deep_nesting_is_a_one_line_error(tmp_path: Path, opener: str, closer: str) -> None:
    _refused(tmp_path, opener * 5000 + closer * 5000, "nested deeper than")


@pytest.mark.parametrize(
    "text, line",
    [
        ("name: t\nname: u\nsequence: [{name: s}]\n", 2),
        ("name: t\nsequence: [{name: s, name: u}]\n", 2),
        (MINIMAL + "data:\n  transitions: 5\n  transitions: 6\n", 5),
    ],
)
def test_duplicate_keys_are_refused_naming_the_line(tmp_path: Path, text: str, line: int) -> None:
    msg = _refused(tmp_path, text, "duplicate key")
    assert f"line {line}" in msg


@pytest.mark.parametrize(
    "section, key, value, match",
    [
        ("model", "core_channels", [-8, 8], r"model\.core_channels\[0\]: must be at least 1"),
        ("model", "core_channels", [0, 8], r"model\.core_channels\[0\]: must be at least 1"),
        ("baseline", "channels", [-8, 8, 8, 8], r"baseline\.channels\[0\]: must be at least 1"),
        ("model", "latent_dim", 10**9, r"model\.latent_dim: 1000000000 is above the sanity"),
        ("model", "latent_dim", "1e9", r"model\.latent_dim: expected an integer"),
        ("data", "transitions", 10**12, r"data\.transitions: .* sanity limit 10000000"),
        ("model", "core_channels", [8] * 9, r"model\.core_channels: length must be at most 7"),
        ("model", "core_channels", [8] * 6, r"core_channels: 6 shared convs need .* by 128"),
    ],
)
def test_sizes_are_validated_with_a_one_line_error(section, key, value, match) -> None:
    with pytest.raises(ProtocolError, match=match) as err:
        protocol_from_mapping(
            {"name": "t", "sequence": [{"name": "s"}], section: {key: value}}, "f"
        )
    assert len(str(err.value)) < SHORT


@pytest.mark.parametrize("path", ["phase1", "phase2"])
def test_endless_training_is_refused_and_the_limit_can_be_lifted(path, monkeypatch) -> None:
    data = {"name": "t", "sequence": [{"name": "s"}], "training": {path: {"epochs": 10**15}}}
    with pytest.raises(ProtocolError, match=f"{NO_LIMITS_VAR}=1 to lift it") as err:
        protocol_from_mapping(data, "f")
    assert f"training.{path}.epochs" in str(err.value)
    monkeypatch.setenv(NO_LIMITS_VAR, "1")
    assert getattr(protocol_from_mapping(data, "f").training, path).epochs == 10**15


def test_an_oversized_model_is_refused_before_torch_sees_it() -> None:
    model = {"latent_dim": 4096, "core_channels": [4096], "head_channels": 1024}
    with pytest.raises(ProtocolError, match=r"model: about .* parameters, above the sanity"):
        protocol_from_mapping({"name": "t", "sequence": [{"name": "s"}], "model": model}, "f")


def test_errors_quote_only_an_excerpt_of_a_huge_value(tmp_path: Path) -> None:
    big = "x" * 100_000
    msg = _refused(tmp_path, MINIMAL + f"seed: {big}\n", "seed: expected an integer")
    assert big not in msg
    msg = _refused(tmp_path, MINIMAL + f"seed: [{', '.join(['1'] * 5000)}]\n", "seed")
    assert msg.count("1") < 50
    _refused(tmp_path, MINIMAL + "seed: 1" + "0" * 6000 + "\n", "not valid YAML|seed")


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    anchors=st.integers(1, 12),
    fanout=st.integers(1, 12),
    where=st.sampled_from(["model: {core_channels: *a%d}", "x: *a%d", "data: *a%d"]),
)
def test_any_alias_tower_loads_or_fails_fast_and_short(anchors, fanout, where) -> None:
    lines = [MINIMAL.strip(), "a0: &a0 [8]"]
    for i in range(1, anchors):
        lines.append(f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * fanout)}]")
    lines.append(where % (anchors - 1))
    t = time.perf_counter()
    try:
        parsed = parse_yaml("\n".join(lines), "f.yaml")
        protocol_from_mapping(parsed, "f.yaml")
    except ProtocolError as exc:
        assert len(str(exc)) < SHORT and str(exc).startswith("f.yaml: ")
    assert time.perf_counter() - t < 5


@given(st.recursive(st.integers() | st.text(max_size=50), lambda k: st.lists(k, max_size=30)))
def test_an_excerpt_is_short_whatever_the_value(value) -> None:
    assert len(excerpt(value)) <= 80


# The run and predict commands check their input first ------------------------------------


def _protocol_file(tmp_path: Path, **changes) -> Path:
    data = yaml.safe_load((Path(__file__).parent / "protocols" / "tiny_run.yaml").read_text())
    data.update(changes)
    f = tmp_path / "bad.yaml"
    f.write_text(yaml.safe_dump(data))
    return f


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"scenario": "no_such_scenario"}, r"sequence\[0\].*unknown scenario"),
        (
            {
                "sequence": [
                    {"name": "source"},
                    {"name": "t1", "appearance": {"textures": {"BIGBRIK1": "NO_SUCH_TEXTURE"}}},
                ]
            },
            r"sequence\[1\] \('t1'\).*unknown texture",
        ),
        ({"model": {"core_channels": [-8, 8]}}, r"model\.core_channels\[0\]"),
    ],
)
def test_run_refuses_a_bad_protocol_before_creating_the_store(tmp_path, changes, match) -> None:
    f = _protocol_file(tmp_path, **changes)
    store, out = tmp_path / "store", tmp_path / "out"
    r = CliRunner().invoke(main, ["run", str(f), "--store", str(store), "--out", str(out)])
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert str(f) in r.stderr
    import re

    assert re.search(match, r.stderr), r.stderr
    assert not store.exists() and not out.exists()


@pytest.fixture(scope="module")
def stored_env(tmp_path_factory) -> Path:
    from store_writer import tiny_model

    from tem_continual.protocol import EnvSpec
    from tem_continual.store import HeadStore

    root = tmp_path_factory.mktemp("predict") / "store"
    with HeadStore(root, create=True) as s:
        s.save_core(tiny_model(0))
        s.save_head("a", tiny_model(0), provenance={"env_spec": EnvSpec(name="a", frame_size=16)})
    return root


def test_predict_checks_out_before_the_rollout(stored_env: Path, tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    for out, says in (
        (blocker / "x.png", "is a file, not a folder"),
        (Path("/proc/tem-x.png"), "cannot write into /proc"),
        (tmp_path / "x.jpg", "expected a .png"),
        (tmp_path, "is a directory"),
    ):
        t = time.perf_counter()
        r = CliRunner().invoke(
            main, ["predict", "a", "--store", str(stored_env), "--out", str(out)]
        )
        assert r.exit_code == 2 and says in r.stderr and "Traceback" not in r.output, r.output
        assert time.perf_counter() - t < 10  # refused before any ViZDoom rollout


def test_predict_prints_the_path_it_really_wrote(stored_env: Path, tmp_path: Path) -> None:
    r = CliRunner().invoke(
        main,
        ["predict", "a", "--steps", "2", "--store", str(stored_env), "--out", str(tmp_path / "n")],
    )
    assert r.exit_code == 0, r.output
    assert (tmp_path / "n.png").is_file() and r.stdout.strip().endswith(f"wrote {tmp_path}/n.png")


def test_an_unusable_cache_folder_is_a_one_line_error(tmp_path: Path) -> None:
    from tem_continual.data.datasets import load_or_collect_trajectories
    from tem_continual.envs.textmap import appearance_wad
    from tem_continual.protocol import Appearance, EnvSpec, ExploreConfig

    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    spec = EnvSpec(name="s", frame_size=16)
    with pytest.raises(DatasetError, match="TEM_CONTINUAL_CACHE") as err:
        load_or_collect_trajectories(spec, 1, 2, 0, ExploreConfig(), cache_dir=blocker / "c")
    assert "\n" not in str(err.value)
    with pytest.raises(EnvironmentSpecError, match="TEM_CONTINUAL_CACHE"):
        appearance_wad("my_way_home", Appearance(light=100), cache=blocker / "c")
