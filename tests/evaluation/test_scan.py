"""The MJX path's single jitted lax.scan against a step-by-step Python loop over the same
control logic, on a tiny point-mass env with sim.env's interface (the real MJX env compiles for
many minutes on XLA CPU; test_mjx_env_expert below runs it, marked slow)."""

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evla_jax import evaluation
from evla_jax.actions.ensemblers import ChunkPrediction
from evla_jax.actions.registry import get_ensembler
from evla_jax.evaluation import control, rollout
from evla_jax.sim import tasks as sim_tasks

K, D = 8, 7


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    image_size: int = 8
    wrist: bool = False
    render: bool = True
    absolute: bool = False


def _obs(p, goal, cfg):
    prop = jnp.concatenate([p, goal, jnp.zeros(p.shape[:1] + (2,))], -1)
    img = jnp.broadcast_to((jnp.clip(p, 0, 1) * 255).astype(jnp.uint8)[:, None, None, :], (p.shape[0], 8, 8, 3))
    return {"proprio": prop, "image": img}


def reset(keys, task, cfg):
    p = jax.vmap(lambda k: jax.random.uniform(k, (3,)))(keys)
    goal = jnp.full_like(p, 0.5)
    n = p.shape[0]
    state = {"p": p, "goal": goal, "t": jnp.zeros(n, jnp.int32), "done": jnp.zeros(n, bool),
             "success": jnp.zeros(n, bool)}
    return _S(**state), _obs(p, goal, cfg)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class _S:
    p: jax.Array
    goal: jax.Array
    t: jax.Array
    done: jax.Array
    success: jax.Array


def step(state, action, task, cfg):
    p = state.p + action[:, :3]
    t = state.t + 1
    success = state.success | (jnp.linalg.norm(p - state.goal, axis=-1) < 0.03)
    done = state.done | success | (t >= task.max_steps)
    return _S(p, state.goal, t, done, success), _obs(p, state.goal, cfg), done, success


FAKE = types.SimpleNamespace(EnvConfig=EnvConfig, reset=reset, step=step)


class ToGoal:
    """A chunk of steps towards the goal in proprio[3:6]; the continuous head lags more with k."""

    name, chunk_len, action_dim, needs_images, needs_wrist, image_size, action_mode = \
        "to_goal", K, D, True, False, 8, "delta"

    def bind(self, instructions):
        pass

    def batch_params(self, task, keys, backend):
        return jnp.float32(0.2)

    def apply(self, gain, obs, ctx):
        p, goal = obs["proprio"][:, :3], obs["proprio"][:, 3:6]
        d = jnp.concatenate([gain * (goal - p), jnp.ones((p.shape[0], 4))], -1)  # "N D"
        disc = jnp.broadcast_to(d[:, None], (p.shape[0], K, D))
        bright = (obs["image"][:, 0, 0, :1] > 100)[:, None, :]  # "N 1 1": some envs lag, some not
        lag = 1.0 + 0.5 * jnp.arange(K)[None, :, None] / K * bright
        return ChunkPrediction(cont=disc * lag, disc=disc, confidence=jnp.full_like(disc, 0.9))


def _loop_reference(policy, groups, task, keys, rows):
    """The same control step, one Python iteration per env step."""
    params = policy.batch_params(task, keys, "mjx")
    cfg = EnvConfig()
    state, obs = reset(keys, task, cfg)
    cs = control.init_control(groups, K, D)
    n, frames, hz = keys.shape[0], [], []
    ctl = jax.jit(lambda *a: control.control_step(groups, policy.apply, *a))
    for t in range(task.max_steps):
        ctx = {"task_id": jnp.zeros(n, jnp.int32), "t": jnp.int32(t), "env": jnp.arange(n)}
        cs, a, log = ctl(params, cs, dict(obs, wrist_image=None), ctx, state.done)
        frames.append(np.asarray(obs["image"])[list(rows)])
        hz.append(np.asarray(log["horizon"]))
        state, obs, _, _ = step(state, a, task, cfg)
    frames.append(np.asarray(obs["image"])[list(rows)])
    cs = control.mark_done(cs, state.done)
    return np.asarray(state.success), np.asarray(cs.steps), np.asarray(cs.queries), np.stack(hz), np.stack(frames)


def test_scan_matches_step_loop():
    task = dataclasses.replace(sim_tasks.get_task("real/pick_block_away"), max_steps=30)
    groups = [control.Group(get_ensembler("adahorizon"), 4, (0.001, 0.01, 0.05, 1.0)),
              control.Group(get_ensembler("act_temporal"), 2), control.Group(get_ensembler("hybridvla"), 2)]
    keys = jax.random.split(jax.random.key(0), 8)
    rows = (0, 5)
    pol = ToGoal()
    res = rollout.run_batch_mjx(pol, groups, task, 0, keys, render_size=8, render=True, video_rows=rows, env=FAKE)
    s, steps, q, hz, frames = _loop_reference(pol, groups, task, keys, rows)
    assert s.any(), "the point mass should reach its goal in some envs"
    np.testing.assert_array_equal(res.success, s)
    np.testing.assert_array_equal(res.length, steps)
    np.testing.assert_array_equal(res.queries, q)
    T = res.horizon.shape[0]
    assert T == steps.max()
    np.testing.assert_array_equal(res.horizon, hz[:T])
    np.testing.assert_array_equal(res.frames, frames[:T + 1])
    assert len({tuple(res.horizon[:, i]) for i in range(4)}) > 1  # the threshold rows differ


@pytest.mark.slow
def test_mjx_env_expert_replay():
    """The real MJX env (compiles for many minutes on XLA CPU; quick on a GPU): replaying the
    expert through the scan reproduces the expert's own MJX episodes."""
    from evla_jax.evaluation import policy as P

    pol = P.ExpertPolicy()
    out = evaluation.evaluate(pol, "in_distribution", ["ar", "adahorizon"], episodes_per_task=2, num_envs=4,
                              tasks=["pick_block_away"], backend="mjx", videos=0, progress=False)
    recs = out["records"]  # rows of the one batch, cell-major: ar e0, ar e1, adahorizon e0, e1
    assert len(recs) == 4 and pol.last_success.any()
    np.testing.assert_array_equal([r["success"] for r in recs], pol.last_success)
    np.testing.assert_array_equal([r["length"] for r in recs], pol.last_length)
