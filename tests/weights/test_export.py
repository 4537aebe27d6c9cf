"""export_hf: a LoRA-trained model (random non-zero adapters) -> OpenVLA HF folder -> PyTorch.

The exported (merged) weights, loaded strictly into the PyTorch reference, must reproduce the JAX
model run WITH its unmerged adapters; re-importing the export must give back the merged weights;
bf16 export must round the float32 merge once; the never-run tensors carried from the import must
come back bit for bit.
"""

import json
import os

import jax
import ml_dtypes
import numpy as np
import pytest
from flax import nnx

from evla_jax.models.lora import merge_lora, trainable_filter
from evla_jax.weights import hf_config
from evla_jax.weights.checkpoint import STATS, UNUSED, load_imported, make_init_params, param_leaves
from evla_jax.weights.export_hf import export_hf
from evla_jax.weights.export_hf import main as export_main
from evla_jax.weights.import_openvla import import_openvla
from evla_jax.weights.safetensors_io import SafetensorsReader, open_checkpoint
from tests.weights.conftest import STATS as STATS_DICT
from tests.weights.conftest import TORCH_MARK, lora_init_state, torch_inputs

pytestmark = TORCH_MARK
RTOL, ATOL = 1e-4, 3e-5


@pytest.fixture(scope="module")
def trained(reference, imported, forward):
    """The imported model with random LoRA adapters (b ~ 0.3 N(0,1): a large, visible change)."""
    cfg, _, _ = reference
    _, ckpt = imported
    _, graphdef, f = forward
    state = lora_init_state(cfg, seed=3, b_scale=0.3)
    _, tr, fr = nnx.split(nnx.merge(graphdef, state), trainable_filter(cfg), ...)
    tr, fr = make_init_params(ckpt)(tr, fr)
    return cfg, nnx.merge_state(tr, fr), f


@pytest.fixture(scope="module")
def exported(trained, imported, tmp_path_factory):
    cfg, state, _ = trained
    _, ckpt = imported
    out = str(tmp_path_factory.mktemp("export") / "hf")
    summary = export_hf(out, state, cfg, dataset_statistics=STATS_DICT, dtype="float32",
                        unused_tensors=os.path.join(ckpt, UNUSED), max_shard_bytes=1 << 20, log=lambda s: None)
    return out, summary


def test_merged_export_reproduces_the_lora_model_in_pytorch(trained, exported):
    from tests.weights.torch_reference import load_hf_dir

    cfg, state, f = trained
    out, summary = exported
    assert summary["lora_merged"] > 0
    ref = load_hf_dir(out)  # strict: every tensor the PyTorch modules need, nothing else
    obs = cfg.fake_obs(batch=3, rng=11)  # batch 3 as in test_parity: one compiled forward
    ours = jax.device_get(f(state, obs))
    theirs = ref(**torch_inputs(obs))
    for name, a, b in (("features", ours.hidden["vision_features"], theirs["vision_features"]),
                       ("projected", ours.hidden["projected"], theirs["projected"]),
                       ("final", ours.hidden["llm_final"], theirs["llm_final"]),
                       ("logits", ours.logits, theirs["logits"]),
                       ("actions", ours.cont_actions, theirs["cont_actions"])):
        np.testing.assert_allclose(np.asarray(a), b.float().numpy(), rtol=RTOL, atol=ATOL, err_msg=name)
    # the adapters matter: the base (LoRA-free) weights give different logits
    base = jax.device_get(f(_zero_lora(state), obs))
    assert np.abs(np.asarray(base.logits) - theirs["logits"].numpy()).max() > 100 * ATOL


def _zero_lora(state):
    flat = dict(nnx.to_flat_state(state))
    return nnx.from_flat_state({p: (v.replace(v.get_value() * 0) if p[-1] == "lora_b" else v) for p, v in flat.items()})


def test_reimport_gives_the_merged_weights(trained, exported, tmp_path):
    cfg, state, _ = trained
    out, _ = exported
    import_openvla(out, str(tmp_path / "re"), log=lambda s: None)
    back = param_leaves(load_imported(str(tmp_path / "re"), cfg.replace(lora_rank=0)))
    merged = param_leaves(merge_lora(state, cfg.lora_scale))
    assert set(back) == set(merged)
    for p in merged:
        np.testing.assert_allclose(np.asarray(back[p].get_value()), np.asarray(merged[p].get_value()),
                                   rtol=1e-6, atol=1e-6, err_msg=".".join(map(str, p)))
    got = hf_config.model_config_from_hf(os.path.join(out, "config.json"))[0]
    assert got == cfg.replace(lora_rank=0)


def test_bf16_export_rounds_the_float32_merge_once(trained, exported, tmp_path):
    cfg, state, _ = trained
    out32, _ = exported
    out16 = str(tmp_path / "bf16")
    export_hf(out16, state, cfg, dtype="bfloat16", log=lambda s: None)
    r32, r16 = open_checkpoint(out32), open_checkpoint(out16)
    k = "language_model.model.layers.1.mlp.down_proj.weight"
    assert r16.dtype(k) == np.dtype(ml_dtypes.bfloat16)
    np.testing.assert_array_equal(np.asarray(r16.get(k)), np.asarray(r32.get(k)).astype(ml_dtypes.bfloat16))
    # the safetensors library reads our files: same bits
    from safetensors.torch import load_file

    import torch

    lib = load_file(os.path.join(out16, "model.safetensors"))
    assert lib[k].dtype == torch.bfloat16
    np.testing.assert_array_equal(lib[k].view(torch.int16).numpy(), np.asarray(r16.get(k)).view(np.int16))
    # without the import's side file, the never-run tensors are identity / zeros
    assert np.all(np.asarray(r16.get("vision_backbone.featurizer.norm.weight"), np.float32) == 1.0)


def test_export_checkpoint_carries_unused_tensors_and_side_files(reference, imported, tmp_path):
    _, _, hf_dir = reference
    _, ckpt = imported
    out = str(tmp_path / "hf")
    assert export_main([f"--ckpt={ckpt}", f"--out={out}", "--dtype=float32"]) == 0  # the CLI
    src, dst = open_checkpoint(hf_dir), open_checkpoint(out)
    unused = SafetensorsReader([os.path.join(ckpt, UNUSED)]).keys()
    assert unused
    for k in unused:
        np.testing.assert_array_equal(np.asarray(dst.get(k)), np.asarray(src.get(k)))
    # and every original tensor round-trips exactly (float32 source, float32 export)
    for k in src.keys():
        np.testing.assert_array_equal(np.asarray(dst.get(k)), np.asarray(src.get(k)), err_msg=k)
    with open(os.path.join(out, "dataset_statistics.json")) as fh:
        assert json.load(fh) == json.load(open(os.path.join(ckpt, STATS)))
    assert os.path.isfile(os.path.join(out, "tokenizer.model"))
    assert sorted(f for f in os.listdir(out) if f.endswith(".pt")) == [
        "action_head--0_checkpoint.pt", "proprio_projector--0_checkpoint.pt"]


@pytest.mark.slow
def test_export_of_a_training_run(tmp_path):
    """train.py's checkpoint (LoRA rank 4, one step) -> export_run -> PyTorch matches our forward."""
    from evla_jax.training import trainer
    from evla_jax.weights.export_hf import export_run
    from tests.training.configs_for_tests import debug_config
    from tests.weights.torch_reference import load_hf_dir

    cfg = debug_config(str(tmp_path / "run"), steps=1)
    res = trainer.run(cfg, progress=False, log=lambda s: None)
    built, state = res["built"], res["state"]
    out = str(tmp_path / "hf")
    summary = export_run(str(tmp_path / "run"), out, dtype="float32", log=lambda s: None)
    assert summary["lora_merged"] > 0
    mcfg = built.model_config
    obs = mcfg.fake_obs(batch=2, rng=3)
    ours = jax.device_get(jax.jit(lambda t, f, o: nnx.merge(built.graphdef, t, f)(o))(state.trainable, state.frozen, obs))
    theirs = load_hf_dir(out)(**torch_inputs(obs))
    np.testing.assert_allclose(np.asarray(ours.logits), theirs["logits"].numpy(), rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(np.asarray(ours.cont_actions), theirs["cont_actions"].numpy(), rtol=RTOL, atol=ATOL)

