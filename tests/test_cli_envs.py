"""``tem-continual envs show`` and ``tem-continual collect`` end to end on a tiny protocol."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from tem_continual.cli import main

TINY = """\
name: tiny_envs
seed: 0
sequence:
  - name: source
  - name: target1
    appearance:
      textures: {BIGBRIK1: PBLUE, FLAT1_1: FLOOR1_7}
      light: 128
data:
  transitions: 24
  test_trajectories: 2
  horizon: 3
  target_horizon: 2
  frame_size: 32
  explore: {episode_steps: 12}
"""


@pytest.fixture
def protocol(tmp_path):
    path = tmp_path / "tiny.yaml"
    path.write_text(TINY)
    return path


@pytest.mark.slow
def test_envs_show_writes_the_family_picture(tmp_path, protocol):
    out = tmp_path / "fig" / "family.png"
    result = CliRunner().invoke(
        main, ["envs", "show", str(protocol), "--out", str(out), "--steps", "3", "--frames", "2"]
    )
    assert result.exit_code == 0, result.output
    assert "2 environments" in result.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_envs_show_draws_a_sample_of_the_family_and_the_unseen_looks(tmp_path):
    from PIL import Image

    family = tmp_path / "family.yaml"
    family.write_text(
        TINY.replace("  - name: source\n", "  - name: source\n    family: {looks: 3}\n")
        + "evaluation: {unseen_looks: 2}\n"
    )
    sizes = {}
    for looks in (0, 2):
        out = tmp_path / f"looks-{looks}.png"
        result = CliRunner().invoke(
            main,
            [
                "envs",
                "show",
                str(family),
                "--out",
                str(out),
                "--steps",
                "3",
                "--frames",
                "2",
                "--looks",
                str(looks),
            ],
        )
        assert result.exit_code == 0, result.output
        sizes[looks] = Image.open(out).size
    # two drawn family looks and two unseen ones: four more rows, same width
    assert sizes[2][1] > sizes[0][1] * 1.6 and abs(sizes[2][0] - sizes[0][0]) < 40


@pytest.mark.slow
def test_collect_caches_every_dataset_and_reuses_it(tmp_path, protocol):
    args = ["collect", str(protocol), "--cache-dir", str(tmp_path / "c"), "--quiet", "--json"]
    first = CliRunner().invoke(main, args)
    assert first.exit_code == 0, first.output
    rows = json.loads(first.output)
    assert [(r["env"], r["dataset"], r["count"], r["horizon"]) for r in rows] == [
        ("source", "D_T", 24, 1),
        ("source", "test", 2, 3),
        ("target1", "D_T", 24, 1),
        ("target1", "test", 2, 2),
    ]
    assert len(list((tmp_path / "c").glob("*.safetensors"))) == 4
    second = json.loads(CliRunner().invoke(main, args).output)
    assert [r["sha256"] for r in second] == [r["sha256"] for r in rows]


@pytest.mark.slow
def test_collect_prints_a_table_by_default(tmp_path, protocol):
    result = CliRunner().invoke(
        main, ["collect", str(protocol), "--cache-dir", str(tmp_path / "c"), "--quiet"]
    )
    assert result.exit_code == 0, result.output
    assert "source" in result.output and "D_T" in result.output and "sha256" in result.output


def test_unknown_texture_in_a_protocol_is_one_line_on_stderr(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(TINY.replace("PBLUE", "PBLUEE"))
    result = CliRunner().invoke(main, ["envs", "show", str(bad), "--out", str(tmp_path / "x.png")])
    assert result.exit_code == 1
    assert "error:" in result.output and "'PBLUEE'" in result.output
    assert "close matches: PBLUE" in result.output
    assert "Traceback" not in result.output


def test_missing_protocol_file_is_an_error(tmp_path):
    result = CliRunner().invoke(main, ["collect", str(tmp_path / "nope.yaml")])
    assert result.exit_code == 1
    assert "error:" in result.output
