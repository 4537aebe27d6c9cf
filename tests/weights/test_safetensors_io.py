"""The safetensors reader/writer against the `safetensors` library: same bytes, lazy, atomic, strict."""

import json
import os

import ml_dtypes
import numpy as np
import pytest

from evla_jax.weights import safetensors_io as st
from tests.require import require_modules


def _items(g):
    arrays = {"a.weight": g.normal(size=(3, 5)).astype(np.float32),
              "b.bf16": g.normal(size=(4, 2, 3)).astype(ml_dtypes.bfloat16),
              "c.half": g.normal(size=(7,)).astype(np.float16),
              "d.ids": np.arange(6, dtype=np.int64).reshape(2, 3),
              "e.empty": np.zeros((0, 4), np.float32)}
    calls = []

    def producer(k):
        def f():
            calls.append(k)
            return arrays[k]
        return f

    return arrays, [st.Item(k, v.shape, v.dtype, producer(k)) for k, v in arrays.items()], calls


def test_written_files_read_back_by_the_library_and_by_us(tmp_path):
    arrays, items, calls = _items(np.random.default_rng(0))
    names = st.write_sharded(str(tmp_path), items, max_shard_bytes=64)
    assert len(names) > 1 and calls == list(arrays)  # each producer called once, in order
    with open(tmp_path / st.INDEX_NAME) as f:
        assert set(json.load(f)["weight_map"]) == set(arrays)
    reader = st.open_checkpoint(str(tmp_path))
    for k, v in arrays.items():
        got = reader.get(k)
        assert got.dtype == v.dtype and got.shape == v.shape
        np.testing.assert_array_equal(np.asarray(got), v)
        if v.size:
            assert isinstance(got, np.memmap)  # lazy: mapped, not read
    from safetensors.numpy import load_file

    lib = {}
    for n in names:
        try:
            lib.update(load_file(str(tmp_path / n)))
        except (TypeError, ValueError):  # older numpy backends refuse bf16; checked with torch below
            pass
    for k, v in lib.items():
        np.testing.assert_array_equal(v, arrays[k])
    (torch,) = require_modules("torch")
    from safetensors.torch import load_file as tload

    for n in names:
        for k, t in tload(str(tmp_path / n)).items():
            if t.dtype == torch.bfloat16:
                np.testing.assert_array_equal(t.view(torch.int16).numpy(), arrays[k].view(np.int16))
            else:
                np.testing.assert_array_equal(t.numpy(), arrays[k])


def test_library_files_read_by_us(tmp_path):
    (torch,) = require_modules("torch")
    from safetensors.torch import save_file

    x = torch.randn(5, 3).to(torch.bfloat16)
    save_file({"x": x, "y": torch.arange(4, dtype=torch.int32)}, str(tmp_path / "model.safetensors"))
    r = st.open_checkpoint(str(tmp_path))
    assert r.dtype("x") == np.dtype(ml_dtypes.bfloat16)
    np.testing.assert_array_equal(np.asarray(r.get("x")).view(np.int16), x.view(torch.int16).numpy())
    np.testing.assert_array_equal(r.get("y"), np.arange(4))


def test_truncated_and_inconsistent_checkpoints_fail_loudly(tmp_path):
    arrays, items, _ = _items(np.random.default_rng(1))
    st.write_file(str(tmp_path / "model.safetensors"), items)
    raw = (tmp_path / "model.safetensors").read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(raw[:-10])
    with pytest.raises(st.SafetensorsError, match="truncated"):
        st.SafetensorsReader([str(tmp_path / "cut.safetensors")])
    (tmp_path / "junk.safetensors").write_bytes(b"\xff" * 16)
    with pytest.raises(st.SafetensorsError):
        st.SafetensorsReader([str(tmp_path / "junk.safetensors")])
    d = tmp_path / "sharded"
    d.mkdir()
    (d / st.INDEX_NAME).write_text(json.dumps({"weight_map": {"a.weight": "model-00001-of-00002.safetensors"}}))
    with pytest.raises(FileNotFoundError, match="incomplete"):
        st.open_checkpoint(str(d))
    with pytest.raises(st.SafetensorsError, match="both"):
        st.SafetensorsReader([str(tmp_path / "model.safetensors")] * 2)


def test_failed_write_leaves_no_file(tmp_path):
    def boom():
        raise RuntimeError("producer failed")

    path = str(tmp_path / "model.safetensors")
    with pytest.raises(RuntimeError):
        st.write_file(path, [st.Item("x", (2,), np.float32, boom)])
    assert os.listdir(tmp_path) == []
    with pytest.raises(st.SafetensorsError, match="declared"):
        st.write_file(path, [st.Item("x", (2,), np.float32, lambda: np.zeros(3, np.float32))])
    assert os.listdir(tmp_path) == []
