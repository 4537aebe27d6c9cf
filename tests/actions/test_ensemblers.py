"""The ensembler interface (evla_jax/actions/ensemblers.py): hand-computed ACT / CogACT /
HybridVLA values, independent NumPy references for the per-step ensemblers (ACT written the
way ACT stores predictions: a whole-episode table), the query mask and resets, and input errors.
Every step is jitted (once per ensembler, batch 3).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evla_jax.actions import ensemblers as ens
from evla_jax.actions import registry
from evla_jax.actions.normalize import unnormalize
from evla_jax.types import PolicyOutput

K, D, B = 8, 7, 3
ENS = {n: registry.get_ensembler(n) for n in registry.PAPER_NAMES}  # the variants: test_variants.py
STEP = {n: jax.jit(e.step) for n, e in ENS.items()}
RESET = {n: jax.jit(e.reset) for n, e in ENS.items()}
ALL = np.ones((B,), bool)


def _pred(cont, disc=None, conf=None):
    cont = np.asarray(cont, np.float32)
    disc = cont if disc is None else np.asarray(disc, np.float32)
    return ens.ChunkPrediction(cont, disc, None if conf is None else np.asarray(conf, np.float32))


def _const_chunks(values):
    """ "B K D" chunks whose step k holds values[b] + k/100 in every dim."""
    v = (
        np.asarray(values, np.float32)[:, None, None]
        + np.arange(K, dtype=np.float32)[None, :, None] / 100
    )
    return np.broadcast_to(v, (len(values), K, D)).copy()


# ----------------------------------------------------------------- whole-chunk ensemblers


def test_cont_and_ar_return_whole_chunk_and_mad():
    rng = np.random.default_rng(0)
    cont, disc = rng.normal(size=(2, B, K, D)).astype(np.float32)
    query = np.array([True, False, True])
    for name, want in (("cont", cont), ("ar", disc)):
        _state, out = STEP[name](ENS[name].init(B), _pred(cont, disc), query)
        np.testing.assert_array_equal(np.asarray(out.actions), want)
        assert np.asarray(out.horizon).tolist() == [8, 0, 8]
        np.testing.assert_allclose(np.asarray(out.mad), np.abs(cont - disc).mean(-1), rtol=1e-6)


def test_adahorizon_ensembler_executes_discrete_prefix():
    cont = np.zeros((B, K, D), np.float32)
    disc = cont.copy()
    disc[1, 5:] = 0.05  # env 1: first disagreement at step 6 -> 5 actions
    disc[2] = 0.1  # env 2: disagreement everywhere -> 4 actions, one replan
    state, out = STEP["adahorizon"](ENS["adahorizon"].init(B), _pred(cont, disc), ALL)
    assert np.asarray(out.horizon).tolist() == [8, 5, 4]
    np.testing.assert_array_equal(np.asarray(out.actions), disc)
    assert np.asarray(state.counters.replan_ctr).tolist() == [0, 0, 1]
    state = RESET["adahorizon"](state, np.array([False, False, True]))
    assert np.asarray(state.counters.replan_ctr).tolist() == [0, 0, 0]
    assert np.asarray(state.counters.max_replan_ctr).tolist() == [0, 0, 1]
    state = jax.jit(ENS["adahorizon"].reset_task)(state, np.array([False, False, True]))
    assert np.asarray(state.counters.max_replan_ctr).tolist() == [0, 0, 0]


# ----------------------------------------------------------------- ACT temporal ensembling


def test_act_weights_by_hand():
    """Three queries with chunk q constant = q+1: step 2 averages 1 (oldest), 2, 3 (newest)."""
    step, state = STEP["act_temporal"], ENS["act_temporal"].init(B)
    for q in range(3):
        chunk = np.full((B, K, D), q + 1.0, np.float32)
        state, out = step(state, _pred(chunk), ALL)
    w = [1.0, math.exp(-0.01), math.exp(-0.02)]  # i = 0 the oldest
    want = (1 * w[0] + 2 * w[1] + 3 * w[2]) / sum(w)  # = 5.920696 / 2.970249
    assert want == pytest.approx(1.993333, abs=1e-6)
    np.testing.assert_allclose(np.asarray(out.actions[:, 0]), want, rtol=1e-6)
    assert np.asarray(out.horizon).tolist() == [1, 1, 1]
    # Step t+6 is covered by the two newer chunks only (chunk 0 ends at step 7 = t+5).
    w2 = [1.0, math.exp(-0.01)]
    np.testing.assert_allclose(
        np.asarray(out.actions[:, 6]), (2 * w2[0] + 3 * w2[1]) / sum(w2), rtol=1e-6
    )


def _act_reference(chunks, m=0.01):
    """ACT's bookkeeping: table[q, q:q+K] = chunk queried at step q; step t averages the table's
    column t over the populated rows, oldest first, weights exp(-m * arange)."""
    n = len(chunks)
    table = np.full((n, n + K, D), np.nan)
    outs = []
    for t, c in enumerate(chunks):
        table[t, t : t + K] = c
        row = []
        for k in range(K):
            col = table[: t + 1, t + k]
            col = col[~np.isnan(col[:, 0])]
            w = np.exp(-m * np.arange(len(col)))
            row.append((w[:, None] * col).sum(0) / w.sum())
        outs.append(np.stack(row))
    return outs


def _cogact_reference(chunks, alpha=0.1):
    """CogACT as described: last K predictions of the current step, ref = newest, cos over D."""
    outs = []
    for t in range(len(chunks)):
        row = []
        for k in range(K):
            preds = [chunks[q][t + k - q] for q in range(max(0, t + k - K + 1), t + 1)]
            preds = np.stack(preds)  # oldest .. newest
            ref = preds[-1]
            cos = preds @ ref / (np.linalg.norm(preds, axis=1) * np.linalg.norm(ref) + 1e-7)
            w = np.exp(alpha * cos)
            row.append((w[:, None] * preds).sum(0) / w.sum())
        outs.append(np.stack(row))
    return outs


@pytest.mark.parametrize(
    "name,ref", [("act_temporal", _act_reference), ("cogact", _cogact_reference)]
)
def test_per_step_ensemblers_match_reference_over_an_episode(name, ref):
    rng = np.random.default_rng(1)
    n = 12  # more than K queries: the oldest chunks must drop out
    seq = rng.normal(size=(n, B, K, D)).astype(np.float32)
    state = ENS[name].init(B)
    got = []
    for t in range(n):
        state, out = STEP[name](state, _pred(seq[t], seq[t] + 5.0), ALL)  # source = cont
        got.append(np.asarray(out.actions))
    for b in range(B):
        want = ref([seq[t, b].astype(np.float64) for t in range(n)])
        np.testing.assert_allclose(
            np.stack([g[b] for g in got]), np.stack(want), rtol=2e-5, atol=2e-6
        )


def test_act_source_disc_uses_discrete_chunk():
    e = registry.get_ensembler("act_temporal", source="disc")
    cont = np.zeros((B, K, D), np.float32)
    _, out = jax.jit(e.step)(e.init(B), _pred(cont, cont + 2.0), ALL)
    np.testing.assert_array_equal(np.asarray(out.actions), cont + 2.0)


# ----------------------------------------------------------------- CogACT adaptive ensembling


def test_cogact_identical_predictions_are_unchanged():
    rng = np.random.default_rng(2)
    base = rng.normal(size=(B, K + 4, D)).astype(np.float32)  # the true trajectory
    state = ENS["cogact"].init(B)
    for t in range(5):  # every chunk predicts the same action for the same step
        state, out = STEP["cogact"](state, _pred(base[:, t : t + K]), ALL)
        np.testing.assert_allclose(
            np.asarray(out.actions), base[:, t : t + K], rtol=1e-6, atol=1e-7
        )


def test_cogact_weights_by_hand():
    old = np.zeros((B, K, D), np.float32)
    old[:, 1, 1] = 1.0  # old chunk's prediction for the next step: e_1
    new = np.zeros((B, K, D), np.float32)
    new[:, 0, 0] = 1.0  # new chunk's prediction for this step: e_0 (cos = 0 with the old one)
    state, _ = STEP["cogact"](ENS["cogact"].init(B), _pred(old), ALL)
    _, out = STEP["cogact"](state, _pred(new), ALL)
    w_new, w_old = math.exp(0.1 * 1.0), math.exp(0.0)
    want = np.zeros(D)
    want[0], want[1] = w_new / (w_new + w_old), w_old / (w_new + w_old)  # 0.52498, 0.47502
    assert want[0] == pytest.approx(0.524979, abs=1e-6)
    np.testing.assert_allclose(
        np.asarray(out.actions[:, 0]), np.broadcast_to(want, (B, D)), atol=1e-6
    )


# ----------------------------------------------------------------- HybridVLA


def test_hybridvla_fuses_above_theta_and_falls_back_below():
    cont = np.zeros((B, K, D), np.float32)
    cont[..., :6], cont[..., 6] = 0.2, 0.3
    disc = np.zeros((B, K, D), np.float32)
    disc[..., :6], disc[..., 6] = 0.4, 0.9
    conf = np.full((B, K, D), 0.9, np.float32)
    conf[:, :, 6] = 0.0  # the gripper's confidence is not part of the test
    conf[:, 1, :6] = 0.7  # step 1: mean 0.7 < 0.8 -> continuous
    conf[:, 2, :6] = 0.79  # step 2: just below -> continuous
    conf[:, 3, :3] = 1.0  # step 3: mean of [1,1,1,.55,.55,.55] = 0.775 -> continuous
    conf[:, 3, 3:6] = 0.55
    conf[:, 4, :6] = [1.0, 1.0, 1.0, 1.0, 0.7, 0.3]  # mean 0.8333 > 0.8 -> fused
    disc[:, 5, 6] = 0.6  # step 5: averaged gripper (0.3+0.6)/2 = 0.45 -> 0
    _, out = STEP["hybridvla"](ENS["hybridvla"].init(B), _pred(cont, disc, conf), ALL)
    a = np.asarray(out.actions[0])
    fused = [0.3] * 6 + [1.0]  # (0.2+0.4)/2, gripper (0.3+0.9)/2 = 0.6 > 0.5 -> 1
    for k in (0, 4, 6, 7):
        np.testing.assert_allclose(a[k], fused, rtol=1e-6)
    for k in (1, 2, 3):
        np.testing.assert_array_equal(a[k], cont[0, k])
    np.testing.assert_allclose(a[5], [0.3] * 6 + [0.0], rtol=1e-6)
    assert np.asarray(out.horizon).tolist() == [8, 8, 8]
    # A mean exactly at theta is not above it (0.75 and its sums are exact in float32).
    at = registry.get_ensembler("hybridvla", theta=0.75)
    conf_at = conf.copy()
    conf_at[:, 0, :6] = 0.75
    conf_at[:, 4, :6] = [1.0, 1.0, 1.0, 0.5, 0.5, 0.5]
    _, out_at = jax.jit(at.step)(at.init(B), _pred(cont, disc, conf_at), ALL)
    for k in (0, 4):
        np.testing.assert_array_equal(np.asarray(out_at.actions[0, k]), cont[0, k])
    np.testing.assert_allclose(np.asarray(out_at.actions[0, 6]), fused, rtol=1e-6)
    # The HybridVLA code's rule "sum > 5.8 of 6" is theta = 5.8 / 6.
    strict = registry.get_ensembler("hybridvla", theta=5.8 / 6)
    _, out = jax.jit(strict.step)(strict.init(B), _pred(cont, disc, conf), ALL)
    np.testing.assert_array_equal(np.asarray(out.actions[0, 0]), cont[0, 0])  # sum 5.4


def test_hybridvla_needs_confidence():
    with pytest.raises(ValueError, match="confidence"):
        ENS["hybridvla"].step((), _pred(np.zeros((B, K, D))), ALL)


# ----------------------------------------------------------------- query mask, reset, interface


@pytest.mark.parametrize("name", ["act_temporal", "cogact", "adahorizon"])
def test_unqueried_envs_keep_their_state(name):
    rng = np.random.default_rng(3)
    state = ENS[name].init(B)
    for t in range(3):
        c = rng.normal(size=(B, K, D)).astype(np.float32) * 0.05
        state, _ = STEP[name](
            state, _pred(c, c + rng.normal(size=c.shape).astype(np.float32) * 0.1), ALL
        )
    before = jax.tree_util.tree_leaves(state)
    c = rng.normal(size=(B, K, D)).astype(np.float32)
    query = np.array([False, True, False])
    state2, out = STEP[name](state, _pred(c, c + 1.0), query)
    assert np.asarray(out.horizon)[[0, 2]].tolist() == [0, 0]
    changed = False
    for old, new in zip(before, jax.tree_util.tree_leaves(state2)):
        np.testing.assert_array_equal(np.asarray(new)[[0, 2]], np.asarray(old)[[0, 2]])
        changed |= not np.array_equal(np.asarray(new)[1], np.asarray(old)[1])
    assert changed, "the queried env's state should have advanced"


def test_act_reset_forgets_history():
    step = STEP["act_temporal"]
    state, _ = step(ENS["act_temporal"].init(B), _pred(_const_chunks([5, 5, 5])), ALL)
    state = RESET["act_temporal"](state, np.array([True, False, False]))
    _, out = step(state, _pred(_const_chunks([1, 1, 1])), ALL)
    a = np.asarray(out.actions[:, 0, 0])
    assert a[0] == pytest.approx(1.0)  # only the fresh chunk
    w = [1.0, math.exp(-0.01)]
    assert a[1] == pytest.approx((5.01 * w[0] + 1.0 * w[1]) / sum(w), rel=1e-6)


def test_get_ensembler_errors_and_config():
    with pytest.raises(ValueError, match="unknown ensembler"):
        registry.get_ensembler("temporal")
    with pytest.raises(ValueError, match="no option"):
        registry.get_ensembler("cogact", m=0.01)
    with pytest.raises(ValueError, match="source"):
        registry.get_ensembler("cogact", source="both")
    with pytest.raises(ValueError, match="theta"):
        registry.get_ensembler("hybridvla", theta=5.8)
    with pytest.raises(ValueError, match="exceeds the chunk length"):
        registry.get_ensembler("adahorizon", chunk_len=3)
    e = registry.ensembler_from_config({"name": "hybridvla", "theta": 0.9})
    assert e.name == "hybridvla" and e.config == (("theta", 0.9),)
    with pytest.raises(ValueError, match=r"\(B, 8, 7\)"):
        ENS["cont"].step((), _pred(np.zeros((B, 4, D))), ALL)
    with pytest.raises(ValueError, match="query mask"):
        ENS["cont"].step((), _pred(np.zeros((B, K, D))), np.ones((2,), bool))


def test_from_policy_output_unnormalizes_both_chunks():
    rng = np.random.default_rng(4)
    q01, q99 = -rng.uniform(1, 2, D).astype(np.float32), rng.uniform(1, 2, D).astype(np.float32)
    x = rng.uniform(-1, 1, (2, B, K, D)).astype(np.float32)
    conf = rng.uniform(0, 1, (B, K, D)).astype(np.float32)
    out = PolicyOutput(
        disc_logits=None,
        disc_ids=None,
        disc_actions=jnp.asarray(x[0]),
        disc_confidence=jnp.asarray(conf),
        cont_actions=jnp.asarray(x[1]),
    )
    p = ens.ChunkPrediction.from_policy_output(out, q01, q99)
    np.testing.assert_allclose(np.asarray(p.cont), unnormalize(x[1], q01, q99), rtol=1e-6)
    np.testing.assert_allclose(
        np.asarray(p.disc)[..., :6],
        0.5 * (x[0, ..., :6] + 1) * (q99 - q01)[:6] + q01[:6],
        rtol=1e-5,
    )
    np.testing.assert_array_equal(
        np.asarray(p.disc)[..., 6], x[0, ..., 6]
    )  # gripper not normalized
    np.testing.assert_array_equal(np.asarray(p.confidence), conf)
