"""The auxiliary object-position loss (issue 39): its term against a NumPy transcription, weight 0
leaving the loss and every gradient as they were, the head training the image path only, and
no policy output depending on the head (evaluation and export never read it)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest
from flax import nnx

from evla_jax.models.config import get_model_config
from evla_jax.training import aux_object
from evla_jax.training.loss import LossConfig, action_loss
from evla_jax.training.state import init_train_state, make_train_step

B = 2


def _cfg(head: int = 0):
    return get_model_config("debug", lora_rank=0, use_proprio=True, object_head=head)


def _batch(cfg, head: int):
    g = np.random.default_rng(0)
    obs = cfg.fake_obs(B, rng=1)
    obs = dataclasses.replace(obs, proprio=jnp.asarray(g.uniform(-1, 1, (B, cfg.proprio_dim)), jnp.float32))
    k, d = cfg.chunk_len, cfg.action_dim
    actions = g.uniform(-1, 1, (B, k, d)).astype(np.float32)
    from evla_jax.actions import bins

    targets = {"actions": jnp.asarray(actions), "action_ids": jnp.asarray(bins.encode(actions, cfg.vocab_size)),
               "pad_mask": jnp.ones((B, k), bool)}
    if head:
        targets["object_pos"] = jnp.asarray(g.uniform(-1, 1, (B, head)), jnp.float32)
    return obs, targets


def _grads(cfg, loss_cfg, obs, targets):
    """(loss, metrics, grads) of one step, through the trainer's own step (SGD at lr 1: the update
    is minus the gradient)."""
    model = cfg.create(jax.random.PRNGKey(0))
    tx = optax.sgd(1.0)
    graphdef, state = init_train_state(model, nnx.Param, tx, jax.random.PRNGKey(0))
    before = jax.tree.map(np.asarray, state.trainable)
    step = jax.jit(make_train_step(graphdef, tx, eos_id=cfg.eos_id, vocab_size=cfg.vocab_size, loss_config=loss_cfg))
    new, metrics = step(state, obs, targets)
    after = _flat(new.trainable)
    grads = {k: v - after[k] for k, v in _flat(before).items()}
    return {k: np.asarray(v) for k, v in metrics.items()}, grads, before


def _flat(tree) -> dict:
    """{path tuple (module names first): numpy array} of a parameter tree."""
    out = {}
    for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]:
        out[tuple(str(getattr(p, "key", getattr(p, "name", getattr(p, "idx", p)))) for p in path)] = np.asarray(x)
    return out


def test_object_term_against_numpy():
    g = np.random.default_rng(4)
    b, k, d, v = 3, 2, 7, 600
    logits = jnp.asarray(g.normal(size=(b, k * d + 1, v)), jnp.float32)
    cont = jnp.asarray(g.normal(size=(b, k, d)), jnp.float32)
    acts = jnp.asarray(g.uniform(-1, 1, (b, k, d)), jnp.float32)
    ids = jnp.asarray(g.integers(v - 256, v, (b, k, d)), jnp.int32)
    pad = jnp.ones((b, k), bool)
    pred, tgt = g.normal(size=(b, 6)).astype(np.float32), g.normal(size=(b, 6)).astype(np.float32)
    base, m0 = action_loss(logits, cont, ids, acts, pad, 2, v)
    loss, m = action_loss(logits, cont, ids, acts, pad, 2, v, config=LossConfig(object_weight=0.7),
                          object_pos=jnp.asarray(pred), object_target=jnp.asarray(tgt))
    want = np.mean(np.abs(pred.astype(np.float64) - tgt))
    np.testing.assert_allclose(float(m["object_l1"]), want, rtol=1e-6)
    np.testing.assert_allclose(float(loss) - float(base), 0.7 * want, rtol=1e-5)
    assert "object_l1" not in m0
    with pytest.raises(ValueError, match="record_object=True"):
        action_loss(logits, cont, ids, acts, pad, 2, v, config=LossConfig(object_weight=0.7), object_pos=jnp.asarray(pred))


def test_weight_zero_is_today_s_training_bit_for_bit():
    """Weight 0 resolves to nothing (no head, no term: the config is unchanged), and even a model
    that has the head, trained at weight 0, gets today's loss and the same gradient on every other
    parameter (its other parameters drawn as without it), the head's own gradient zero."""
    c = ml_collections.ConfigDict({"train": {"aux_object_weight": 0.0, "aux_object_dims": 3},
                                   "model": {"overrides": {}}, "loss": {}, "collect": {"enabled": True}})
    before = c.to_json()
    assert aux_object.resolve(c).to_json() == before
    cfg0, cfg3 = _cfg(0), _cfg(3)
    obs, targets = _batch(cfg0, 0)
    m0, g0, p0 = _grads(cfg0, LossConfig(), obs, targets)
    _, t3 = _batch(cfg3, 3)
    m3, g3, p3 = _grads(cfg3, LossConfig(object_weight=0.0), obs, dict(targets, object_pos=t3["object_pos"]))
    assert m0["loss"] == m3["loss"] and "object_l1" not in m3
    head = [k for k in g3 if k[0] == "object_head"]
    assert head and set(g3) - set(head) == set(g0)
    p0, p3 = _flat(p0), _flat(p3)
    for k in g0:
        np.testing.assert_array_equal(p0[k], p3[k], err_msg=str(k))  # drawn as without the head
        np.testing.assert_array_equal(g0[k], g3[k], err_msg=str(k))
    for k in head:
        assert not np.any(g3[k])


def test_weight_on_trains_the_image_path_only():
    """With the term on, the head's gradient reaches the vision towers and the projector, and not
    the proprio projector or the decoder (the head reads the projector's image tokens only)."""
    cfg = _cfg(3)
    obs, targets = _batch(cfg, 3)
    _, g_on, _ = _grads(cfg, LossConfig(object_weight=1.0, ce_weight=0.0, l1_weight=0.0), obs, targets)
    norm = {}
    for k, x in g_on.items():
        norm[k[0]] = norm.get(k[0], 0.0) + float(np.abs(x).sum())
    assert norm["object_head"] > 0 and norm["projector"] > 0 and norm["vision_backbone"] > 0
    assert norm["proprio_projector"] == 0 and norm["language_model"] == 0 and norm["action_head"] == 0


def test_policy_outputs_ignore_the_head():
    """predict() (what evaluation and export run) is the same whatever the head's weights."""
    cfg = _cfg(3)
    model = cfg.create(jax.random.PRNGKey(0))
    obs, _ = _batch(cfg, 3)
    graphdef, params = nnx.split(model)
    from evla_jax.models import vla

    out1 = jax.jit(vla.predict, static_argnums=0)(graphdef, params, obs)
    changed = jax.tree_util.tree_map_with_path(
        lambda p, x: x * 0 + 7.0 if "object_head" in jax.tree_util.keystr(p) else x, params)
    out2 = jax.jit(vla.predict, static_argnums=0)(graphdef, changed, obs)
    assert jax.tree.structure(out1) == jax.tree.structure(out2)
    for a, b in zip(jax.tree.leaves(out1), jax.tree.leaves(out2)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    fwd = jax.jit(vla.forward, static_argnums=0)
    assert not np.allclose(np.asarray(fwd(graphdef, params, obs).object_pos),
                           np.asarray(fwd(graphdef, changed, obs).object_pos))  # the head does change


def test_resolve_turns_the_weight_into_head_loss_and_collection():
    c = ml_collections.ConfigDict({"train": {"aux_object_weight": 0.5, "aux_object_dims": 6},
                                   "model": {"overrides": {}}, "loss": {}, "collect": {"enabled": True}})
    aux_object.resolve(c)
    assert c.model.overrides.object_head == 6 and c.loss.object_weight == 0.5 and c.collect.record_object
    c.train.aux_object_dims = 3
    with pytest.raises(ValueError, match="object_head=6"):
        aux_object.resolve(c)
    c.train.aux_object_weight = -1.0
    with pytest.raises(ValueError, match="aux_object_weight"):
        aux_object.resolve(c)


@pytest.mark.parametrize("head", [pytest.param(0, marks=pytest.mark.slow), 3])  # 0: test_restore_policy.py covers it
def test_checkpoints_with_and_without_the_head_restore_for_evaluation(tmp_path, head):
    """A run trained with the aux loss saves the head (its config names it) and restores for
    evaluation and export (restore_policy, load_policy) as one trained without it does."""
    from evla_jax.evaluation import load_policy
    from evla_jax.checkpoints import restore_policy
    from tests.training import restore_worker as W

    W.write_checkpoint(str(tmp_path), **({"object_head": head} if head else {}))
    mcfg, _, params, _ = restore_policy(str(tmp_path))
    keys = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(params)[0]]
    assert mcfg.object_head == head and any("object_head" in k for k in keys) == bool(head)
    policy = load_policy(str(tmp_path))
    assert policy.model_config.object_head == head
