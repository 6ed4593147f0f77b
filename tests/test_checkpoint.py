"""Model checkpoints: one format for TEM and Oh, bit-identical via a file, bytes and the store."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from safetensors.torch import save as st_save
from store_support import same_tensors
from store_writer import tiny_model

from tem_continual.errors import TemContinualError
from tem_continual.models import TEM, OhModel, checkpoint
from tem_continual.protocol import BaselineConfig, CurriculumStage
from tem_continual.single_env import load_trained
from tem_continual.store import HeadStore, blobs

TINY_OH = BaselineConfig(
    channels=[8, 8], kernels=[4, 4], hidden=32, factors=32,
    curriculum=[CurriculumStage(steps=1, epochs=1, lr=1e-3, batch_size=8)],
)  # fmt: skip
ACTIONS = [[0, 1, 2, 2], [2, 2, 1, 0], [1, 1, 1, 1]]


def tiny_oh(seed: int = 0) -> OhModel:
    """A small Oh model with every weight random."""
    gen = torch.Generator().manual_seed(seed)
    model = OhModel.build(TINY_OH, 3, 16)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.3)
    return model


def frames(n: int = 3) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (n, 16, 16, 3), dtype=np.uint8)


def same_model(a: TEM | OhModel, b: TEM | OhModel) -> bool:
    return (
        type(a) is type(b)
        and a.arch == b.arch
        and same_tensors(a, b)
        and np.array_equal(a.predict(frames(), ACTIONS), b.predict(frames(), ACTIONS))
    )


MAKERS = [pytest.param(lambda: tiny_model(1), id="tem"), pytest.param(tiny_oh, id="oh")]


@pytest.mark.parametrize("make", MAKERS)
def test_a_saved_model_loads_back_bit_identically_in_eval_mode(tmp_path: Path, make) -> None:
    model = make()
    path = tmp_path / "m.safetensors"
    checkpoint.save(model, path)
    loaded = checkpoint.load(path)
    assert same_model(loaded, model)
    assert not loaded.training
    assert not list(tmp_path.glob("*.tmp"))


@pytest.mark.parametrize("make", MAKERS)
def test_encoding_is_deterministic_and_decodes_to_the_same_model(make) -> None:
    model = make()
    data = checkpoint.encode(model)
    assert checkpoint.encode(make()) == data
    assert same_model(checkpoint.decode(data), model)


@pytest.mark.parametrize("make", MAKERS)
def test_a_checkpoint_through_the_store_blob_layer_is_bit_identical(tmp_path, make) -> None:
    model = make()
    data = checkpoint.encode(model)
    sha, size = blobs.BlobDir(tmp_path).put(data)
    back = blobs.BlobDir(tmp_path).read(sha, size, "test model")
    assert same_model(checkpoint.decode(back), model)
    tensors = blobs.decode(back)
    assert tensors.keys() == model.state_dict().keys()
    assert all(torch.equal(tensors[k], v) for k, v in model.state_dict().items())


def test_tem_through_the_store_and_through_a_checkpoint_is_the_same_model(tmp_path) -> None:
    model = tiny_model(2)
    with HeadStore(tmp_path / "store", create=True) as store:
        store.save_core(model)
        from_store = store.load("target", store.save_head("target", model))
    checkpoint.save(from_store, tmp_path / "m.safetensors")
    assert same_model(checkpoint.load(tmp_path / "m.safetensors"), model)
    assert same_model(from_store, model)


def test_the_store_writes_its_blobs_with_the_checkpoint_encoding() -> None:
    tensors = tiny_model(3).core.state_dict()
    info = {"format": "tem-continual/core", "core_id": "x"}
    assert blobs.encode(tensors, info) == checkpoint.encode_tensors(tensors, info)
    assert blobs.META_KEY == checkpoint.META_KEY


def test_a_store_blob_is_refused_as_a_model_checkpoint() -> None:
    data = blobs.encode(tiny_model(1).core.state_dict(), {"format": "tem-continual/core"})
    with pytest.raises(TemContinualError, match=r"core\.st: holds 'tem-continual/core'"):
        checkpoint.decode(data, "core.st")


def test_a_baseline_checkpoint_of_an_earlier_run_still_loads(tmp_path: Path) -> None:
    model = tiny_oh(4)
    path = tmp_path / "oh.safetensors"
    meta = {"architecture": json.dumps(model.arch.to_dict())}
    path.write_bytes(st_save(dict(model.state_dict()), metadata=meta))
    assert same_model(checkpoint.load(path, OhModel), model)


def test_a_missing_file_is_an_error_naming_it(tmp_path: Path) -> None:
    with pytest.raises(TemContinualError, match=r"nope\.safetensors: cannot read"):
        checkpoint.load(tmp_path / "nope.safetensors")


def test_a_plain_safetensors_file_is_refused_naming_it(tmp_path: Path) -> None:
    path = tmp_path / "plain.safetensors"
    path.write_bytes(st_save({"w": torch.zeros(2)}))
    with pytest.raises(TemContinualError, match=r"plain\.safetensors: no architecture"):
        checkpoint.load(path)


def test_tensors_that_do_not_fit_the_architecture_are_refused(tmp_path: Path) -> None:
    model = tiny_oh()
    info = {"format": checkpoint.FORMAT, "architecture": model.arch.to_dict()}
    path = tmp_path / "bad.safetensors"
    path.write_bytes(checkpoint.encode_tensors({"w": torch.zeros(2)}, info))
    with pytest.raises(TemContinualError, match=r"bad\.safetensors: the tensors do not fit"):
        checkpoint.load(path)


def test_an_unknown_kind_is_refused(tmp_path: Path) -> None:
    info = {"format": checkpoint.FORMAT, "architecture": {"kind": "vae"}}
    with pytest.raises(TemContinualError, match=r"x: architecture kind 'vae'"):
        checkpoint.decode(checkpoint.encode_tensors({}, info), "x")


def test_an_architecture_that_builds_no_model_is_refused_naming_the_file() -> None:
    arch = tiny_model(1).arch.to_dict()
    for change in ({"frame_size": 2}, {"n_actions": -1}):
        info = {"format": checkpoint.FORMAT, "architecture": {**arch, **change}}
        with pytest.raises(TemContinualError, match=r"^x: architecture does not build a model"):
            checkpoint.decode(checkpoint.encode_tensors({}, info), "x")


def test_load_refuses_another_kind_of_model_than_expected(tmp_path: Path) -> None:
    checkpoint.save(tiny_model(1), tmp_path / "t.safetensors")
    with pytest.raises(TemContinualError, match=r"t\.safetensors: holds a tem model, expected Oh"):
        checkpoint.load(tmp_path / "t.safetensors", OhModel)


def test_an_old_train_folder_is_refused_with_how_to_redo_it(tmp_path: Path) -> None:
    model = tiny_oh()
    (tmp_path / "oh.safetensors").write_bytes(st_save(dict(model.state_dict())))
    (tmp_path / "oh.json").write_text(json.dumps(model.arch.to_dict()))
    with pytest.raises(TemContinualError, match=r"oh\.safetensors: .*without --reuse"):
        load_trained(tmp_path, "oh")


_VALID = checkpoint.encode(tiny_oh())


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.one_of(
        st.binary(max_size=300),
        st.tuples(st.integers(0, len(_VALID) - 1), st.integers(0, 255)).map(
            lambda p: _VALID[: p[0]] + bytes([p[1]]) + _VALID[p[0] + 1 :]
        ),
        st.integers(0, len(_VALID)).map(lambda n: _VALID[:n]),
    )
)
def test_any_bytes_decode_to_a_model_or_raise_the_projects_error(data: bytes) -> None:
    try:
        model = checkpoint.decode(data, "fuzz")
    except TemContinualError as exc:
        assert str(exc).startswith("fuzz")
    else:
        assert isinstance(model, TEM | OhModel)


def test_a_checkpoint_of_another_precision_is_refused_not_cast(tmp_path: Path) -> None:
    model = tiny_oh()
    half = {k: v.half() for k, v in model.state_dict().items()}
    meta = {"format": checkpoint.FORMAT, "architecture": model.arch.to_dict()}
    data = checkpoint.encode_tensors(half, meta)
    with pytest.raises(
        TemContinualError, match=r"is torch\.float16, the model's is torch\.float32"
    ):
        checkpoint.decode(data, "half.safetensors")
