"""The catalogue under damage: row digests, verify of rows, files and links, bit flips in a real
store.db (hypothesis), orphan and temporary files, rm/restore. Real SQLite files throughout."""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import time
from pathlib import Path

import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sqlalchemy import update
from store_support import BACKENDS, StoreLocation, make_location, same_tensors
from store_writer import tiny_head, tiny_model

from tem_continual.cli import main
from tem_continual.errors import IntegrityError, NotFoundError, TemContinualError
from tem_continual.protocol import EnvSpec
from tem_continual.store import HeadStore, digests
from tem_continual.store.schema import environments, heads

PROTOCOL = {"name": "p", "model": {"core_channels": [16, 32]}, "seed": 3}


@pytest.fixture(params=BACKENDS)
def loc(request, tmp_path: Path):
    yield from make_location(request.param, tmp_path)


def _fill(store: HeadStore) -> str:
    core_id = store.save_core(tiny_model(0), key="k")
    spec = EnvSpec(name="source", frame_size=16).to_dict()
    store.save_head(
        "source", tiny_model(0), protocol=PROTOCOL, provenance={"env_spec": spec}, metrics={"m": 1}
    )
    for i in range(2):
        store.save_head("target2", tiny_head(i), core_id, parent=("source", 1), metrics={"i": i})
    return core_id


@pytest.fixture
def filled(loc: StoreLocation):
    store = loc.open()
    core_id = _fill(store)
    yield store, core_id, loc
    store.close()


def _sql(store: HeadStore, statement) -> None:
    """Change the catalogue behind the store's back (as damage or a careless tool would)."""
    with store._writer().begin() as conn:
        conn.execute(statement)


def run(*args: str):
    return CliRunner().invoke(main, list(args))


def _no_traceback(r) -> None:
    assert r.exception is None or isinstance(r.exception, SystemExit), r.exception
    assert "Traceback" not in r.output


# Rows ---------------------------------------------------------------------------------


def test_every_row_carries_a_digest_of_its_content(filled) -> None:
    store, _, _ = filled
    with store._engine.connect() as conn:
        for table in ("cores", "core_keys", "environments", "heads"):
            rows = conn.exec_driver_sql(f"SELECT * FROM {table}").mappings().all()
            assert rows
            for r in rows:
                assert r["row_digest"] == digests.digest(table, r)
        for r in conn.exec_driver_sql("SELECT * FROM heads").mappings().all():
            assert r["state_digest"] == digests.state_digest(r)
    assert store.verify() == []


def test_invalid_json_in_a_row_is_reported_and_the_rest_still_reads(filled) -> None:
    store, _, loc = filled
    _sql(
        store,
        update(heads)
        .where(heads.c.env == "target2", heads.c.version == 1)
        .values(metrics="{not json"),
    )
    problems = store.verify()
    assert {(p.env, p.version, p.table) for p in problems} == {("target2", 1, "heads")}
    assert any("not valid JSON" in p.reason for p in problems)
    envs = {e.name: e for e in store.list()}
    assert envs["source"].problems == () and envs["target2"].versions == [1, 2]
    assert any("version 1" in p for p in envs["target2"].problems)
    with pytest.raises(IntegrityError, match=r"'target2' version 1.*table heads"):
        store.show("target2", 1)
    assert store.show("target2", 1, strict=False).metrics == {}
    with pytest.raises(IntegrityError, match=r"'target2' version 1"):
        store.load("target2", 1)
    assert same_tensors(store.load("target2", 2).head, tiny_head(1))
    for cmd in (["ls"], ["ls", "--json"], ["show", "target2", "--version", "1"], ["verify"]):
        r = run(*cmd, *loc.cli_args())
        _no_traceback(r)
        assert r.exit_code == 1 and "'target2'" in r.output and "version 1" in r.output, cmd
    ls = run("ls", *loc.cli_args())
    assert "source" in ls.stdout and "target2" in ls.stdout  # the listing goes on


def test_a_silently_changed_text_is_caught_by_its_digest(filled) -> None:
    store, _, _ = filled
    text = store.show("source").protocol
    assert text is not None and text["model"]["core_channels"] == [16, 32]
    with store._engine.connect() as conn:
        raw = conn.exec_driver_sql("SELECT protocol FROM heads WHERE env = 'source'").scalar()
    assert "[16,32]" in raw
    _sql(
        store,
        update(heads)
        .where(heads.c.env == "source")
        .values(protocol=raw.replace("[16,32]", "[16.32]")),
    )
    (problem,) = store.verify()
    assert (problem.env, problem.version) == ("source", 1) and "row_digest" in problem.reason
    with pytest.raises(IntegrityError, match="row_digest"):
        store.show("source")
    with pytest.raises(IntegrityError):
        store.load("source")


def test_changed_metrics_or_deletion_are_caught_by_the_state_digest(filled) -> None:
    store, _, _ = filled
    _sql(
        store,
        update(heads).where(heads.c.env == "target2", heads.c.version == 2).values(deleted=True),
    )
    (problem,) = store.verify()
    assert (problem.env, problem.version) == ("target2", 2) and "state_digest" in problem.reason


def test_a_head_row_pointed_at_another_environments_blob_is_refused(filled) -> None:
    store, _, _ = filled
    other = store.show("target2", 1)
    _sql(
        store,
        update(heads)
        .where(heads.c.env == "source")
        .values(blob_sha256=other.blob_sha256, blob_size=other.blob_size),
    )
    problems = store.verify()
    assert [(p.env, p.version) for p in problems] == [("source", 1)]
    assert "belongs to environment 'target2'" in problems[0].reason
    with pytest.raises(IntegrityError, match="belongs to environment 'target2'"):
        store.load("source")
    assert same_tensors(store.load("target2", 1).head, tiny_head(0))  # the owner still loads


def test_a_head_row_pointed_at_another_version_of_its_environment_is_refused(filled) -> None:
    store, _, _ = filled
    v1 = store.show("target2", 1)
    _sql(
        store,
        update(heads)
        .where(heads.c.env == "target2", heads.c.version == 2)
        .values(blob_sha256=v1.blob_sha256, blob_size=v1.blob_size),
    )
    with pytest.raises(IntegrityError, match="belongs to version 1"):
        store.load("target2", 2)
    assert [(p.env, p.version) for p in store.verify()] == [("target2", 2)]


def test_a_damaged_version_counter_hands_out_no_version(filled) -> None:
    """An environments row changed behind the store's back (next_version 1029) is refused by
    save_head, not used and re-signed: verify keeps reporting it, the versions stay 1-2."""
    store, core_id, _ = filled
    _sql(
        store,
        update(environments).where(environments.c.name == "target2").values(next_version=1029),
    )
    with pytest.raises(IntegrityError, match=r"table environments in .*row_digest"):
        store.save_head("target2", tiny_head(5), core_id)
    assert store.versions("target2") == [1, 2]
    assert any(p.table == "environments" for p in store.verify())


def test_verify_reports_every_problem_and_never_stops_at_the_first(filled) -> None:
    store, _, _ = filled
    _sql(
        store,
        update(heads)
        .where(heads.c.env == "target2", heads.c.version == 1)
        .values(provenance="[1,"),
    )
    Path(store.show("target2", 2).file).unlink()
    _sql(
        store,
        update(heads).where(heads.c.env == "source").values(parent_env="nowhere", parent_version=9),
    )
    found = {(p.env, p.version) for p in store.verify()}
    assert found == {("target2", 1), ("target2", 2), ("source", 1)}


# Bit flips in a real store.db ----------------------------------------------------------


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    """A real SQLite store, closed (its WAL checkpointed), and what the API reads from it."""
    root = tmp_path_factory.mktemp("pristine") / "store"
    with HeadStore(root, create=True) as s:
        _fill(s)
        s.rm("target2", 1)
    with HeadStore(root) as s:
        seen = _everything(s)
    wal = root / "store.db-wal"
    assert not wal.exists() or wal.stat().st_size == 0  # all in store.db (a reader's empty WAL)
    return root, (root / "store.db").read_bytes(), seen


def _everything(store: HeadStore) -> dict:
    """All the API shows of a store (listing, every version's record, every head's tensors)."""
    out: dict = {"list": [e.to_dict() for e in store.list(include_deleted=True)]}
    out["cores"] = [{**c.to_dict(), "file": None} for c in store.list_cores()]
    for env in out["list"]:
        for v in env["versions"] + env["deleted_versions"]:
            info = store.show(env["name"], v).to_dict()
            info.pop("file")
            out[f"{env['name']}/{v}"] = info
            if v in env["versions"]:
                head = store.load(env["name"], v).head.state_dict()
                out[f"{env['name']}/{v}/tensors"] = {k: t.tolist() for k, t in head.items()}
    return out


@settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(bits=st.lists(st.integers(min_value=0), min_size=1, max_size=3))
def test_bit_flips_in_store_db_give_a_clean_error_or_a_report_never_a_silent_change(
    pristine, tmp_path_factory, bits
) -> None:
    root, data, seen = pristine
    flipped = bytearray(data)
    for b in bits:
        i = b % (len(flipped) * 8)
        flipped[i // 8] ^= 1 << (i % 8)
    copy = tmp_path_factory.mktemp("flip") / "store"
    copy.mkdir()
    (copy / "store.db").write_bytes(bytes(flipped))
    (copy / "blobs").symlink_to(root / "blobs")
    try:
        with HeadStore(copy) as store:
            problems = store.verify()
            if not problems:
                assert _everything(store) == seen, "verify passed but the store reads differently"
    except TemContinualError as exc:
        assert str(exc) and "\n" not in str(exc), str(exc)
    for cmd in (["ls", "--all"], ["verify"], ["show", "target2", "--version", "2"]):
        r = run(*cmd, "--store", str(copy))
        _no_traceback(r)
        assert r.exit_code in (0, 1), (cmd, r.output)
        if r.exit_code:
            assert r.stderr.strip()
    assert (root / "store.db").read_bytes() == data  # the original is untouched


def test_a_name_that_is_not_utf8_prints_as_escapes_in_a_real_process(pristine, tmp_path) -> None:
    """A flipped byte that leaves a name undecodable (kept as a surrogate escape) is printed as
    a backslash escape by every store command in a real process, whose stdout is strict UTF-8,
    and verify reports the row; no UnicodeEncodeError, no traceback."""
    import subprocess
    import sys

    root, data, _ = pristine
    assert data.count(b"target2") > 0
    copy = tmp_path / "store"
    copy.mkdir()
    (copy / "store.db").write_bytes(data.replace(b"target2", b"targe\xff2"))
    (copy / "blobs").symlink_to(root / "blobs")
    code = "from tem_continual.cli import main; main()"
    env = {**os.environ, "PYTHONIOENCODING": "utf-8:strict"}
    for cmd in (["ls", "--all"], ["ls", "--json"], ["verify"]):
        r = subprocess.run(
            [sys.executable, "-c", code, *cmd, "--store", str(copy)],
            capture_output=True,
            text=True,
            timeout=120,
            env=env,
        )
        assert "Traceback" not in r.stderr, (cmd, r.stderr[-1500:])
        assert r.returncode == 1, (cmd, r.returncode, r.stderr[-500:])  # damage is reported
        out = r.stdout + r.stderr
        assert "environment 'targe\\udcff2' version 2" in out, (cmd, out[-1500:])
        assert "does not match its row_digest" in out, (cmd, out[-1500:])


# Orphans, temporaries, clean ------------------------------------------------------------


def test_orphans_and_temporaries_are_listed_and_only_old_ones_cleaned(filled) -> None:
    store, _, loc = filled
    store.rm("target2", 1)  # a deleted version's file is not an orphan
    sha, _ = store.blobs.put(b"not referenced by any row")
    orphan = store.blobs.path(sha)
    tmp = orphan.parent / f".{sha}.1.dead.tmp"
    tmp.write_bytes(b"half")
    orphans, temporaries = store.leftovers()
    assert orphans == [orphan] and temporaries == [tmp]
    assert store.verify() == []
    r = run("verify", "--json", *loc.cli_args())
    report = json.loads(r.stdout)
    assert r.exit_code == 0 and report["orphans"] == [str(orphan)]
    assert report["temporaries"] == [str(tmp)] and report["deleted_heads"] == 1
    assert store.clean() == []  # too young: a writer may be about to name it
    old = time.time() - 3600
    for p in (orphan, tmp):
        os.utime(p, (old, old))
    r = run("verify", "--clean", *loc.cli_args())
    assert r.exit_code == 0 and f"removed: {orphan}" in r.stdout
    assert not orphan.exists() and not tmp.exists()
    assert store.verify() == [] and store.restore("target2") == [1]
    assert same_tensors(store.load("target2", 1).head, tiny_head(0))


# rm and restore -------------------------------------------------------------------------


def test_restore_brings_deleted_versions_back(filled) -> None:
    store, _, loc = filled
    assert store.rm("target2") == [1, 2]
    r = run("restore", "target2", "--version", "2", *loc.cli_args())
    assert r.exit_code == 0 and "restored target2 version 2" in r.stdout
    assert store.versions("target2") == [2]
    assert run("restore", "target2", *loc.cli_args()).exit_code == 0
    assert store.versions("target2") == [1, 2] and store.verify() == []
    again = run("restore", "target2", *loc.cli_args())
    assert again.exit_code == 1 and "no deleted version" in again.stderr
    with pytest.raises(NotFoundError, match="is not deleted"):
        store.restore("target2", 1)


@pytest.mark.parametrize("answer, kept", [("n\n", True), ("y\n", False)])
def test_rm_of_every_version_asks_on_a_terminal(filled, monkeypatch, answer, kept) -> None:
    store, _, loc = filled
    monkeypatch.setattr("tem_continual.cli.store._interactive", lambda: True)
    r = CliRunner().invoke(main, ["rm", "target2", *loc.cli_args()], input=answer)
    _no_traceback(r)
    assert "delete every version of target2 (1-2)" in r.output
    assert (store.versions("target2") == [1, 2]) == kept
    assert r.exit_code == (1 if kept else 0)


def test_rm_deletes_only_the_versions_it_asked_about(filled, monkeypatch) -> None:
    """A head saved by another run while the question is open is not deleted with the rest."""
    store, core_id, loc = filled
    monkeypatch.setattr("tem_continual.cli.store._interactive", lambda: True)

    def meanwhile(question: str, **_: object) -> bool:
        assert "(1-2)" in question
        store.save_head("target2", tiny_head(7), core_id)  # version 3, saved elsewhere
        return True

    monkeypatch.setattr("click.confirm", meanwhile)
    r = CliRunner().invoke(main, ["rm", "target2", *loc.cli_args()])
    _no_traceback(r)
    assert r.exit_code == 0 and "deleted target2 version 1-2 " in r.output
    assert store.versions("target2") == [3]


@pytest.mark.parametrize("version", [str(2**63), str(2**70), "9223372036854775808"])
@pytest.mark.parametrize("cmd", ["show", "rm", "restore", "predict"])
def test_a_huge_version_is_a_usage_error(filled, cmd, version) -> None:
    _, _, loc = filled
    extra = ["--out", "x.png"] if cmd == "predict" else []
    args = loc.cli_args() if cmd != "predict" else ["--store", *loc.cli_args()[1:2]]
    r = run(cmd, "target2", "--version", version, *extra, *args)
    _no_traceback(r)
    assert r.exit_code == 2 and "--version" in r.stderr


def test_load_of_a_huge_version_is_a_store_error(filled) -> None:
    store, _, _ = filled
    for v in (2**31, 2**70, 10**5000):
        with pytest.raises(TemContinualError, match="expected an integer from 1") as err:
            store.load("target2", v)
        assert len(str(err.value)) < 200


def test_a_database_edited_with_the_sqlite3_shell_is_reported(tmp_path: Path) -> None:
    with HeadStore(tmp_path / "s", create=True) as s:
        _fill(s)
    with sqlite3.connect(tmp_path / "s" / "store.db") as conn:
        conn.execute("UPDATE heads SET n_params = n_params + 1 WHERE env = 'source'")
    with HeadStore(tmp_path / "s") as s:
        assert [(p.env, p.table) for p in s.verify()] == [("source", "heads")]
    shutil.rmtree(tmp_path / "s")
