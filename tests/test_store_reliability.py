"""The store under crashes, concurrent writers and damaged files (real processes, real files).

Writers are real processes (from a forkserver that imported torch once) killed with SIGKILL at
random moments; damaged files are real files with flipped bytes, cut short or removed.
"""

from __future__ import annotations

import random
import re
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sqlalchemy import update
from store_support import (
    BACKENDS,
    StoreLocation,
    context,
    drain,
    make_location,
    same_tensors,
)
from store_writer import tiny_head, tiny_model, writer

from tem_continual.errors import CoreMismatchError, IntegrityError, TemContinualError
from tem_continual.store import HeadStore, blobs
from tem_continual.store.schema import heads

KILLS = 60
FRESH_STORE_KILLS = 12


@pytest.fixture(params=BACKENDS)
def loc(request, tmp_path: Path):
    yield from make_location(request.param, tmp_path)


def _check_whole(store: HeadStore, env: str, reported: dict[int, int]) -> list[int]:
    """Every live version loads, verifies and holds exactly the head its writer saved."""
    assert store.verify() == []
    versions = store.versions(env)
    assert versions == list(range(1, len(versions) + 1))
    for v in versions:
        info = store.show(env, v)
        seed = info.metrics["seed"]
        assert same_tensors(store.load(env, v).head, tiny_head(seed)), (v, seed)
    for v, seed in reported.items():  # every save a writer saw return is there, intact
        assert v in versions and store.show(env, v).metrics["seed"] == seed
    return versions


def _kill_writers(loc: StoreLocation, env: str, kills: int, rng: random.Random) -> dict[int, int]:
    """Start a writer, SIGKILL it at a random moment; ``kills`` times. (version -> seed) seen."""
    ctx = context()
    reported: dict[int, int] = {}
    for k in range(kills):
        seeds = list(range(1000 * k, 1000 * k + 50))
        rx, tx = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=writer, args=(loc.location, loc.blob_dir, env, seeds, tx, None))
        proc.start()
        tx.close()
        early: list[bytes] = []
        if k % 2 and rx.poll(10):
            # half the kills land while heads are being saved (after "ready") ...
            rx.recv_bytes()
            if k % 4 == 3 and rx.poll(10):
                # ... a quarter after the first save returned, so that however slow the
                # machine, some saves are seen to finish before their writer dies ...
                early.append(rx.recv_bytes())
            time.sleep(rng.uniform(0.0, 0.03))
        else:
            # ... half anywhere from process start: opening, saving the core, saving heads
            time.sleep(rng.uniform(0.0, 0.12))
        proc.kill()
        proc.join(10)
        assert proc.exitcode is not None
        for msg in early + drain(rx):
            if msg != b"ready":
                version, seed = map(int, msg.split())
                assert version not in reported
                reported[version] = seed
        rx.close()
    return reported


@pytest.mark.slow
def test_writers_killed_mid_save_leave_only_whole_versions(loc: StoreLocation) -> None:
    rng = random.Random(4)
    with loc.open() as s:  # the store exists; writers open it, save the core again, add heads
        s.save_core(tiny_model(0))
    reported = _kill_writers(loc, "target2", KILLS, rng)
    with loc.open() as store:
        versions = _check_whole(store, "target2", reported)
        assert len(reported) > 0  # some saves finished before their writer died
        # the store takes new writes, numbered after everything committed
        core_id = store.find_core("writer")
        assert store.save_head("target2", tiny_head(7), core_id) == len(versions) + 1
        assert store.verify() == []


@pytest.mark.slow
def test_writers_killed_while_creating_a_store_leave_a_usable_store(tmp_path, loc) -> None:
    rng = random.Random(5)
    ctx = context()
    for k in range(FRESH_STORE_KILLS):
        if loc.backend == "sqlite":
            where = StoreLocation("sqlite", str(tmp_path / f"fresh{k}"), None, tmp_path)
        else:
            where = loc  # one database schema, created by whichever writer gets there first
        rx, tx = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=writer, args=(where.location, where.blob_dir, "a", [k], tx, None))
        proc.start()
        tx.close()
        time.sleep(rng.uniform(0.0, 0.08))
        proc.kill()
        proc.join(10)
        rx.close()
        with where.open() as store:
            assert store.verify() == []
            core_id = store.save_core(tiny_model(0), key="writer")
            v = store.save_head("a", tiny_head(k + 100), core_id, metrics={"seed": k + 100})
            assert same_tensors(store.load("a", v).head, tiny_head(k + 100))


@pytest.mark.slow
def test_two_writers_for_one_environment_get_distinct_versions(loc: StoreLocation) -> None:
    """Both also race to create the store and to save the same core first."""
    ctx = context()
    per_writer = 20
    barrier = ctx.Barrier(2)
    pipes, procs = [], []
    for w in range(2):
        rx, tx = ctx.Pipe(duplex=False)
        seeds = list(range(100 * w, 100 * w + per_writer))
        proc = ctx.Process(
            target=writer, args=(loc.location, loc.blob_dir, "a", seeds, tx, barrier)
        )
        proc.start()
        tx.close()
        pipes.append(rx)
        procs.append(proc)
    got: dict[int, int] = {}
    for proc, rx in zip(procs, pipes, strict=True):
        proc.join(120)
        assert proc.exitcode == 0
        for msg in drain(rx):
            if msg != b"ready":
                version, seed = map(int, msg.split())
                assert version not in got, f"version {version} given out twice"
                got[version] = seed
    assert sorted(got) == list(range(1, 2 * per_writer + 1))
    assert sorted(got.values()) == [*range(per_writer), *range(100, 100 + per_writer)]
    with loc.open() as store:
        _check_whole(store, "a", got)


# Damaged files ------------------------------------------------------------------------


@pytest.fixture
def saved(loc: StoreLocation):
    store = loc.open()
    core_id = store.save_core(tiny_model(0))
    store.save_head("target2", tiny_head(1), core_id)
    store.save_head("target2", tiny_head(2), core_id)
    yield store, core_id
    store.close()


def _damage(path: Path, how: str) -> None:
    data = path.read_bytes()
    if how == "flip":
        i = len(data) - 7
        path.write_bytes(data[:i] + bytes([data[i] ^ 0x10]) + data[i + 1 :])
    elif how == "truncate":
        path.write_bytes(data[: len(data) // 2])
    else:
        path.unlink()


WHAT = {"flip": "sha256 mismatch", "truncate": "truncated", "delete": "missing"}


@pytest.mark.parametrize("how", ["flip", "truncate", "delete"])
def test_a_damaged_head_file_is_refused_by_load_and_listed_by_verify(saved, how) -> None:
    store, _ = saved
    info = store.show("target2", 2)
    _damage(Path(info.file), how)
    with pytest.raises(IntegrityError) as err:
        HeadStore(store.location if store.directory else _url(store), store.blobs.root).load(
            "target2"
        )
    msg = str(err.value)
    assert "'target2' version 2" in msg and info.file in msg and WHAT[how] in msg
    (problem,) = store.verify()
    assert (problem.env, problem.version, problem.file) == ("target2", 2, info.file)
    assert WHAT[how] in problem.reason
    assert same_tensors(store.load("target2", 1).head, tiny_head(1))  # the others still load


@pytest.mark.parametrize("how", ["flip", "truncate", "delete"])
def test_a_damaged_core_file_is_refused_naming_the_version_that_needs_it(saved, how) -> None:
    store, core_id = saved
    (core,) = store.list_cores()
    _damage(Path(core.file), how)
    fresh = HeadStore(store.location if store.directory else _url(store), store.blobs.root)
    with pytest.raises(IntegrityError) as err:
        fresh.load("target2")
    msg = str(err.value)
    assert core_id in msg and "'target2' version 2" in msg and core.file in msg
    assert WHAT[how] in msg
    (problem,) = store.verify()
    assert problem.core_id == core_id and WHAT[how] in problem.reason


def test_verify_lists_every_bad_file(saved) -> None:
    store, _ = saved
    for v in (1, 2):
        _damage(Path(store.show("target2", v).file), "flip")
    assert [(p.env, p.version) for p in store.verify()] == [("target2", 1), ("target2", 2)]


def test_orphan_files_and_leftover_temporaries_are_harmless(saved) -> None:
    store, core_id = saved
    sha, _ = store.blobs.put(b"not referenced by any row")
    shard = store.blobs.root / "ab"
    shard.mkdir(exist_ok=True)
    (shard / f".{'ab' * 32}.123.dead.tmp").write_bytes(b"half a file")
    assert store.verify() == []
    assert store.save_head("target2", tiny_head(3), core_id) == 3
    assert store.blobs.path(sha).exists()


def _url(store: HeadStore) -> str:
    return store._engine.url.render_as_string(hide_password=False)


def _point_version_at(store: HeadStore, data: bytes, env: str = "target2", v: int = 2) -> None:
    """Replace a version's file by ``data``, recording its hash, as a bad writer would."""
    sha, size = store.blobs.put(data)
    with store._writer().begin() as conn:
        conn.execute(
            update(heads)
            .where(heads.c.env == env, heads.c.version == v)
            .values(blob_sha256=sha, blob_size=size)
        )


@settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(data=st.binary(max_size=300))
def test_any_bytes_recorded_as_a_head_are_refused_with_a_store_error(saved, data) -> None:
    store, _ = saved
    _point_version_at(store, data)
    with pytest.raises(TemContinualError) as err:
        store.load("target2", 2)
    assert isinstance(err.value, (IntegrityError, CoreMismatchError))
    assert "'target2' version 2" in str(err.value)
    assert [(p.env, p.version) for p in store.verify()] == [("target2", 2)]


@settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(
    tensors=st.dictionaries(
        st.sampled_from(["encoder.net.0.weight", "encoder.net.0.bias", "decoder.net.2.bias", "x"]),
        st.lists(st.integers(0, 5), min_size=0, max_size=3),
        max_size=4,
    ),
    core_meta=st.booleans(),
)
def test_any_wrong_safetensors_head_is_refused_naming_both_ids(saved, tensors, core_meta) -> None:
    import torch

    store, core_id = saved
    data = blobs.encode(
        {k: torch.zeros(shape) for k, shape in tensors.items()},
        {"core_id": core_id} if core_meta else {},
    )
    _point_version_at(store, data)
    with pytest.raises(CoreMismatchError) as err:
        store.load("target2", 2)
    msg = str(err.value)
    assert core_id in msg and "'target2' version 2" in msg
    assert len(set(re.findall(r"[0-9a-f]{64}", msg))) == 2 or not core_meta
    assert len(store.verify()) == 1


_JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3)
    ),
    max_leaves=12,
)


def _framed(header: bytes, data: bytes = b"") -> bytes:
    import struct

    return struct.pack("<Q", len(header)) + header + data


@settings(max_examples=300, deadline=None)
@given(
    header=st.dictionaries(
        st.text(max_size=6),
        _JSON | st.fixed_dictionaries({"dtype": _JSON, "shape": _JSON, "data_offsets": _JSON}),
        max_size=3,
    ),
    data=st.binary(max_size=16),
)
def test_any_framed_json_header_parses_or_is_a_bad_file(header, data) -> None:
    """Whatever a safetensors header holds (an unhashable dtype, a shape of strings), the
    parser answers with tensors or BadFile, never another exception."""
    import json

    raw = _framed(json.dumps(header).encode(), data)
    try:
        blobs.parse_header(raw)
    except blobs.BadFile as exc:
        assert str(exc)


def test_a_deeply_nested_header_is_a_bad_file_not_a_recursion_error() -> None:
    with pytest.raises(blobs.BadFile, match="not JSON"):
        blobs.parse_header(_framed(b"[" * 200_000))
    with pytest.raises(blobs.BadFile, match="unknown dtype"):
        blobs.parse_header(_framed(b'{"w": {"dtype": [], "shape": [], "data_offsets": [0, 0]}}'))
    assert blobs.file_info({blobs.META_KEY: "[" * 200_000}) == {}


def test_putting_bytes_already_stored_makes_the_file_young_again(tmp_path: Path) -> None:
    """A file put again (a seeded rerun writing the same core) is about to be named by a row;
    `verify --clean` spares young orphans, so the put must reset the file's age."""
    import os

    d = blobs.BlobDir(tmp_path / "blobs")
    sha, _ = d.put(b"the same bytes")
    old = time.time() - 3600
    os.utime(d.path(sha), (old, old))
    assert d.put(b"the same bytes") == (sha, 14)
    assert time.time() - d.path(sha).stat().st_mtime < 60
