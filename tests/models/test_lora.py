"""LoRA: zero B at init equals the base model, merge_lora equals the unmerged model, the trainable
filter selects exactly LoRA + the new heads, and gradients flow where the paper trains."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from evla_jax.models import lora


@pytest.fixture(scope="module")
def obs(cfg):
    return cfg.fake_obs(batch=2, rng=5)


def strip_lora(state):
    flat = [(p, v) for p, v in nnx.to_flat_state(state) if p[-1] not in ("lora_a", "lora_b")]
    return nnx.from_flat_state(flat)


def with_random_b(state, scale=0.2, seed=0):
    g = np.random.default_rng(seed)
    flat = []
    for p, v in nnx.to_flat_state(state):
        if p[-1] == "lora_b":
            v = v.replace(jnp.asarray(g.normal(size=v.shape) * scale, v.dtype))
        flat.append((p, v))
    return nnx.from_flat_state(flat)


def test_lora_covers_every_linear_but_the_lm_head(cfg, lora_model):
    _, state, _ = lora_model
    paths = {p[:-1] for p, _ in nnx.to_flat_state(state) if p[-1] == "lora_a"}
    kernels = {p[:-1] for p, _ in nnx.to_flat_state(state) if p[-1] == "kernel"}
    fully_trained = {k for k in kernels if any(n in k for n in lora.FULLY_TRAINED)}
    patch = {k for k in kernels if "patch_embed" in k}  # a Conv2d in timm: peft's all-linear skips it
    assert paths == kernels - fully_trained - patch
    n_vit = 4 * (cfg.dino.depth + cfg.siglip.depth)  # qkv, proj, fc1, fc2 per block
    assert len(paths) == n_vit + 3 + 7  # + projector fc1..3 + 7 stacked Llama linears
    assert ("language_model", "lm_head") not in paths
    for p, v in nnx.to_flat_state(state):
        if p[-1] in ("lora_a", "lora_b"):
            assert v.dtype == jnp.float32
        if p[-1] == "lora_b":
            assert not np.asarray(v[...]).any()  # zero at init


def test_lora_at_init_equals_base_model(lora_model, base_model, obs):
    _, state, f = lora_model
    _, _, f0 = base_model
    a, b = f(state, obs), f0(strip_lora(state), obs)
    np.testing.assert_allclose(np.asarray(a.logits), np.asarray(b.logits), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(a.cont_actions), np.asarray(b.cont_actions), rtol=1e-6, atol=1e-6)


def test_merge_lora_equals_unmerged(cfg, lora_model, base_model, obs):
    _, state, f = lora_model
    _, _, f0 = base_model
    st = with_random_b(state)
    a = f(st, obs)
    merged = lora.merge_lora(st, cfg.lora_scale)
    assert not any(p[-1].startswith("lora") for p, _ in nnx.to_flat_state(merged))
    b = f0(merged, obs)
    np.testing.assert_allclose(np.asarray(a.logits), np.asarray(b.logits), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(a.cont_actions), np.asarray(b.cont_actions), rtol=1e-4, atol=1e-5)
    # and the adapters did matter
    assert np.abs(np.asarray(a.logits) - np.asarray(f(state, obs).logits)).max() > 1e-3


def test_trainable_filter(cfg, lora_model, base_model):
    graphdef, state, _ = lora_model
    model = nnx.merge(graphdef, state)
    chosen = {p for p, _ in nnx.to_flat_state(nnx.state(model, lora.trainable_filter(cfg)))}
    every = {p for p, _ in nnx.to_flat_state(nnx.state(model, nnx.Param))}
    expect = {p for p in every if p[-1].startswith("lora_") or p[0] == "action_head"}
    assert chosen == expect and len(chosen) < len(every)
    g0, s0, _ = base_model
    m0 = nnx.merge(g0, s0)
    cfg0 = cfg.replace(lora_rank=0)
    assert len(jax.tree.leaves(nnx.state(m0, lora.trainable_filter(cfg0)))) == len(jax.tree.leaves(nnx.state(m0)))


def test_the_training_only_heads_are_trained_in_full_under_lora(cfg):
    """The auxiliary heads are new modules (not in the pretrained VLM): with LoRA on, every one of
    their parameters is trainable and none of them carries an adapter."""
    c = cfg.replace(waypoint_head=True, object_head=3)
    model = c.create(jax.random.key(1))
    chosen = {p for p, _ in nnx.to_flat_state(nnx.state(model, lora.trainable_filter(c)))}
    every = {p for p, _ in nnx.to_flat_state(nnx.state(model, nnx.Param))}
    for head in ("waypoint_head", "object_head"):
        params = {p for p in every if p[0] == head}
        assert params, head
        assert params <= chosen, (head, sorted(params - chosen))
        assert not any(p[-1].startswith("lora_") for p in params), head


def test_gradients_reach_lora_b_and_heads_only_where_used(cfg, obs):
    """With B = 0, dL/dA is exactly 0 and dL/dB is not; blocks after the feature block get none.
    Runs the remat + scan path that the 7B training uses."""
    cfg_r = cfg.replace(remat=True)
    model = cfg_r.create(jax.random.key(1))
    graphdef, train, rest = nnx.split(model, lora.trainable_filter(cfg_r), ...)

    def loss(train):
        out = nnx.merge(graphdef, train, rest)(obs)
        return jnp.mean(out.cont_actions ** 2) + jnp.mean(jax.nn.logsumexp(out.logits, -1))

    grads = dict(nnx.to_flat_state(jax.jit(jax.grad(loss))(train)))
    norm = {p: float(jnp.abs(v[...]).max()) for p, v in grads.items()}
    for p, n in norm.items():
        if p[-1] == "lora_a":
            assert n == 0.0, p
    for tower, c in (("featurizer", cfg.dino), ("fused_featurizer", cfg.siglip)):
        for i in range(c.depth):
            n = norm[("vision_backbone", tower, "blocks", i, "mlp", "fc1", "lora_b")]
            assert (n > 0) == (i <= c.feature_block_index), (tower, i, n)
    stacked = grads[("language_model", "layers", "mlp", "down_proj", "lora_b")][...]
    assert (jnp.abs(stacked).reshape(cfg.llm_depth, -1).max(-1) > 0).all()  # every decoder layer
    assert norm[("projector", "fc1", "lora_b")] > 0 and norm[("action_head", "fc1", "kernel")] > 0
