"""The batched queue / mask / ensembler logic against a per-env plain-Python reference."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evla_jax.actions.ensemblers import ChunkPrediction, with_thresholds
from evla_jax.actions.registry import get_ensembler
from evla_jax.evaluation import control

K, D, T = 8, 7, 24


def _table(n, seed=0):
    """Chunks per (step, env): disc random, cont = disc + noise of a random scale (varied MAD)."""
    g = np.random.default_rng(seed)
    disc = g.uniform(-0.5, 0.5, (T, n, K, D)).astype(np.float32)
    scale = g.choice([0.0, 0.005, 0.02, 0.05, 0.2], size=(T, n, K, 1))
    cont = (disc + scale * g.normal(size=disc.shape)).astype(np.float32)
    conf = g.uniform(0.5, 1.0, (T, n, K, D)).astype(np.float32)
    return cont, disc, conf


def _reference(spec, cont, disc, conf, done_at):
    """Each env alone: its own batch-1 ensembler, a Python list as the queue."""
    n = cont.shape[1]
    executed = [[] for _ in range(n)]
    queries = np.zeros(n, int)
    steps = {}
    for b in range(n):
        name, opts, thr = spec[b]
        ens = get_ensembler(name, **opts)
        ens_step = steps.setdefault(name, jax.jit(ens.step))
        st = ens.init(1)
        if thr is not None:
            st = with_thresholds(st, thr)
        queue = []
        for t in range(T):
            if t >= done_at[b]:
                break
            if not queue:
                pred = ChunkPrediction(cont[t, b:b + 1], disc[t, b:b + 1], conf[t, b:b + 1])
                st, out = ens_step(st, pred, jnp.array([True]))
                h = max(int(out.horizon[0]), 1)
                queue = list(np.asarray(out.actions[0, :h]))
                queries[b] += 1
            executed[b].append(queue.pop(0))
    return executed, queries


def test_batched_queues_match_per_env_reference():
    spec = [("adahorizon", {}, 0.01), ("adahorizon", {}, 0.05), ("adahorizon", {}, 0.3),
            ("ar", {}, None), ("ar", {}, None), ("act_temporal", {}, None), ("act_temporal", {}, None),
            ("hybridvla", {}, None), ("cogact", {}, None)]
    n = len(spec)
    cont, disc, conf = _table(n)
    done_at = np.array([T, 5, T, 3, T, 7, T, 2, 11])
    groups = [control.Group(get_ensembler("adahorizon"), 3, (0.01, 0.05, 0.3)),
              control.Group(get_ensembler("ar"), 2), control.Group(get_ensembler("act_temporal"), 2),
              control.Group(get_ensembler("hybridvla"), 1), control.Group(get_ensembler("cogact"), 1)]
    params = {"cont": jnp.asarray(cont), "disc": jnp.asarray(disc), "conf": jnp.asarray(conf)}

    def apply(p, obs, ctx):
        t = ctx["t"]
        return ChunkPrediction(p["cont"][t], p["disc"][t], p["conf"][t])

    step = jax.jit(functools.partial(control.control_step, groups, apply))
    cs = control.init_control(groups, K, D)
    got = [[] for _ in range(n)]
    horizons = []
    for t in range(T):
        done = t >= done_at
        cs, action, log = step(params, cs, {"proprio": jnp.zeros((n, 8))}, {"t": jnp.int32(t)}, jnp.asarray(done))
        action, log = np.asarray(action), jax.device_get(log)
        active_now = ~done
        for b in np.nonzero(active_now)[0]:
            got[b].append(action[b])
        assert not (log["query"] & done).any(), "a finished env asked for a chunk"
        assert (log["horizon"][~log["query"]] == 0).all()
        horizons.append(log["horizon"])
        # finished envs execute the idle (zero) action
        assert np.all(action[done] == 0.0)
    ref, ref_q = _reference(spec, cont, disc, conf, done_at)
    for b in range(n):
        assert len(got[b]) == len(ref[b]) == min(done_at[b], T)
        np.testing.assert_allclose(np.stack(got[b]), np.stack(ref[b]), rtol=1e-6, atol=1e-6, err_msg=f"env {b}")
    cs = control.mark_done(cs, T >= done_at)
    np.testing.assert_array_equal(np.asarray(cs.steps), np.minimum(done_at, T))
    np.testing.assert_array_equal(np.asarray(cs.queries), ref_q)
    h = np.stack(horizons)
    # the three thresholds give different horizon mixes (the grid is real), ar always K
    assert len({tuple(h[:, i]) for i in range(3)}) > 1
    assert set(h[:, 3][h[:, 3] > 0]) == {K}
    assert set(h[:, 5][h[:, 5] > 0]) == {1}


def test_absolute_mode_holds_last_action_when_done():
    groups = [control.Group(get_ensembler("ar"), 2)]
    chunk = jnp.arange(2 * K * D, dtype=jnp.float32).reshape(2, K, D)

    def apply(p, obs, ctx):
        return ChunkPrediction(chunk + ctx["t"], chunk + ctx["t"], None)

    cs = control.init_control(groups, K, D)
    obs = {"proprio": jnp.zeros((2, 8))}
    cs, a0, _ = control.control_step(groups, apply, None, cs, obs, {"t": jnp.int32(0)}, absolute=True)
    cs, a1, _ = control.control_step(groups, apply, None, cs, obs, {"t": jnp.int32(1)},
                                     done=jnp.array([True, False]), absolute=True)
    np.testing.assert_array_equal(a1[0], a0[0])  # held
    np.testing.assert_array_equal(a1[1], chunk[1, 1])  # next queued action of the first chunk


def test_group_validation():
    with pytest.raises(ValueError, match="only apply to adahorizon"):
        control.Group(get_ensembler("ar"), 2, (0.1, 0.2))
    with pytest.raises(ValueError, match="2 thresholds for a group of 3"):
        control.Group(get_ensembler("adahorizon"), 3, (0.1, 0.2))
    with pytest.raises(ValueError, match="at least 1"):
        control.Group(get_ensembler("ar"), 0)
