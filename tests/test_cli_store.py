"""The store's command line: ls, show, verify, rm, store upgrade (tables by default, --json)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from store_support import BACKENDS, StoreLocation, make_location
from store_writer import tiny_head, tiny_model

from tem_continual.cli import main
from tem_continual.store import HeadStore


@pytest.fixture(params=BACKENDS)
def loc(request, tmp_path: Path):
    yield from make_location(request.param, tmp_path)


@pytest.fixture
def filled(loc: StoreLocation) -> StoreLocation:
    with loc.open() as s:
        core_id = s.save_core(tiny_model(0))
        s.save_head("source", tiny_model(0), metrics={"one_step_mse": 0.0056})
        for i in range(3):
            s.save_head("target2", tiny_head(i), core_id, parent=("source", 1))
    return loc


def run(*args: str):
    return CliRunner().invoke(main, list(args), catch_exceptions=False)


def test_ls_prints_a_table_of_environments(filled: StoreLocation) -> None:
    r = run("ls", *filled.cli_args())
    assert r.exit_code == 0, r.output
    lines = r.stdout.splitlines()
    assert lines[0].split() == ["env", "versions", "latest", "core", "head_bytes", "metrics"]
    assert set(lines[1]) <= {"-", " "}
    assert lines[2].split()[:3] == ["source", "1", "1"]
    assert "one_step_mse=0.0056" in lines[2]
    assert lines[3].split()[:3] == ["target2", "1-3", "3"]


def test_ls_json_lists_versions_cores_sizes_and_metrics(filled: StoreLocation) -> None:
    r = run("ls", "--json", *filled.cli_args())
    assert r.exit_code == 0
    envs = {e["name"]: e for e in json.loads(r.stdout)}
    assert envs["target2"]["versions"] == [1, 2, 3]
    assert envs["source"]["latest_metrics"] == {"one_step_mse": 0.0056}
    assert envs["source"]["core_ids"] == envs["target2"]["core_ids"]
    assert envs["target2"]["head_bytes"] > 0


def test_ls_of_an_empty_store_says_so(loc: StoreLocation) -> None:
    loc.open().close()
    r = run("ls", *loc.cli_args())
    assert r.exit_code == 0 and "no environments" in r.stdout


def test_show_prints_one_version(filled: StoreLocation) -> None:
    r = run("show", "target2", "--version", "2", *filled.cli_args())
    assert r.exit_code == 0, r.output
    fields = dict(line.split(None, 1) for line in r.stdout.splitlines())
    assert fields["version"] == "2" and fields["parent"] == "source version 1"
    assert fields["versions"] == "1-3" and Path(fields["file"]).exists()


def test_show_json_is_the_full_record(filled: StoreLocation) -> None:
    r = run("show", "target2", "--json", *filled.cli_args())
    info = json.loads(r.stdout)
    assert info["version"] == 3 and info["parent"] == {"env": "source", "version": 1}
    assert info["architecture"]["kind"] == "tem" and len(info["core_id"]) == 64


def test_show_of_an_unknown_environment_exits_1_listing_the_known(filled) -> None:
    r = run("show", "target9", *filled.cli_args())
    assert r.exit_code == 1
    assert r.stdout == ""
    assert "error: no environment 'target9'" in r.stderr and "source, target2" in r.stderr


def test_show_of_an_unknown_version_lists_the_versions(filled) -> None:
    r = run("show", "target2", "--version", "9", *filled.cli_args())
    assert r.exit_code == 1 and "versions: 1, 2, 3" in r.stderr


def test_verify_of_a_sound_store_exits_0(filled: StoreLocation) -> None:
    r = run("verify", *filled.cli_args())
    assert r.exit_code == 0 and r.stdout.startswith("ok: 1 cores and 4 head versions verified")


def test_verify_exits_1_listing_each_bad_file(filled: StoreLocation) -> None:
    with filled.open() as s:
        bad = [s.show("target2", 1).file, s.show("target2", 3).file]
    Path(bad[0]).write_bytes(Path(bad[0]).read_bytes()[:-3])
    Path(bad[1]).unlink()
    r = run("verify", *filled.cli_args())
    assert r.exit_code == 1
    lines = r.stdout.splitlines()
    assert len(lines) == 2
    assert "'target2' version 1" in lines[0] and bad[0] in lines[0] and "truncated" in lines[0]
    assert "'target2' version 3" in lines[1] and bad[1] in lines[1] and "missing" in lines[1]
    assert "2 problem(s)" in r.stderr
    j = run("verify", "--json", *filled.cli_args())
    assert j.exit_code == 1
    report = json.loads(j.stdout)
    assert not report["ok"] and [p["version"] for p in report["problems"]] == [1, 3]


def test_rm_soft_deletes_a_version(filled: StoreLocation) -> None:
    r = run("rm", "target2", "--version", "3", *filled.cli_args())
    assert r.exit_code == 0 and r.stdout.startswith("deleted target2 version 3 ")
    # the hint restores that one version of this store, not every deleted one of the default
    hint = r.stdout.split("restore with: ")[1].rstrip(")\n")
    assert hint.startswith("tem-continual restore target2 --store ") and hint.endswith(" 3")
    assert "--version 3" in hint and (filled.blob_dir is None or "--blob-dir" in hint)
    envs = {e["name"]: e for e in json.loads(run("ls", "--json", *filled.cli_args()).stdout)}
    assert envs["target2"]["versions"] == [1, 2]
    shown = json.loads(
        run("show", "target2", "--version", "3", "--json", *filled.cli_args()).stdout
    )
    assert shown["deleted"] is True
    assert "deleted" in run("ls", "--all", *filled.cli_args()).stdout.splitlines()[0]
    again = run("rm", "target2", "--version", "3", *filled.cli_args())
    assert again.exit_code == 1 and "was deleted" in again.stderr


def test_rm_of_an_environment_deletes_every_version(filled: StoreLocation) -> None:
    refused = run("rm", "target2", *filled.cli_args())  # not a terminal: --yes is needed
    assert refused.exit_code == 2 and "--yes" in refused.stderr
    assert json.loads(run("ls", "--json", *filled.cli_args()).stdout)[1]["versions"] == [1, 2, 3]
    r = run("rm", "target2", "--yes", *filled.cli_args())
    assert r.exit_code == 0 and "version 1-3" in r.stdout
    assert "restore each with: tem-continual restore target2 --store " in r.stdout
    assert "--version V, V in 1-3" in r.stdout
    assert [e["name"] for e in json.loads(run("ls", "--json", *filled.cli_args()).stdout)] == [
        "source"
    ]


def test_store_upgrade_migrates_an_old_store(filled: StoreLocation) -> None:
    from alembic import command

    from tem_continual.store import db

    url = (
        db.sqlite_url(Path(filled.location) / "store.db")
        if filled.backend == "sqlite"
        else db.parse_url(filled.location)
    )
    engine = db.make_engine(url)
    with db.write(engine) as conn:
        command.downgrade(db._config(conn), "0001")
    engine.dispose()
    old = run("ls", *filled.cli_args())
    assert old.exit_code == 1 and "tem-continual store upgrade" in old.stderr
    r = run("store", "upgrade", *filled.cli_args())
    assert r.exit_code == 0 and "from schema version 1 to 3" in r.stdout
    assert run("ls", *filled.cli_args()).exit_code == 0
    assert "is at schema version 3" in run("store", "upgrade", *filled.cli_args()).stdout


def test_a_missing_store_exits_1_and_creates_nothing(tmp_path: Path) -> None:
    for cmd in (["ls"], ["show", "a"], ["verify"], ["rm", "a"]):
        r = run(*cmd, "--store", str(tmp_path / "none"))
        assert r.exit_code == 1 and "no store at" in r.stderr
    assert not (tmp_path / "none").exists()


def test_the_default_store_comes_from_the_environment(tmp_path: Path, monkeypatch) -> None:
    with HeadStore(tmp_path / "env-store", create=True) as s:
        s.save_core(tiny_model(0))
        s.save_head("x", tiny_model(0))
    monkeypatch.setenv("TEM_CONTINUAL_STORE", str(tmp_path / "env-store"))
    assert run("ls").stdout.splitlines()[2].startswith("x ")


def test_every_command_has_help() -> None:
    for cmd in (["ls"], ["show"], ["verify"], ["rm"], ["restore"], ["store"], ["store", "upgrade"]):
        r = run(*cmd, "--help")
        assert r.exit_code == 0 and "Usage:" in r.stdout


@pytest.mark.slow
def test_the_console_script_runs_in_a_real_process(filled: StoreLocation) -> None:
    code = "from tem_continual.cli import main; main()"
    r = subprocess.run(
        [sys.executable, "-c", code, "ls", "--json", *filled.cli_args()],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert {e["name"] for e in json.loads(r.stdout)} == {"source", "target2"}
    bad = subprocess.run(
        [sys.executable, "-c", code, "show", "nope", *filled.cli_args()],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 1 and "Traceback" not in bad.stderr


@pytest.fixture(scope="module")
def cli_store(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("cli") / "store"
    with HeadStore(root, create=True) as s:
        core_id = s.save_core(tiny_model(0))
        s.save_head("a", tiny_head(0), core_id)
        s.save_head("a", tiny_head(1), core_id)
    return root


ARGS = st.lists(
    st.one_of(
        st.sampled_from(
            [
                *("a", "b", "--version", "--json", "--all", "--store", "--blob-dir"),
                *("1", "0", "-1", "--yes", "--clean", str(2**63), str(2**70)),
            ]
        ),
        st.text(max_size=12),
        st.integers(-3, 10**12).map(str),
    ),
    max_size=5,
)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(command=st.sampled_from(["ls", "show", "verify", "rm", "restore"]), args=ARGS)
def test_any_options_either_work_or_fail_with_a_message(cli_store, command, args) -> None:
    """Whatever the arguments: exit 0, or 1 with 'error: ...', or 2 (usage); no traceback."""
    if "--store" not in args:
        args = [*args, "--store", str(cli_store)]
    r = CliRunner().invoke(main, [command, *args])
    assert r.exit_code in (0, 1, 2), (args, r.output)
    if r.exit_code != 0:
        assert r.stderr.strip(), (args, r.output)
    if r.exit_code == 1:  # an error, or verify finding bad files (e.g. under another --blob-dir)
        assert r.stderr.startswith("error: ") or (
            command == "verify" and "problem(s)" in r.stderr
        ), (args, r.stderr)
    assert r.exception is None or isinstance(r.exception, SystemExit), (args, r.exception)
    # the store outlives whatever was tried (rm only soft-deletes)
    with HeadStore(cli_store, create=False) as s:
        assert s.verify() == []
