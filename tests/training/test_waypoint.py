"""The auxiliary waypoint target (data/trajectory.py waypoint_targets, models/heads.py WaypointHead,
loss.waypoint_weight): targets against a hand-made episode, the loss term against NumPy, the
transform's units against the proprio normalization, and the head learning through the real step."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evla_jax.actions import bins
from evla_jax.data.trajectory import waypoint_targets
from evla_jax.training import sharding as shd
from evla_jax.training import trainer
from evla_jax.training.loss import LossConfig, action_loss
from tests.training.configs_for_tests import debug_config


def test_waypoint_targets_hand_case():
    # gripper (last dim, 1 open): open for steps 0-2, closed 3-5, open 6-7
    grip = np.array([1, 1, 1, 0, 0, 0, 1, 1], np.float32)
    actions = np.zeros((8, 7), np.float32)
    actions[:, -1] = grip
    proprio = np.zeros((8, 8), np.float32)
    proprio[:, 0] = np.arange(8) * 10.0  # x = 10 t
    proprio[:, 1] = -np.arange(8)
    proprio[:, 5] = 99.0  # not a position dim: ignored
    w = waypoint_targets(actions, proprio)
    # the next change after t: t=0,1,2 -> 3; t=3,4,5 -> 6; t=6,7 -> none: the last step (7)
    nxt = np.array([3, 3, 3, 6, 6, 6, 7, 7])
    np.testing.assert_allclose(w[:, 0], 10.0 * (nxt - np.arange(8)))
    np.testing.assert_allclose(w[:, 1], -(nxt - np.arange(8)))
    np.testing.assert_allclose(w[:, 2], 0.0)
    assert w.shape == (8, 3) and w.dtype == np.float32
    # a continuous gripper command: the 0.5 threshold decides open / closed
    actions[:, -1] = [0.9, 0.6, 0.7, 0.2, 0.4, 0.45, 0.8, 0.55]
    np.testing.assert_allclose(waypoint_targets(actions, proprio), w)
    with pytest.raises(ValueError, match="proprio rows"):
        waypoint_targets(actions, proprio[:5])


def test_waypoint_loss_term_against_numpy():
    rng = np.random.default_rng(0)
    b, k, d, v, vocab = 3, 2, 7, 600, 515
    logits = jnp.asarray(rng.normal(size=(b, k * d + 1, v)).astype(np.float32))
    actions = rng.uniform(-1, 1, size=(b, k, d)).astype(np.float32)
    ids = jnp.asarray(bins.encode(actions, vocab))
    cont = jnp.asarray(rng.uniform(-1, 1, size=(b, k, d)).astype(np.float32))
    pad = jnp.ones((b, k), bool)
    wp, tgt = rng.normal(size=(b, 3)).astype(np.float32), rng.normal(size=(b, 3)).astype(np.float32)
    base, m0 = action_loss(logits, cont, ids, jnp.asarray(actions), pad, 2, vocab)
    loss, m = action_loss(logits, cont, ids, jnp.asarray(actions), pad, 2, vocab,
                          config=LossConfig(waypoint_weight=0.5), waypoint=jnp.asarray(wp),
                          waypoint_target=jnp.asarray(tgt))
    ref = np.abs(wp - tgt).mean()
    np.testing.assert_allclose(float(m["waypoint_l1"]), ref, rtol=1e-6)
    np.testing.assert_allclose(float(loss), float(base) + 0.5 * ref, rtol=1e-6)
    assert "waypoint_l1" not in m0  # off by default: the paper's objective unchanged
    with pytest.raises(ValueError, match="waypoint_head"):
        action_loss(logits, cont, ids, jnp.asarray(actions), pad, 2, vocab, config=LossConfig(waypoint_weight=1.0))


def test_waypoint_head_learns_through_the_train_step(tmp_path):
    cfg = debug_config(str(tmp_path), steps=1, batch_size=4)
    cfg.model.overrides.lora_rank = 0
    cfg.model.overrides.waypoint_head = True
    cfg.loss.waypoint_weight = 1.0
    cfg.optim.lr = 3e-3
    mesh = shd.make_mesh(1, 1)
    built = trainer.build(cfg, mesh=mesh)
    obs, targets = next(trainer.FakeSource(built.model_config, 4, seed=3))
    assert targets["waypoint"].shape == (4, 3)
    obs, targets = shd.shard_batch((obs, targets), mesh)
    state, first = built.step_fn(built.state, obs, targets)
    for _ in range(80):
        state, m = built.step_fn(state, obs, targets)
    assert float(m["waypoint_l1"]) < 0.25 * float(first["waypoint_l1"]), (first["waypoint_l1"], m["waypoint_l1"])
    assert np.isfinite(float(m["loss"]))


def test_held_out_validation_reports_the_waypoint_head(tmp_path):
    """train_from_config with the head on: the held-out rows carry val_waypoint_* with the ratio
    l1 / const, and the constant is the per-dimension median's error on the held-out targets."""
    from evla_jax.recipes.pipeline import train_from_config
    from tests.training.test_memory_source import config_and_episodes

    c, ds, _ = config_and_episodes(tmp_path / "run")
    with c.model.overrides.unlocked():
        c.model.overrides.waypoint_head = True
    c.loss.waypoint_weight = 1.0
    c.train.val_every = 1
    out = train_from_config(c, log=lambda s: None, memory={ds.name: ds, "__val__": ds}, progress=False)
    vals = [h for h in out["train"]["history"] if h.get("kind") == "val"]
    assert vals, "no held-out validation rows"
    v = vals[-1]
    assert 0 < v["val_waypoint_const"] and np.isfinite(v["val_waypoint_l1"])
    np.testing.assert_allclose(v["val_waypoint_ratio"], v["val_waypoint_l1"] / v["val_waypoint_const"], rtol=1e-6)
    train_rows = [h for h in out["train"]["history"] if h.get("kind", "train") == "train"]
    assert all("waypoint_l1" in h for h in train_rows)
