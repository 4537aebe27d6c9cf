"""The evaluator's modelled inference latency (control.py + actions/async_queue.py): latency 0
reproduces the synchronous path exactly; per-env latencies, sync and async side by side in one
jitted program, execute a consistent plan without gaps and hold exactly the hand-counted ticks;
a rollout on MuJoCo C reports the holds."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evla_jax.actions.ensemblers import ChunkPrediction
from evla_jax.actions.registry import get_ensembler
from evla_jax.evaluation import control

K, D, T = 8, 7, 24


def _run(groups, apply, params, n, T, done_at=None, obs_fn=None):
    step = jax.jit(functools.partial(control.control_step, groups, apply))
    cs = control.init_control(groups, K, D)
    actions, logs = [], []
    state = np.zeros(n, np.float32)  # the "env": how many fresh actions each env has executed
    for t in range(T):
        done = np.zeros(n, bool) if done_at is None else t >= done_at
        obs = {"proprio": jnp.asarray(np.repeat(state[:, None], 8, 1))}
        cs, a, log = step(params, cs, obs, {"t": jnp.int32(t)}, jnp.asarray(done))
        log = jax.device_get(log)
        if "fresh" in log:
            state += log["fresh"]
        actions.append(np.asarray(a))
        logs.append(log)
    return cs, np.stack(actions), logs


def test_latency_zero_is_the_synchronous_evaluator():
    g = np.random.default_rng(1)
    disc = g.uniform(-0.5, 0.5, (T, 6, K, D)).astype(np.float32)
    cont = (disc + g.choice([0.0, 0.01, 0.1], size=(T, 6, K, 1)) * g.normal(size=disc.shape)).astype(np.float32)
    params = {"cont": jnp.asarray(cont), "disc": jnp.asarray(disc)}

    def apply(p, obs, ctx):
        return ChunkPrediction(p["cont"][ctx["t"]], p["disc"][ctx["t"]], None)

    done_at = np.array([T, 5, T, 9, T, 13])
    sync = [control.Group(get_ensembler("adahorizon"), 3, (0.01, 0.05, 0.3)), control.Group(get_ensembler("ar"), 3)]
    lat0 = [control.Group(get_ensembler("adahorizon"), 3, (0.01, 0.05, 0.3), latency_ticks=0, asynchronous=True),
            control.Group(get_ensembler("ar"), 3, latency_ticks=(0, 0, 0), asynchronous=(False, True, False))]
    cs_a, act_a, log_a = _run(sync, apply, params, 6, T, done_at)
    cs_b, act_b, log_b = _run(lat0, apply, params, 6, T, done_at)
    assert cs_a.aq is None and cs_b.aq is not None
    np.testing.assert_array_equal(act_a, act_b)
    for la, lb in zip(log_a, log_b):
        for k in ("query", "horizon", "mad"):
            np.testing.assert_array_equal(la[k], lb[k])
    np.testing.assert_array_equal(np.asarray(cs_a.queries), np.asarray(cs_b.queries))
    np.testing.assert_array_equal(np.asarray(control.idle_ticks(cs_b)), 0)


def _consistent_policy(p, obs, ctx):
    """Plans value s, s+1, ... in action dim 0 from an observation after s executed actions
    (the env state in proprio), gripper open: a correctly aligned queue executes 0, 1, 2, ..."""
    s = obs["proprio"][:, 0]
    n = s.shape[0]
    pose = s[:, None] + jnp.arange(K, dtype=jnp.float32)[None]
    a = jnp.zeros((n, K, D), jnp.float32).at[:, :, 0].set(pose).at[:, :, 6].set(1.0)
    return ChunkPrediction(a, a, None)


def test_per_env_latencies_sync_and_async_in_one_program():
    lat = (0, 1, 2, 4)
    groups = [control.Group(get_ensembler("ar"), 4, latency_ticks=lat, asynchronous=False),
              control.Group(get_ensembler("ar"), 4, latency_ticks=lat, asynchronous=True)]
    cs, acts, logs = _run(groups, _consistent_policy, None, 8, T)
    fresh = np.stack([lg["fresh"] for lg in logs])  # "T N"
    for b in range(8):
        executed = acts[fresh[:, b], b, 0]
        np.testing.assert_array_equal(executed, np.arange(len(executed)), err_msg=f"env {b}: a gap or a repeat")
        held = acts[~fresh[:, b], b]
        np.testing.assert_array_equal(held[:, :6], 0.0)  # holds: zero pose delta
        if b in (0, 4):
            assert fresh[:, b].all()
    # hand counts over 24 ticks, whole chunks of 8 (ar): sync waits L ticks per chunk,
    # async only for the first chunk
    idle = np.asarray(control.idle_ticks(cs))
    np.testing.assert_array_equal(idle[:4], [0, 3, 6, 8])  # L=1: ticks 0, 9, 18; L=2: 0-1, 10-11, 20-21; L=4: 0-3, 12-15
    np.testing.assert_array_equal(idle[4:], [0, 1, 2, 4])
    np.testing.assert_array_equal(np.asarray(cs.steps), T)  # active ticks: the episode's duration
    # the first tick of every env queries; async at L=4: the first chunk (nothing elapsed) is
    # queued whole (ticks 4-11), asked again at 8 with 4 left; later chunks arrive with 4
    # elapsed, so 4 of theirs are queued and the next request leaves at each arrival
    q = np.stack([lg["query"] for lg in logs])
    assert q[0].all()
    np.testing.assert_array_equal(np.nonzero(q[:, 7])[0], [0, 8, 12, 16, 20])
    np.testing.assert_array_equal(np.nonzero(q[:, 3])[0], [0, 12])  # sync, L=4: every 4 + 8 ticks


def test_too_old_chunks_are_dropped_and_the_env_holds():
    groups = [control.Group(get_ensembler("ar"), 2, latency_ticks=3, asynchronous=True, max_age_ticks=2)]
    cs, acts, logs = _run(groups, _consistent_policy, None, 2, 10)
    assert not np.stack([lg["fresh"] for lg in logs]).any()
    assert int(np.stack([lg["dropped"] for lg in logs]).sum()) == 2 * 3  # arrivals at 3, 6, 9
    np.testing.assert_array_equal(acts[..., 6], 0.0)  # no action ever: the gripper command stays 0


def test_group_latency_validation():
    ens = get_ensembler("ar")
    with pytest.raises(ValueError, match="3 values of latency_ticks for a group of 2"):
        control.Group(ens, 2, latency_ticks=(1, 2, 3))
    with pytest.raises(ValueError, match="whole control ticks"):
        control.Group(ens, 2, latency_ticks=1.5)
    with pytest.raises(ValueError, match="needs latency_ticks"):
        control.Group(ens, 2, asynchronous=True)


@pytest.mark.slow  # ~25 s on 2 busy cores, mostly compiling
def test_rollout_reports_holds_and_latency_zero_replays_the_expert():
    import dataclasses

    from evla_jax.evaluation import rollout
    from evla_jax.evaluation.policy import ExpertPolicy
    from evla_jax.sim import tasks as sim_tasks

    task = dataclasses.replace(sim_tasks.get_task("real/pick_ball_away"), max_steps=30)
    pol = ExpertPolicy()
    keys = rollout.episode_keys(3, "real", 0, np.arange(2))
    groups = [control.Group(get_ensembler("ar"), 2, latency_ticks=(0, 2), asynchronous=False)]
    res = rollout.run_batch_cpu(pol, groups, task, 0, keys)
    # latency 0 executes the recorded expert actions in order: the expert's own outcome
    assert res.length[0] == pol.last_length[0] and res.success[0] == pol.last_success[0]
    assert res.length[1] >= 22  # the expert needs 27 ticks here; held ticks 0-1, 10-11, 20-21
    np.testing.assert_array_equal(res.idle, [0, 6])  # sync at 2 ticks: 2 per chunk of 8
    np.testing.assert_array_equal(np.nonzero(res.query[:, 1])[0], [0, 10, 20])


@pytest.mark.slow  # compiles the scan twice (~4 min wall on the shared 2 cores)
def test_mjx_scan_with_modelled_latency_matches_the_step_loop():
    import dataclasses

    from evla_jax.evaluation import rollout
    from evla_jax.sim import tasks as sim_tasks

    from .test_scan import FAKE, ToGoal, _loop_reference

    task = dataclasses.replace(sim_tasks.get_task("real/pick_block_away"), max_steps=30)
    groups = [control.Group(get_ensembler("adahorizon"), 8, latency_ticks=(0, 1, 2, 2, 0, 1, 2, 2),
                            asynchronous=(False,) * 4 + (True,) * 4)]
    keys = jax.random.split(jax.random.key(0), 8)
    pol = ToGoal()
    res = rollout.run_batch_mjx(pol, groups, task, 0, keys, render_size=8, render=True, env=FAKE)
    s, steps, q, hz, _ = _loop_reference(pol, groups, task, keys, ())
    np.testing.assert_array_equal(res.success, s)
    np.testing.assert_array_equal(res.length, steps)
    np.testing.assert_array_equal(res.queries, q)
    np.testing.assert_array_equal(res.horizon, hz[:res.horizon.shape[0]])
    assert s.any()
    # async waits only for the first chunk (horizons >= 4 cover a 2-tick latency); sync per chunk
    np.testing.assert_array_equal(res.idle[4:], [0, 1, 2, 2])
    L = np.array([1, 2, 2])  # sync: L ticks per chunk, the last wait possibly cut by the episode's end
    assert res.idle[0] == 0 and np.all(res.idle[1:4] >= (res.queries[1:4] - 1) * L)
    assert np.all(res.idle[1:4] <= res.queries[1:4] * L)
