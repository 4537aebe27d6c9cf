"""The joint CE + L1 objective against PyTorch's cross_entropy / l1_loss on the same numbers."""

import jax.numpy as jnp
import numpy as np
import pytest

from evla_jax.actions import bins
from evla_jax.training.loss import LossConfig, action_loss
from tests.require import require_modules


def _case(seed=0, b=3, k=8, d=7, v=600, vocab=515):
    rng = np.random.default_rng(seed)
    logits = rng.normal(size=(b, k * d + 1, v)).astype(np.float32) * 3
    actions = rng.uniform(-1, 1, size=(b, k, d)).astype(np.float32)
    ids = np.asarray(bins.encode(actions, vocab))
    cont = rng.uniform(-1, 1, size=(b, k, d)).astype(np.float32)
    pad = np.ones((b, k), bool)
    pad[0, 5:] = False
    return logits, cont, ids, actions, pad


def test_loss_matches_torch():
    (torch,) = require_modules("torch")
    logits, cont, ids, actions, pad = _case()
    b, k, d = actions.shape
    loss, m = action_loss(jnp.asarray(logits), jnp.asarray(cont), jnp.asarray(ids),
                          jnp.asarray(actions), jnp.asarray(pad), eos_id=2, vocab_size=515,
                          config=LossConfig(l1_weight=0.5))
    tgt = np.concatenate([ids.reshape(b, -1), np.full((b, 1), 2)], 1)
    ce = torch.nn.functional.cross_entropy(torch.tensor(logits).reshape(-1, logits.shape[-1]),
                                           torch.tensor(tgt).reshape(-1).long())
    l1 = torch.nn.functional.l1_loss(torch.tensor(cont), torch.tensor(actions))
    np.testing.assert_allclose(float(m["ce"]), float(ce), rtol=1e-5)
    np.testing.assert_allclose(float(m["l1"]), float(l1), rtol=1e-5)
    np.testing.assert_allclose(float(loss), float(ce) + 0.5 * float(l1), rtol=1e-5)
    acc = (logits[:, :-1].argmax(-1) == ids.reshape(b, -1)).mean()
    np.testing.assert_allclose(float(m["token_accuracy"]), acc, rtol=1e-6)
    np.testing.assert_allclose(float(m["l1_dim3"]), np.abs(cont - actions)[..., 3].mean(), rtol=1e-5)


def test_masked_padded_steps_and_perfect_prediction():
    logits, cont, ids, actions, pad = _case(1)
    b, k, d = actions.shape
    _, m = action_loss(jnp.asarray(logits), jnp.asarray(cont), jnp.asarray(ids), jnp.asarray(actions),
                       jnp.asarray(pad), eos_id=2, vocab_size=515,
                       config=LossConfig(mask_padded_actions=True, include_stop_token=False))
    w = np.repeat(pad, d, 1)
    ref_nll = -(logits[:, :-1] - np.log(np.exp(logits[:, :-1]).sum(-1, keepdims=True)))
    ref_nll = np.take_along_axis(ref_nll, ids.reshape(b, -1)[..., None], -1)[..., 0]
    np.testing.assert_allclose(float(m["ce"]), (ref_nll * w).sum() / w.sum(), rtol=1e-5)
    err = np.abs(cont - actions)[pad]
    np.testing.assert_allclose(float(m["l1"]), err.mean(), rtol=1e-5)
    # One-hot logits on the targets and the exact actions: accuracy 1, L1 0, CE ~ 0.
    tgt = np.concatenate([ids.reshape(b, -1), np.full((b, 1), 2)], 1)
    onehot = np.eye(600, dtype=np.float32)[tgt] * 100.0
    loss, m = action_loss(jnp.asarray(onehot), jnp.asarray(actions), jnp.asarray(ids),
                          jnp.asarray(actions), jnp.asarray(pad), eos_id=2, vocab_size=515)
    assert float(m["token_accuracy"]) == 1.0 and float(m["l1"]) == 0.0 and float(loss) < 1e-6
    assert float(m["disc_l1"]) <= 1 / 255 + 1e-6
