"""Reading a store writes nothing: read-only SQLite, no store created by a read, and a store
owned by another user (mode 755/644) that answers ls, show, verify and load as the owner's.

The other user is ``nobody``, in a forked child that drops root's ids after the parent imported
everything (the interpreter lives under /root, which ``nobody`` could not start from)."""

from __future__ import annotations

import json
import os
import pwd
import shutil
import tempfile
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner
from store_writer import tiny_head, tiny_model

from tem_continual.cli import main
from tem_continual.errors import NotFoundError, StoreError
from tem_continual.store import HeadStore


def run(*args: str):
    return CliRunner().invoke(main, list(args))


def _listing(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


def _fill(root: Path) -> None:
    with HeadStore(root, create=True) as s:
        core_id = s.save_core(tiny_model(0))
        s.save_head("source", tiny_model(0), metrics={"m": 0.5})
        s.save_head("target2", tiny_head(1), core_id, parent=("source", 1))
        s.save_head("target2", tiny_head(2), core_id)
        s.rm("target2", 1)


# Reads create nothing ------------------------------------------------------------------


@pytest.mark.parametrize("cmd", [["ls"], ["show", "a"], ["verify"]])
def test_read_commands_on_an_empty_store_db_write_nothing(tmp_path: Path, cmd) -> None:
    real = tmp_path / "elsewhere.db"
    real.touch()
    for store in ("plain", "linked"):
        (tmp_path / store).mkdir()
    (tmp_path / "plain" / "store.db").touch()
    (tmp_path / "linked" / "store.db").symlink_to(real)
    for store in ("plain", "linked"):
        before = _listing(tmp_path)
        r = run(*cmd, "--store", str(tmp_path / store))
        assert r.exit_code == 1 and "no store there yet" in r.stderr, r.output
        assert _listing(tmp_path) == before
    assert real.stat().st_size == 0 and (tmp_path / "plain" / "store.db").stat().st_size == 0


def test_a_read_of_a_missing_sqlite_url_creates_no_database(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path}/new.db"
    for cmd in (["ls"], ["show", "a"], ["verify"]):
        r = run(*cmd, "--store", url, "--blob-dir", str(tmp_path / "blobs"))
        assert r.exit_code == 1 and "no store at" in r.stderr, r.output
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(NotFoundError):
        HeadStore(url, tmp_path / "blobs")
    with HeadStore(url, tmp_path / "blobs", create=True) as s:
        assert s.list() == []
    assert (tmp_path / "new.db").exists()


def test_a_missing_path_raises_unless_asked_to_create(tmp_path: Path) -> None:
    deep = tmp_path / "new" / "deep" / "dir"
    with pytest.raises(NotFoundError, match="no store at"):
        HeadStore(deep)
    assert not (tmp_path / "new").exists()
    with HeadStore(deep, create=True) as s:
        assert s.upgraded_from == 0
    assert (deep / "store.db").exists()


def test_the_reading_connection_is_read_only(tmp_path: Path) -> None:
    _fill(tmp_path / "s")
    with (
        HeadStore(tmp_path / "s") as s,
        s._engine.connect() as conn,
        pytest.raises(Exception, match="readonly"),
    ):
        conn.exec_driver_sql("DELETE FROM heads")
    with HeadStore(tmp_path / "s") as s:
        assert s.versions("target2") == [2]


def test_many_threads_read_one_store_at_once(tmp_path: Path) -> None:
    """A reading store is shared by threads (a server, a thread pool of evaluators): ten at
    once each see the same answers, and no connection is closed under another's feet."""
    from concurrent.futures import ThreadPoolExecutor

    _fill(tmp_path / "s")
    with HeadStore(tmp_path / "s") as s:

        def read(_: int) -> tuple:
            return tuple(
                (tuple(s.versions("target2")), s.show("target2").version) for _ in range(40)
            )

        with ThreadPoolExecutor(10) as pool:
            answers = set(pool.map(read, range(10)))
    assert answers == {tuple(((2,), 2) for _ in range(40))}


def test_reads_leave_a_closed_store_db_byte_identical(tmp_path: Path) -> None:
    _fill(tmp_path / "s")
    db = tmp_path / "s" / "store.db"
    before = db.read_bytes()
    for cmd in (["ls", "--all"], ["show", "target2"], ["verify"], ["verify", "--json"]):
        assert run(*cmd, "--store", str(tmp_path / "s")).exit_code == 0
    with HeadStore(tmp_path / "s") as s:
        s.load("target2")
    assert db.read_bytes() == before


# A store owned by another user ----------------------------------------------------------


def _answers(location: str) -> dict:
    """What a user gets from a store: the listing, records, verify, loaded tensors, the CLI."""
    out: dict = {}
    with HeadStore(location) as s:
        out["list"] = [e.to_dict() for e in s.list(include_deleted=True)]
        out["show"] = [s.show("target2", v).to_dict() for v in (1, 2)]
        out["verify"] = [p.to_dict() for p in s.verify()]
        out["load"] = {
            env: {k: t.tolist() for k, t in s.load(env).state_dict().items()}
            for env in ("source", "target2")
        }
    for cmd in (["ls", "--all"], ["show", "target2"], ["verify"]):
        r = run(*cmd, "--store", location)
        out["cli " + " ".join(cmd)] = (r.exit_code, r.stdout)
    return out


def _as_nobody(work) -> dict:
    """Run ``work()`` in a forked child as ``nobody``; return its JSON answer (or its error)."""
    nobody = pwd.getpwnam("nobody")
    rfd, wfd = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: drop root, answer, exit without running pytest's teardown
        code = 0
        try:
            os.close(rfd)
            os.setgroups([])
            os.setgid(nobody.pw_gid)
            os.setuid(nobody.pw_uid)
            torch.set_num_threads(1)
            payload = json.dumps({"ok": work()})
        except BaseException as exc:  # reported to the parent, which fails the test
            payload = json.dumps({"error": f"{type(exc).__name__}: {exc}"})
            code = 1
        with os.fdopen(wfd, "w") as f:
            f.write(payload)
        os._exit(code)
    os.close(wfd)
    with os.fdopen(rfd) as f:
        text = f.read()
    os.waitpid(pid, 0)
    return json.loads(text)


@pytest.fixture
def foreign_store():
    if os.geteuid() != 0:
        pytest.skip("needs root to act as another user")
    try:
        pwd.getpwnam("nobody")
    except KeyError:
        pytest.skip("no user 'nobody' on this machine")
    top = Path(tempfile.mkdtemp(prefix="tem-ro-", dir="/tmp"))
    try:
        top.chmod(0o755)
        root = top / "store"
        _fill(root)
        for p in [root, *root.rglob("*")]:
            p.chmod(0o755 if p.is_dir() else 0o644)
        yield root
    finally:
        shutil.rmtree(top)


@pytest.mark.parametrize("sidecars", ["none", "left by a reader"])
def test_a_store_owned_by_another_user_reads_as_the_owners(foreign_store: Path, sidecars) -> None:
    location = str(foreign_store)
    owner = _answers(location)  # also imports everything the child will need
    for suffix in ("-wal", "-shm"):
        side = foreign_store / f"store.db{suffix}"
        if sidecars == "none":
            side.unlink(missing_ok=True)
        elif side.exists():
            side.chmod(0o644)
    before = _listing(foreign_store)
    theirs = _as_nobody(lambda: _answers(location))
    assert "error" not in theirs, theirs
    assert theirs["ok"] == json.loads(json.dumps(owner))
    assert owner["verify"] == [] and owner["cli verify"][0] == 0
    assert _listing(foreign_store) == before


def test_writing_to_a_store_owned_by_another_user_is_a_one_line_error(foreign_store) -> None:
    location = str(foreign_store)
    _answers(location)

    def write() -> str:
        with HeadStore(location) as s:
            try:
                s.rm("target2", 2)
            except StoreError as exc:
                return str(exc)
        return "no error"

    (foreign_store / "store.db-wal").unlink(missing_ok=True)
    (foreign_store / "store.db-shm").unlink(missing_ok=True)
    answer = _as_nobody(write)
    assert "error" not in answer, answer
    message = answer["ok"]
    assert message.startswith(f"store {location}:") and "\n" not in message
    assert "read-only" in message or "readonly" in message or "unable to open" in message
    with HeadStore(location) as s:
        assert s.versions("target2") == [2]
