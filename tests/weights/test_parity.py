"""Import parity on the CPU: a random tiny OpenVLA-OFT in PyTorch (timm ViTs + transformers' Llama,
OpenVLA's key layout) vs the imported JAX model, in float32, at every stage of the forward pass.

The JAX side runs the LoRA (rank 4) training graph filled through `make_init_params`, exactly as
the trainer will: LoRA b = 0 at init, so the adapters must not change anything.
Tolerances (float32, values of size ~1-5): max |ours - ref| <= ATOL + RTOL |ref|; measured errors
are ~5e-6, i.e. float32 rounding of different summation orders.
"""

import os

import jax
import numpy as np
import pytest
from flax import nnx

from evla_jax.models.lora import trainable_filter
from evla_jax.models.vla import policy_from_forward
from evla_jax.weights.checkpoint import make_init_params
from tests.weights.conftest import STATS, TOKENIZER_BYTES, TORCH_MARK, lora_init_state, torch_inputs

pytestmark = TORCH_MARK
RTOL = 1e-4
ATOL = {"vision": 3e-5, "projector": 3e-5, "llm": 3e-5, "logits": 3e-5, "actions": 3e-5}


@pytest.fixture(scope="module")
def outputs(reference, imported, forward):
    cfg, ref, _ = reference
    _, ckpt = imported
    fcfg, graphdef, f = forward
    assert fcfg == cfg
    state = lora_init_state(cfg, seed=1, b_scale=0.0)
    _, trainable, frozen = nnx.split(nnx.merge(graphdef, state), trainable_filter(cfg), ...)
    trainable, frozen = make_init_params(ckpt)(trainable, frozen)
    state = nnx.merge_state(trainable, frozen)
    obs = cfg.fake_obs(batch=3, rng=7)
    ours = jax.device_get(f(state, obs))
    theirs = ref(**torch_inputs(obs))
    return cfg, obs, ours, theirs


def close(ours, theirs, atol, what):
    ref = theirs.detach().float().numpy()
    np.testing.assert_allclose(np.asarray(ours, np.float32), ref, rtol=RTOL, atol=atol, err_msg=what)


def test_import_covers_every_tensor_and_parameter(reference, imported):
    manifest, ckpt = imported
    _, ref, hf_dir = reference
    n_torch = len(ref.state_dict())
    unused = manifest["tensors_unused"]
    assert manifest["tensors_mapped"] + len(unused) == n_torch
    assert manifest["parameters_filled"] == manifest["parameters_total"]
    assert manifest["left_at_init"] == []
    # the never-run tensors are exactly the final ViT norms and SigLIP's attention-pool head
    assert {k.split(".")[2] for k in unused} == {"norm", "attn_pool"}
    assert all(k.startswith("vision_backbone.fused_featurizer.") for k in unused if ".attn_pool." in k)
    with open(os.path.join(ckpt, "tokenizer.model"), "rb") as fh:
        assert fh.read() == TOKENIZER_BYTES
    import json

    with open(os.path.join(ckpt, "dataset_statistics.json")) as fh:
        assert json.load(fh) == STATS
    assert os.path.isfile(os.path.join(ckpt, "hf_extra", "config.json"))


def test_vision_features_per_tower_and_block(outputs):
    cfg, _, ours, theirs = outputs
    for i in range(cfg.num_images):
        for tower in ("dino", "siglip"):
            close(ours.hidden[f"{tower}_features_{i}"], theirs[f"{tower}_features_{i}"], ATOL["vision"], f"{tower} {i}")
            blocks_ours, blocks_ref = ours.hidden[f"{tower}_blocks_{i}"], theirs[f"{tower}_blocks_{i}"]
            assert len(blocks_ours) == (cfg.dino if tower == "dino" else cfg.siglip).depth - 1
            for b, (x, y) in enumerate(zip(blocks_ours, blocks_ref)):
                close(x, y, ATOL["vision"], f"{tower} image {i} block {b}")
    close(ours.hidden["vision_features"], theirs["vision_features"], ATOL["vision"], "fused features")


def test_projector_and_llm_inputs(outputs):
    _, _, ours, theirs = outputs
    close(ours.hidden["projected"], theirs["projected"], ATOL["projector"], "projector (+ proprio token)")
    close(ours.hidden["llm_inputs"], theirs["llm_inputs"], ATOL["projector"], "LLM input embeddings")


def test_every_decoder_layer(outputs):
    cfg, _, ours, theirs = outputs
    assert len(theirs["llm_layers"]) == cfg.llm_depth
    for i in range(cfg.llm_depth):
        close(ours.hidden["llm_layers"][i], theirs["llm_layers"][i], ATOL["llm"], f"decoder layer {i}")
    close(ours.hidden["llm_final"], theirs["llm_final"], ATOL["llm"], "final norm")
    np.testing.assert_array_equal(ours.hidden["readout_index"], theirs["readout_index"].numpy())


def test_logits_and_continuous_actions(outputs):
    _, _, ours, theirs = outputs
    close(ours.logits, theirs["logits"], ATOL["logits"], "LM-head logits at the shifted rows")
    close(ours.cont_actions, theirs["cont_actions"], ATOL["actions"], "L1 head actions")
    assert np.abs(theirs["cont_actions"].numpy()).max() > 0.1  # not a degenerate all-zero head


def test_discrete_action_ids_exact(outputs):
    cfg, _, ours, theirs = outputs
    ids = np.asarray(policy_from_forward(ours, cfg).disc_ids)
    np.testing.assert_array_equal(ids, theirs["disc_ids"].numpy())
    assert len(np.unique(ids)) >= 3  # not one bin everywhere (slots differ only by position here)
