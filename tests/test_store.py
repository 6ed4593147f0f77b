"""HeadStore: one frozen core, versioned heads per environment; what it keeps and what it refuses.

Every test that takes ``loc`` runs on SQLite and, with TEM_CONTINUAL_TEST_DB_URL set, on
PostgreSQL (a fresh schema per test).
"""

from __future__ import annotations

import json
import math
import pickle
import re
import shutil
import sqlite3
import subprocess
from pathlib import Path

import numpy as np
import pytest
import safetensors.torch
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from safetensors import safe_open
from sqlalchemy import create_engine, text
from store_support import (
    BACKENDS,
    OTHER_ARCH,
    StoreLocation,
    make_location,
    same_tensors,
)
from store_writer import TINY_ARCH, tiny_head, tiny_model

from tem_continual import HeadStore
from tem_continual.errors import (
    CoreMismatchError,
    InvalidNameError,
    NotFoundError,
    SchemaVersionError,
    StoreError,
    TemContinualError,
)
from tem_continual.models.tem import TEM, Core, Head, TEMArchitecture
from tem_continual.protocol import EnvSpec, load_protocol
from tem_continual.store import SCHEMA_VERSION, Provenance, db
from tem_continual.store.schema import metadata

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(params=BACKENDS)
def loc(request, tmp_path: Path):
    yield from make_location(request.param, tmp_path)


@pytest.fixture
def store(loc: StoreLocation):
    s = loc.open()
    yield s
    s.close()


@pytest.fixture
def model() -> TEM:
    return tiny_model(1)


def frames(n: int = 2, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, 16, 16, 3), dtype=np.uint8)


# Round trip ---------------------------------------------------------------------------


def test_round_trip_predicts_bit_identically(store: HeadStore, model: TEM) -> None:
    store.save_core(model)
    version = store.save_head("target2", model)
    loaded = store.load("target2", version)
    obs, actions = frames(3), [[0, 1, 2, 2], [2, 2, 1, 0], [1, 1, 1, 1]]
    assert np.array_equal(loaded.predict(obs, actions), model.predict(obs, actions))
    assert same_tensors(loaded, model)


def test_a_recurrent_core_is_stored_with_its_state_and_rebuilt_from_the_architecture(
    store: HeadStore,
) -> None:
    import dataclasses

    arch = TEMArchitecture(
        dataclasses.replace(TINY_ARCH.model, dynamics="recurrent", state_dim=8), 3, 16
    )
    model = tiny_model(2, arch)
    store.save_core(model)
    version = store.save_head("target2", model)
    loaded = store.load("target2", version)
    assert loaded.arch.model.dynamics == "recurrent"
    assert any(k.startswith("core.predictor.cell.") for k in loaded.state_dict())
    seen, kw = frames(4), {"context_actions": [0, 2, 1]}
    assert np.array_equal(loaded.predict(seen, [1, 2], **kw), model.predict(seen, [1, 2], **kw))
    assert same_tensors(loaded, model)


def test_loaded_model_is_in_eval_mode_with_a_frozen_core(store: HeadStore, model: TEM) -> None:
    store.save_core(model)
    store.save_head("target2", model)
    loaded = store.load("target2")
    assert not loaded.training
    assert all(not p.requires_grad for p in loaded.core.parameters())
    assert all(p.requires_grad for p in loaded.head.parameters())


def test_load_on_the_class_opens_the_default_store(tmp_path: Path, monkeypatch, model) -> None:
    monkeypatch.setenv("TEM_CONTINUAL_STORE", str(tmp_path / "default"))
    monkeypatch.setattr(HeadStore, "_defaults", {})
    with HeadStore(create=True) as s:
        s.save_core(model)
        s.save_head("target2", model)
    loaded = HeadStore.load("target2")
    assert isinstance(loaded, TEM)
    assert np.array_equal(loaded.predict(frames(1)[0], [1, 2]), model.predict(frames(1)[0], [1, 2]))


def test_load_on_the_class_without_a_store_says_where_it_looked(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("TEM_CONTINUAL_STORE", str(tmp_path / "nothing"))
    monkeypatch.setattr(HeadStore, "_defaults", {})
    with pytest.raises(NotFoundError, match=r"no store at .*nothing"):
        HeadStore.load("target2")
    assert not (tmp_path / "nothing").exists()


def test_models_loaded_from_one_store_share_one_core(store: HeadStore, model: TEM) -> None:
    core_id = store.save_core(model)
    store.save_head("a", model)
    store.save_head("b", tiny_head(5), core_id)
    a, b = store.load("a"), store.load("b")
    assert a.core is b.core
    assert not same_tensors(a.head, b.head)


def test_loading_leaves_the_callers_random_state_alone(store: HeadStore, model: TEM) -> None:
    store.save_core(model)
    store.save_head("a", model)
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    store.load("a")
    assert torch.equal(torch.rand(3), expected)


# Content-addressed core -----------------------------------------------------------------


def test_saving_the_same_core_twice_stores_it_once(store: HeadStore, loc, model) -> None:
    a = store.save_core(model)
    b = store.save_core(tiny_model(1))
    assert a == b
    assert len(store.list_cores()) == 1
    assert len(list(loc.blobs.rglob("*.safetensors"))) == 1


def test_each_version_has_its_own_file_naming_its_row(store: HeadStore, model) -> None:
    core_id = store.save_core(model)
    versions = [store.save_head("a", tiny_head(1), core_id) for _ in range(3)]
    infos = [store.show("a", v) for v in versions]
    assert len({i.file for i in infos}) == 3
    for v, info in zip(versions, infos, strict=True):
        with safe_open(info.file, "pt") as f:
            meta = json.loads(f.metadata()["tem-continual"])
        assert (meta["env"], meta["version"], meta["core_id"]) == ("a", v, core_id)
        assert len(meta["row_digest"]) == 64
        assert same_tensors(store.load("a", v).head, tiny_head(1))


def test_core_id_is_a_sha256_that_changes_with_any_weight(store: HeadStore, model) -> None:
    a = store.save_core(model)
    with torch.no_grad():
        model.core.predictor.out.bias[0] += 1e-6
    b = store.save_core(model)
    assert a != b
    assert len(a) == 64 and int(a, 16) >= 0


def test_a_core_saved_without_its_model_needs_its_architecture(store: HeadStore, model) -> None:
    with pytest.raises(StoreError, match="needs its architecture"):
        store.save_core(model.core)
    assert store.save_core(model.core, TINY_ARCH) == store.save_core(model)
    assert store.save_core(model.core, TINY_ARCH.to_dict()) == store.save_core(model)


def test_a_core_that_does_not_match_its_architecture_is_refused(store: HeadStore, model) -> None:
    with pytest.raises(CoreMismatchError, match="does not match its architecture"):
        store.save_core(model.core, OTHER_ARCH)


def test_load_core_returns_a_frozen_core(store: HeadStore, model) -> None:
    core_id = store.save_core(model)
    core = store.load_core(core_id)
    assert isinstance(core, Core)
    assert not core.training and all(not p.requires_grad for p in core.parameters())
    assert same_tensors(core, model.core)


def test_find_core_by_key_tags_and_architecture(store: HeadStore, model) -> None:
    a = store.save_core(model, key="settings-1:data-1", tags={"protocol": "quick"})
    b = store.save_core(tiny_model(2), key="settings-2:data-1", tags={"protocol": "paper"})
    assert store.find_core("settings-1:data-1") == a
    assert store.find_core("settings-2:data-1") == b
    assert store.find_core("settings-3:data-1") is None
    assert store.find_core(tags={"protocol": "quick"}) == a
    assert store.find_core(tags={"protocol": "other"}) is None
    assert store.find_core("settings-1:data-1", architecture=OTHER_ARCH) is None
    # the same core recorded under a second key is found by both
    store.save_core(model, key="alias")
    assert store.find_core("alias") == a == store.find_core("settings-1:data-1")


def test_find_source_and_find_head(store: HeadStore, model) -> None:
    core_id = store.save_core(model, key="k")
    v = store.save_head("source", model, provenance={"run_key": "r1", "step": 0})
    store.save_head("target1", tiny_head(1), core_id, provenance={"run_key": "r1", "step": 1})
    assert store.find_source("k", "source") == (core_id, v)
    assert store.find_source("other", "source") is None
    assert store.find_head("target1", run_key="r1", step=1) == 1
    assert store.find_head("target1", run_key="r2", step=1) is None
    assert store.find_head("target1", core_id="0" * 64) is None


# Versions -----------------------------------------------------------------------------


def test_versions_are_max_plus_one_per_environment(store: HeadStore, model) -> None:
    core_id = store.save_core(model)
    assert [store.save_head("a", tiny_head(i), core_id) for i in range(3)] == [1, 2, 3]
    assert store.save_head("b", tiny_head(9), core_id) == 1
    assert store.versions("a") == [1, 2, 3]


def test_deleted_versions_are_never_reused(store: HeadStore, model) -> None:
    core_id = store.save_core(model)
    for i in range(3):
        store.save_head("a", tiny_head(i), core_id)
    assert store.rm("a", 3) == [3]
    assert store.save_head("a", tiny_head(7), core_id) == 4
    assert store.rm("a") == [1, 2, 4]
    assert store.save_head("a", tiny_head(8), core_id) == 5
    assert store.versions("a", include_deleted=True) == [1, 2, 3, 4, 5]


def test_load_defaults_to_the_latest_live_version(store: HeadStore, model) -> None:
    core_id = store.save_core(model)
    for i in range(3):
        store.save_head("a", tiny_head(i), core_id)
    store.rm("a", 3)
    assert same_tensors(store.load("a").head, tiny_head(1))
    assert same_tensors(store.load("a", 1).head, tiny_head(0))


def test_a_deleted_version_is_refused_by_load_but_shown(store: HeadStore, model) -> None:
    core_id = store.save_core(model)
    store.save_head("a", tiny_head(0), core_id)
    store.save_head("a", tiny_head(1), core_id)
    store.rm("a", 1)
    with pytest.raises(NotFoundError, match=r"'a' version 1 was deleted.*versions: 2"):
        store.load("a", 1)
    info = store.show("a", 1)
    assert info.deleted and info.deleted_at
    assert [e.name for e in store.list()] == ["a"]
    with pytest.raises(NotFoundError, match="version 1 was deleted"):
        store.rm("a", 1)


def test_an_environment_with_every_version_deleted_is_not_listed(store, model) -> None:
    core_id = store.save_core(model)
    store.save_head("a", tiny_head(0), core_id)
    store.rm("a")
    assert store.list() == []
    assert [e.name for e in store.list(include_deleted=True)] == ["a"]
    with pytest.raises(NotFoundError, match="every version is deleted: 1"):
        store.load("a")


# Refusals -----------------------------------------------------------------------------


def test_an_unknown_environment_lists_the_environments(store: HeadStore, model) -> None:
    core_id = store.save_core(model)
    store.save_head("source", model)
    store.save_head("target1", tiny_head(1), core_id)
    with pytest.raises(NotFoundError, match=r"no environment 'target9'.*source, target1"):
        store.load("target9")
    with pytest.raises(NotFoundError, match=r"no environment 'target9'"):
        store.show("target9")


def test_an_unknown_version_lists_the_versions(store: HeadStore, model) -> None:
    store.save_core(model)
    store.save_head("a", model)
    store.save_head("a", model)
    with pytest.raises(NotFoundError, match=r"'a' version 7 does not exist.*versions: 1, 2"):
        store.load("a", 7)


@pytest.mark.parametrize("bad", ["", "../x", "a/b", ".hidden", "x" * 65, "sp ace", "é", 3, None])
def test_invalid_environment_names_are_refused(store: HeadStore, model, bad) -> None:
    core_id = store.save_core(model)
    with pytest.raises(InvalidNameError):
        store.save_head(bad, model, core_id)
    with pytest.raises(InvalidNameError):
        store.load(bad)


def test_a_head_that_does_not_fit_the_core_names_both_ids(store: HeadStore, model) -> None:
    core_id = store.save_core(model)
    wrong = Head(OTHER_ARCH)
    with pytest.raises(CoreMismatchError) as err:
        store.save_head("a", wrong, core_id)
    msg = str(err.value)
    assert f"does not fit core {core_id}" in msg
    assert len(set(re.findall(r"[0-9a-f]{64}", msg))) == 2  # the head's id and the core's


def test_a_model_whose_core_is_not_the_given_core_names_both_ids(store, model) -> None:
    other_id = store.save_core(tiny_model(2))
    own_id = store.save_core(model)
    with pytest.raises(CoreMismatchError) as err:
        store.save_head("a", model, other_id)
    assert own_id in str(err.value) and other_id in str(err.value)


def test_a_model_whose_core_is_not_stored_is_refused(store: HeadStore, model) -> None:
    with pytest.raises(NotFoundError, match="save_core it first"):
        store.save_head("a", model)


def test_loading_onto_another_core_names_both_ids(store: HeadStore, model) -> None:
    core_id = store.save_core(model)
    other_id = store.save_core(tiny_model(2))
    store.save_head("a", model)
    with pytest.raises(CoreMismatchError) as err:
        store.load("a", core_id=other_id)
    assert core_id in str(err.value) and other_id in str(err.value)


def test_an_unknown_core_lists_the_cores(store: HeadStore, model) -> None:
    core_id = store.save_core(model)
    with pytest.raises(NotFoundError, match=f"no core 'f{{64}}'.*cores: {core_id}"):
        store.load_core("f" * 64)


def test_a_parent_must_exist(store: HeadStore, model) -> None:
    core_id = store.save_core(model)
    with pytest.raises(NotFoundError, match="parent: no environment 'source'"):
        store.save_head("a", model, parent=("source", 1))
    v = store.save_head("source", model)
    w = store.save_head("a", tiny_head(1), core_id, parent=("source", v))
    assert store.show("a", w).parent == ("source", 1)
    assert store.show("a", store.save_head("a", tiny_head(2), core_id, parent=w)).parent == (
        "a",
        1,
    )


@pytest.mark.parametrize(
    "provenance, match",
    [
        ({"env_spec": {"name": "x", "frame_size": 3}}, "frame_size"),
        ({"env_spec": {"nmae": "x"}}, "unknown key"),
        ({"target_observations": -1}, "at least 0"),
        ({"dataset_hash": 5}, "expected a string"),
        ({1: "x"}, "keys must be strings"),
        ({"extra_thing": object()}, "cannot be stored as JSON"),
        ("text", "expected a Provenance or a mapping"),
    ],
)
def test_bad_provenance_is_refused(store: HeadStore, model, provenance, match) -> None:
    store.save_core(model)
    with pytest.raises(StoreError, match=match):
        store.save_head("a", model, provenance=provenance)
    assert store.list() == []


@pytest.mark.parametrize("metrics", [{"mse": math.nan}, {"mse": math.inf}, {"x": object()}, [1]])
def test_metrics_must_be_strict_json(store: HeadStore, model, metrics) -> None:
    store.save_core(model)
    with pytest.raises(StoreError):
        store.save_head("a", model, metrics=metrics)
    store.save_head("a", model)
    with pytest.raises(StoreError):
        store.record_metrics("a", 1, metrics)


# What each version records -------------------------------------------------------------


def test_a_version_records_protocol_provenance_parent_and_metrics(store, model) -> None:
    protocol = load_protocol(ROOT / "protocols" / "quick.yaml")
    spec = protocol.env("target2")
    core_id = store.save_core(model)
    store.save_head("source", model)
    v = store.save_head(
        "target2",
        tiny_head(3),
        core_id,
        protocol=protocol,
        provenance=Provenance(
            env_spec=spec.to_dict(),
            dataset_hash="ab" * 32,
            target_observations=1,
            target_transitions=0,
            method="paper",
            extra={"run_key": "r"},
        ),
        metrics={"one_step_mse": 0.0056},
        parent=("source", 1),
    )
    info = store.show("target2", v)
    assert info.core_id == core_id
    assert info.architecture == TINY_ARCH.to_dict()
    assert info.protocol_name == "quick" and info.protocol == protocol.to_dict()
    assert EnvSpec.from_dict(info.provenance["env_spec"]) == spec
    assert info.provenance["dataset_hash"] == "ab" * 32
    assert info.provenance["target_observations"] == 1
    assert info.provenance["method"] == "paper" and info.provenance["run_key"] == "r"
    assert info.parent == ("source", 1) and info.metrics == {"one_step_mse": 0.0056}
    assert info.created_at.endswith("+00:00") and not info.deleted
    assert info["provenance"] is info.provenance  # mapping access, as JSON readers use it
    assert json.loads(json.dumps(info.to_dict()))["parent"] == {"env": "source", "version": 1}


def test_record_metrics_merges_and_list_shows_the_latest(store: HeadStore, model) -> None:
    store.save_core(model)
    store.save_head("a", model, metrics={"one_step_mse": 0.5})
    store.save_head("a", model, metrics={"one_step_mse": 0.4})
    merged = store.record_metrics("a", 2, {"kstep_mse": 0.9})
    assert merged == {"one_step_mse": 0.4, "kstep_mse": 0.9}
    (env,) = store.list()
    assert env.latest_metrics == merged
    with pytest.raises(NotFoundError):
        store.record_metrics("a", 3, {"x": 1})


def test_list_reports_versions_head_sizes_and_cores(store: HeadStore, model) -> None:
    core_id = store.save_core(model)
    store.save_head("b", model)
    store.save_head("a", tiny_head(1), core_id)
    store.save_head("a", tiny_head(2), core_id)
    envs = store.list()
    assert [(e.name, e.versions, e.latest) for e in envs] == [("a", [1, 2], 2), ("b", [1], 1)]
    assert all(e.core_ids == [core_id] for e in envs)
    head_params = sum(p.numel() for p in model.head.parameters())
    assert all(e.head_params == head_params for e in envs)
    assert all(0 < e.head_bytes < store.list_cores()[0].blob_size for e in envs)


# Files and database readable without tem-continual --------------------------------------


def test_files_load_with_plain_safetensors_load_file(store: HeadStore, model) -> None:
    core_id = store.save_core(model)
    v = store.save_head("a", model)
    info, core = store.show("a", v), store.list_cores()[0]
    head_tensors = safetensors.torch.load_file(info.file)
    core_tensors = safetensors.torch.load_file(core.file)
    with safe_open(info.file, "pt") as f:
        meta = json.loads(f.metadata()["tem-continual"])
    assert meta["core_id"] == core_id and meta["format"] == "tem-continual/head"
    arch = TEMArchitecture.from_dict(meta["architecture"])
    assert arch == TINY_ARCH
    rebuilt = TEM(arch)
    rebuilt.head.load_state_dict(head_tensors)
    rebuilt.core.load_state_dict(core_tensors)
    obs = frames(1)[0]
    assert np.array_equal(rebuilt.predict(obs, [0, 2]), model.predict(obs, [0, 2]))


def test_the_database_opens_with_the_sqlite3_shell(tmp_path: Path, model) -> None:
    with HeadStore(tmp_path / "s", create=True) as s:
        s.save_core(model)
        s.save_head("target2", model)
    path = tmp_path / "s" / "store.db"
    query = "SELECT env, version, deleted FROM heads; SELECT max(version) FROM schema_version;"
    if shutil.which("sqlite3"):
        out = subprocess.run(
            ["sqlite3", str(path), query], capture_output=True, text=True, check=True
        ).stdout
        assert out.split() == ["target2|1|0", str(SCHEMA_VERSION)]
    with sqlite3.connect(path) as conn:
        assert conn.execute("SELECT env, version FROM heads").fetchall() == [("target2", 1)]
        assert conn.execute("PRAGMA journal_mode").fetchone() == ("wal",)


def test_sqlite_connections_use_wal_a_busy_timeout_and_foreign_keys(tmp_path, model) -> None:
    with HeadStore(tmp_path / "s", create=True) as s, s._engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() >= 10_000


def test_nothing_in_the_store_can_unpickle(store: HeadStore, model, monkeypatch) -> None:
    store.save_core(model)
    store.save_head("a", model)
    fresh = HeadStore(store.location if store.directory else _url(store), store.blobs.root)

    def refuse(*args, **kwargs):
        raise AssertionError("pickle/torch.load used")

    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(torch, "load", refuse)
    assert isinstance(fresh.load("a"), TEM)
    assert fresh.verify() == []
    source = "\n".join(p.read_text() for p in (ROOT / "tem_continual" / "store").rglob("*.py"))
    assert "torch.load" not in source and "import pickle" not in source


def _url(store: HeadStore) -> str:
    return store._engine.url.render_as_string(hide_password=False)


# Locations and schema versions ------------------------------------------------------------


def test_a_database_url_needs_a_blob_dir() -> None:
    with pytest.raises(StoreError, match="needs blob_dir"):
        HeadStore("postgresql://u@127.0.0.1:1/x")


@pytest.mark.parametrize("location", ["nosuch://x/y", "postgresql://u@h:notaport/x", "\x00"])
def test_an_unusable_location_is_a_store_error(location: str, tmp_path: Path) -> None:
    with pytest.raises(StoreError):
        HeadStore(location, tmp_path)


def test_create_false_refuses_a_missing_store_and_creates_nothing(tmp_path: Path) -> None:
    with pytest.raises(NotFoundError, match="no store at"):
        HeadStore(tmp_path / "none", create=False)
    assert not (tmp_path / "none").exists()


def test_a_file_that_is_not_a_database_is_a_store_error(tmp_path: Path) -> None:
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "store.db").write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(StoreError, match="database error"):
        HeadStore(tmp_path / "s")


def test_a_database_with_other_tables_is_refused(tmp_path: Path) -> None:
    (tmp_path / "s").mkdir()
    with sqlite3.connect(tmp_path / "s" / "store.db") as conn:
        conn.execute("CREATE TABLE other (x)")
    with pytest.raises(StoreError, match="no tem-continual store"):
        HeadStore(tmp_path / "s")


def _downgrade(loc: StoreLocation, revision: str) -> None:
    from alembic import command

    engine = db.make_engine(_engine_url(loc))
    with db.write(engine) as conn:
        command.downgrade(db._config(conn), revision)
    engine.dispose()


def _engine_url(loc: StoreLocation):
    if loc.backend == "sqlite":
        return db.sqlite_url(Path(loc.location) / "store.db")
    return db.parse_url(loc.location)


def test_an_old_store_says_how_to_upgrade_and_upgrades_keeping_its_heads(loc, model) -> None:
    with loc.open() as s:
        s.save_core(model)
        s.save_head("a", model)
    _downgrade(loc, "0001")
    with pytest.raises(SchemaVersionError, match=r"schema version 1.*needs 3.*store upgrade"):
        loc.open()
    with loc.open(upgrade=True) as s:
        assert s.upgraded_from == 1
        assert same_tensors(s.load("a"), model)
        assert s.verify() == []
    with loc.open() as s:
        assert s.upgraded_from is None


def test_a_newer_store_is_refused(loc: StoreLocation, model) -> None:
    loc.open().close()
    engine = db.make_engine(_engine_url(loc))
    with engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = '0099'"))
    engine.dispose()
    with pytest.raises(SchemaVersionError, match="newer than this tem-continual"):
        loc.open()
    with pytest.raises(SchemaVersionError):
        loc.open(upgrade=True)


def test_the_migrated_database_matches_the_declared_tables(loc: StoreLocation) -> None:
    from alembic.autogenerate import compare_metadata
    from alembic.runtime.migration import MigrationContext

    loc.open().close()
    engine = create_engine(_engine_url(loc))
    with engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), metadata)
    engine.dispose()
    assert diff == []


def test_schema_version_table_records_each_migration(store: HeadStore) -> None:
    with store._engine.connect() as conn:
        rows = conn.execute(text("SELECT version, revision FROM schema_version")).all()
    assert [tuple(r) for r in rows] == [(1, "0001"), (2, "0002"), (3, "0003")]
    assert store.schema_version == SCHEMA_VERSION == 3


# Properties ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def shared_store(tmp_path_factory):
    root = tmp_path_factory.mktemp("names")
    s = HeadStore(root / "store", create=True)
    core_id = s.save_core(tiny_model(0))
    yield s, core_id, root
    s.close()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    name=st.one_of(
        st.text(max_size=70), st.from_regex(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}", fullmatch=True)
    )
)
def test_any_name_either_works_or_raises_a_named_error(shared_store, name: str) -> None:
    s, core_id, root = shared_store
    before = {p for p in root.rglob("*") if p.is_file()}
    try:
        version = s.save_head(name, tiny_head(0), core_id)
    except InvalidNameError as exc:
        assert repr(name) in str(exc)
        for call in (s.load, s.show, s.rm, s.versions):
            with pytest.raises(InvalidNameError):
                call(name)
        return
    assert version >= 1
    assert same_tensors(s.load(name).head, tiny_head(0))
    for p in {p for p in root.rglob("*") if p.is_file()} - before:
        assert p.resolve().is_relative_to((root / "store").resolve())


@settings(max_examples=60, deadline=None)
@given(
    metrics=st.recursive(
        st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
        lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner),
        max_leaves=6,
    )
)
def test_any_metrics_either_round_trip_or_raise_a_store_error(shared_store, metrics) -> None:
    s, core_id, _ = shared_store
    try:
        v = s.save_head("metrics", tiny_head(0), core_id, metrics={"m": metrics})
    except TemContinualError as exc:
        assert isinstance(exc, StoreError) and "JSON" in str(exc)
        return
    assert s.show("metrics", v).metrics == {"m": metrics}


@settings(max_examples=100, deadline=None)
@given(location=st.text(max_size=300))
def test_any_location_either_opens_or_raises_a_store_error(location: str) -> None:
    try:
        HeadStore(location, create=False).close()
    except StoreError as exc:
        assert str(exc)


def test_the_class_level_store_follows_a_replaced_database(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("TEM_CONTINUAL_STORE", str(tmp_path / "s"))
    monkeypatch.setattr(HeadStore, "_defaults", {})
    with HeadStore(create=True) as s:
        s.save_core(tiny_model(0))
        s.save_head("a", tiny_model(0))
    assert same_tensors(HeadStore.load("a"), tiny_model(0))
    shutil.rmtree(tmp_path / "s")
    with HeadStore(create=True) as s:
        s.save_core(tiny_model(1))
        s.save_head("a", tiny_model(1))
    assert same_tensors(HeadStore.load("a"), tiny_model(1))


def test_concurrent_metric_merges_and_deletes_lose_nothing(loc: StoreLocation) -> None:
    """Writers with stores of their own merge metrics into one version while another deletes
    and restores it: every key arrives, and the row stays sound (under PostgreSQL's default
    isolation a merge that read the row unlocked would drop the other's keys)."""
    from concurrent.futures import ThreadPoolExecutor

    with loc.open() as s:
        s.save_core(tiny_model(0))
        s.save_head("a", tiny_model(0))

    from tem_continual.errors import NotFoundError

    def merge(worker: int) -> set[str]:
        """Keys merged; a merge that finds the version deleted is refused, and retried (for up
        to a minute each: on a loaded machine the deleter can hold it deleted for a while)."""
        import time

        done = set()
        with loc.open() as mine:
            for i in range(25):
                deadline = time.monotonic() + 60
                while time.monotonic() < deadline:
                    try:
                        mine.record_metrics("a", 1, {f"w{worker}-{i}": i})
                    except NotFoundError:
                        time.sleep(0.001)
                        continue
                    done.add(f"w{worker}-{i}")
                    break
        return done

    def flip(_: int) -> set[str]:
        with loc.open() as mine:
            for _ in range(10):
                mine.rm("a", 1)
                mine.restore("a", 1)
        return set()

    with ThreadPoolExecutor(3) as pool:
        merged = set().union(*pool.map(lambda f: f[0](f[1]), [(merge, 0), (merge, 1), (flip, 0)]))
    assert merged == {f"w{w}-{i}" for w in (0, 1) for i in range(25)}
    with loc.open() as s:
        assert merged <= set(s.show("a", 1).metrics)
        assert s.verify() == [] and s.versions("a") == [1]
