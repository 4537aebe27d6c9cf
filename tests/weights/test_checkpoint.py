"""The imported checkpoint: sharded restore, dtype casts, layer layouts, the trainer hook, failures."""

import os
import shutil

import jax
import ml_dtypes
import numpy as np
import pytest
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from evla_jax.models.lora import trainable_filter
from evla_jax.weights.checkpoint import (ImportedCheckpointError, load_config, load_imported, make_init_params,
                                         param_leaves, read_params)
from evla_jax.weights.checkpoint import abstract_params
from evla_jax.weights.import_openvla import import_openvla
from tests.weights.conftest import TORCH_MARK, lora_init_state

pytestmark = TORCH_MARK


@pytest.fixture(scope="module")
def stored(imported):
    """(ckpt, cfg, {path: np.ndarray} as stored, {path: (shape, dtype)} wanted by the model)."""
    _, ckpt = imported
    cfg = load_config(ckpt)
    want = abstract_params(cfg)
    arrays = {p: np.asarray(a) for p, a in read_params(ckpt, want).items()}
    return ckpt, cfg, arrays, want


def test_restore_onto_shardings_and_dtypes(stored):
    ckpt, cfg, arrays, want = stored
    mesh = Mesh(np.asarray(jax.devices()[:1]).reshape(1, 1), ("data", "fsdp"))
    sh = NamedSharding(mesh, P())
    bf16 = {p: (s, np.dtype(ml_dtypes.bfloat16) if p[0] != "action_head" else d) for p, (s, d) in want.items()}
    got = read_params(ckpt, bf16, shardings=lambda path, shape: sh)
    for p, a in got.items():
        assert a.sharding == sh
        assert a.dtype == bf16[p][1]
        np.testing.assert_array_equal(np.asarray(a), arrays[p].astype(bf16[p][1]))


def test_stacked_checkpoint_into_per_layer_model(stored):
    ckpt, cfg, arrays, want = stored
    per_layer = {}
    for p, (s, d) in want.items():
        if p[:2] == ("language_model", "layers"):
            for i in range(s[0]):
                per_layer[p[:2] + (i,) + p[2:]] = (s[1:], d)
        else:
            per_layer[p] = (s, d)
    got = read_params(ckpt, per_layer)
    k = ("language_model", "layers", "self_attn", "q_proj", "kernel")
    for i in range(cfg.llm_depth):
        np.testing.assert_array_equal(np.asarray(got[k[:2] + (i,) + k[2:]]), arrays[k][i])


def test_config_mismatches_fail_with_the_reason(stored):
    ckpt, cfg, arrays, want = stored
    no_proprio = {p: v for p, v in want.items() if p[0] != "proprio_projector"}
    with pytest.raises(ImportedCheckpointError, match="proprio_projector"):
        read_params(ckpt, no_proprio)
    assert set(read_params(ckpt, no_proprio, strict=False)) == set(no_proprio)
    k = ("action_head", "fc2", "kernel")
    wrong = {**want, k: ((want[k][0][0], 6), want[k][1])}
    with pytest.raises(ImportedCheckpointError, match="action_head.fc2.kernel"):
        read_params(ckpt, wrong)
    extra = {**want, ("projector", "fc4", "kernel"): ((2, 2), np.dtype(np.float32))}
    with pytest.raises(ImportedCheckpointError, match="lacks"):
        read_params(ckpt, extra)
    with pytest.raises(ImportedCheckpointError, match="import_openvla"):
        load_imported(os.path.dirname(ckpt), cfg)


def test_load_imported_returns_a_mergeable_state(stored, forward):
    ckpt, cfg, arrays, _ = stored
    _, graphdef, _ = forward
    base = load_imported(ckpt)  # stored model_config.json: no LoRA
    assert all(not isinstance(v, nnx.LoRAParam) for _, v in nnx.to_flat_state(base))
    state = lora_init_state(cfg.replace(lora_rank=4))
    merged = nnx.merge_state(state, base)
    model = nnx.merge(graphdef, merged)
    np.testing.assert_array_equal(np.asarray(model.projector.fc1.kernel.get_value()), arrays[("projector", "fc1", "kernel")])


def test_trainer_hook_concrete_and_traced(stored, forward):
    ckpt, cfg, arrays, _ = stored
    _, graphdef, _ = forward
    lcfg = cfg.replace(lora_rank=4, lora_alpha=2.0)
    state = lora_init_state(lcfg, seed=5, b_scale=0.1)
    _, tr, fr = nnx.split(nnx.merge(graphdef, state), trainable_filter(lcfg), ...)
    init = make_init_params(ckpt)
    tr1, fr1 = init(tr, fr)
    lora_before = {p: np.asarray(v.get_value()) for p, v in nnx.to_flat_state(tr) if p[-1].startswith("lora_")}
    lora_after = {p: np.asarray(v.get_value()) for p, v in nnx.to_flat_state(tr1) if p[-1].startswith("lora_")}
    assert lora_before.keys() == lora_after.keys() and lora_before
    for p in lora_before:
        np.testing.assert_array_equal(lora_after[p], lora_before[p])  # adapters keep their init
    filled = {**param_leaves(tr1), **param_leaves(fr1)}
    for p, a in arrays.items():
        np.testing.assert_array_equal(np.asarray(filled[p].get_value()), a)
    # under jit (as trainer.build calls it today) small models are filled through constants
    tr2, fr2 = jax.jit(init)(tr, fr)
    for p, v in param_leaves(fr2).items():
        np.testing.assert_array_equal(np.asarray(v.get_value()), np.asarray(param_leaves(fr1)[p].get_value()))
    with pytest.raises(ImportedCheckpointError, match="inside jit"):
        jax.jit(make_init_params(ckpt, max_constant_bytes=1000))(tr, fr)


def test_plain_openvla_leaves_the_oft_heads_at_init(reference, tmp_path, stored, forward):
    _, _, hf_dir = reference
    ckpt, cfg, _, _ = stored
    _, graphdef, _ = forward
    plain = tmp_path / "plain"
    shutil.copytree(hf_dir, plain, ignore=shutil.ignore_patterns("*.pt"))
    man = import_openvla(str(plain), str(tmp_path / "ck"), log=lambda s: None)
    assert man["left_at_init"] == ["action_head", "proprio_projector"]
    lcfg = cfg.replace(lora_rank=4, lora_alpha=2.0)
    state = lora_init_state(lcfg, seed=2)
    head_before = np.asarray(state["action_head"]["fc1"]["kernel"].get_value())
    _, tr, fr = nnx.split(nnx.merge(graphdef, state), trainable_filter(lcfg), ...)
    tr, fr = make_init_params(str(tmp_path / "ck"))(tr, fr)
    np.testing.assert_array_equal(np.asarray(tr["action_head"]["fc1"]["kernel"].get_value()), head_before)
    with pytest.raises(ImportedCheckpointError, match="exists"):
        import_openvla(str(plain), str(tmp_path / "ck"), log=lambda s: None)
    assert sorted(os.listdir(tmp_path)) == ["ck", "plain"]  # no temporary folders left behind
