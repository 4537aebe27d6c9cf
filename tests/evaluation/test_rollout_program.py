"""The ONE MJX rollout program (rollout.rollout_program): tasks of different suites, and a batch
mixing them, run through one executable (XLA compile count 1), with the results of a
step-by-step Python loop per task; a second process loads the program from the persistent
compilation cache (evla_jax/jax_cache.py) and compiles nothing. On tests/evaluation/fake_env.py
(its episodes depend on the TaskSpec's kind, direction and max_steps); the real MJX env's
version is marked slow (minutes of XLA CPU compile)."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evla_jax import jax_cache
from evla_jax.actions.registry import get_ensembler
from evla_jax.evaluation import control, rollout
from evla_jax.sim import tasks as sim_tasks
from tests.evaluation import fake_env

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
A = dataclasses.replace(sim_tasks.get_task("real/pick_block_away"), max_steps=18)
B = dataclasses.replace(sim_tasks.get_task("ood_env/open_drawer"), max_steps=16)


def _groups():
    return [control.Group(get_ensembler("adahorizon"), 3, (0.001, 0.05, 1.0)),
            control.Group(get_ensembler("act_temporal"), 3)]


def _loop(policy, groups, tasks, keys):
    """Reference: the control step jitted alone, the env stepped from Python, until max_steps."""
    n = keys.shape[0]
    spec = sim_tasks.stack_specs(tasks)
    cfg = fake_env.EnvConfig()
    state, obs = fake_env.reset(keys, spec, cfg)
    cs = control.init_control(groups, fake_env.K, fake_env.D)
    params = policy.batch_params(None, keys, "mjx")
    ctl = jax.jit(lambda *a: control.control_step(groups, policy.apply, *a))
    hz = []
    for t in range(max(t.max_steps for t in tasks)):
        ctx = {"task_id": jnp.zeros(n, jnp.int32), "t": jnp.int32(t), "env": jnp.arange(n)}
        cs, a, log = ctl(params, cs, dict(obs, wrist_image=None), ctx, state.done)
        hz.append(np.asarray(log["horizon"]))
        state, obs, _, _ = fake_env.step(state, a, spec, cfg)
    cs = control.mark_done(cs, state.done)
    return np.asarray(state.success), np.asarray(cs.steps), np.asarray(cs.queries), np.stack(hz)


def test_two_suites_and_a_mixed_batch_share_one_compiled_program():
    groups = _groups()
    pol = fake_env.ToGoal()
    keys = jax.random.split(jax.random.key(3), 6)
    mixed = [A, B, A, B, B, A]
    with jax_cache.CompileCounter() as c:
        ra = rollout.run_batch_mjx(pol, groups, A, 0, keys, render_size=8, env=fake_env.ENV)
        rb = rollout.run_batch_mjx(pol, groups, B, 1, keys, render_size=8, env=fake_env.ENV)
        rm = rollout.run_batch_mjx(pol, groups, mixed, np.array([0, 1, 0, 1, 1, 0]), keys, render_size=8,
                                   env=fake_env.ENV)
    assert c.compiles_of("_rollout_program") == 1, dict(c.by_name)
    for task_list, res in (([A] * 6, ra), ([B] * 6, rb), (mixed, rm)):
        s, steps, q, hz = _loop(pol, groups, task_list, keys)
        np.testing.assert_array_equal(res.success, s)
        np.testing.assert_array_equal(res.length, steps)
        np.testing.assert_array_equal(res.queries, q)
        np.testing.assert_array_equal(res.horizon, hz[:res.horizon.shape[0]])
        assert res.horizon.shape[0] == steps.max()
    # the tasks' data matters: different goals and limits give different episodes
    assert (ra.success != rb.success).any() or (ra.length != rb.length).any()
    assert ra.length.max() <= A.max_steps and rb.length.max() <= B.max_steps
    for r, t in ((ra, A), (rb, B)):  # successes end early, failures run to their task's limit
        assert r.success.any() and (~r.success).any(), (r.success, r.length)
        assert (r.length[~r.success] == t.max_steps).all() and (r.length <= t.max_steps).all()


def test_the_step_bound_covers_every_task():
    every = [t for s in sim_tasks.SUITES for t in sim_tasks.suite(s)]
    assert rollout.MAX_STEPS == max(t.max_steps for t in every) == 130
    long = dataclasses.replace(A, max_steps=200)
    assert rollout.scan_steps(sim_tasks.batch_spec(long, 2)) == 200
    assert rollout.scan_steps(sim_tasks.batch_spec(B, 2)) == rollout.MAX_STEPS
    with pytest.raises(ValueError, match="2 tasks for 3 envs"):
        rollout.task_spec([A, B], 3)


def test_a_second_process_loads_the_program_from_the_cache(tmp_path):
    env = dict(os.environ, EVLA_JAX_CACHE=str(tmp_path / "xla"), JAX_PLATFORMS="cpu", PYTHONPATH=ROOT)
    runs = []
    for _ in range(2):
        out = subprocess.run([sys.executable, os.path.join(HERE, "fake_env.py")], env=env, cwd=ROOT,
                             capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
    first, second = runs
    assert first["cache_dir"] == str(tmp_path / "xla") and os.listdir(tmp_path / "xla")
    assert first["compiles"] >= 1 and first["program_events"] == 1
    assert second["program_events"] == 1 and second["hits"] == second["events"] >= 1
    assert second["compiles"] == 0, second
    assert first["lengths"] == second["lengths"]


def test_cache_switch(monkeypatch, tmp_path):
    monkeypatch.setenv(jax_cache.ENV, "off")
    assert jax_cache._decide(None, True) is None
    monkeypatch.setenv(jax_cache.ENV, str(tmp_path))
    assert jax_cache._decide(None, False) == str(tmp_path)
    monkeypatch.delenv(jax_cache.ENV)
    assert jax_cache._decide(str(tmp_path), True) == str(tmp_path / "xla_cache")
    assert jax_cache._decide(None, False) is None
    assert jax_cache._decide(None, None) is None  # the CPU: off unless asked
    with pytest.raises(ValueError, match="on="):
        jax_cache._decide(None, "yes")


@pytest.mark.slow
def test_real_mjx_env_two_suites_one_compile():
    """The real MJX env (minutes of XLA CPU compile): two tasks of two suites, one executable."""
    from evla_jax.evaluation import policy as P

    groups = [control.Group(get_ensembler("ar"), 2)]
    keys = jax.random.split(jax.random.key(0), 2)
    with jax_cache.CompileCounter() as c:
        out = [rollout.run_batch_mjx(P.ZeroPolicy(), groups, dataclasses.replace(sim_tasks.get_task(n), max_steps=3),
                                     0, keys, render=False) for n in ("real/pick_block_away", "ood_env/open_drawer")]
    assert c.compiles_of("_rollout_program") == 1, dict(c.by_name)
    assert all((r.length == 3).all() and not r.success.any() for r in out)
