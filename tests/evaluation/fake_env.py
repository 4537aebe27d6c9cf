"""A point-mass env with sim.env's interface (reset / step / EnvConfig) whose episodes depend on
the TaskSpec it is given as data: the goal is drawn from the task's kind and direction, the
episode ends at the spec's max_steps. The real MJX env compiles for minutes on XLA CPU; this one
in seconds, so the one-program tests (compile counts, cache hits) run in CI. Also run as a
script by test_rollout_program.py's cache test: `python fake_env.py` runs two tasks through
the rollout program and prints the compile counts as JSON."""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import types

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    image_size: int = 8
    wrist: bool = False
    render: bool = True
    absolute: bool = False


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class State:
    p: jax.Array
    goal: jax.Array
    t: jax.Array
    done: jax.Array
    success: jax.Array
    max_steps: jax.Array


def goal_of(spec):
    """[N,3]: the task's data picks the goal (kind and direction), so tasks differ in outcome."""
    k = spec.kind.astype(jnp.float32)[:, None]
    return jnp.concatenate([0.5 + 0.6 * spec.direction, 0.5 + 0.2 * k], -1)


def _obs(p, goal):
    prop = jnp.concatenate([p, goal, jnp.zeros(p.shape[:1] + (2,))], -1)
    img = jnp.broadcast_to((jnp.clip(p, 0, 1) * 255).astype(jnp.uint8)[:, None, None, :], (p.shape[0], 8, 8, 3))
    return {"proprio": prop, "image": img}


def reset(keys, spec, cfg):
    p = jax.vmap(lambda k: jax.random.uniform(k, (3,)))(keys)
    goal = goal_of(spec)
    n = p.shape[0]
    st = State(p=p, goal=goal, t=jnp.zeros(n, jnp.int32), done=jnp.zeros(n, bool), success=jnp.zeros(n, bool),
               max_steps=jnp.broadcast_to(spec.max_steps, (n,)))
    return st, _obs(p, goal)


def step(state, action, spec, cfg):
    del spec  # the state's own (as sim.env)
    p = state.p + action[:, :3]
    t = state.t + 1
    success = state.success | (jnp.linalg.norm(p - state.goal, axis=-1) < 0.03)
    done = state.done | success | (t >= state.max_steps)
    st = dataclasses.replace(state, p=p, t=t, done=done, success=success)
    return st, _obs(p, state.goal), done, success


ENV = types.SimpleNamespace(EnvConfig=EnvConfig, reset=reset, step=step)
K, D = 8, 7


class ToGoal:
    """A chunk of steps of `gain` x (goal - p), the goal read from proprio[3:6]."""

    name, chunk_len, action_dim, needs_images, needs_wrist, image_size, action_mode = \
        "to_goal", K, D, True, False, 8, "delta"
    cache_key = ("to_goal", K, D)

    def __init__(self, gain: float = 0.1):
        self.gain = gain

    def bind(self, instructions):
        pass

    def batch_params(self, task, keys, backend):
        return jnp.float32(self.gain)

    def apply(self, gain, obs, ctx):
        from evla_jax.actions.ensemblers import ChunkPrediction

        p, goal = obs["proprio"][:, :3], obs["proprio"][:, 3:6]
        d = jnp.concatenate([gain * (goal - p), jnp.ones((p.shape[0], 4))], -1)
        disc = jnp.broadcast_to(d[:, None], (p.shape[0], K, D))
        return ChunkPrediction(cont=disc, disc=disc, confidence=jnp.full_like(disc, 0.9))


def main():
    """Two tasks of two suites through the rollout program; prints the compile counts (JSON)."""
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    from evla_jax import jax_cache
    from evla_jax.actions.registry import get_ensembler
    from evla_jax.evaluation import control, rollout
    from evla_jax.sim import tasks

    path = jax_cache.enable()  # EVLA_JAX_CACHE names the folder
    groups = [control.Group(get_ensembler("ar"), 4)]
    keys = jax.random.split(jax.random.key(0), 4)
    with jax_cache.CompileCounter() as c:
        out = []
        for name in ("real/pick_block_away", "ood_env/open_drawer"):
            t = dataclasses.replace(tasks.get_task(name), max_steps=18)
            r = rollout.run_batch_mjx(ToGoal(), groups, t, 0, keys, render_size=8, env=ENV)
            out.append(r.length.tolist())
    print(json.dumps({"cache_dir": path, "compiles": c.compiles, "hits": c.hits, "events": c.events,
                      "program_events": c.compiles_of("_rollout_program"), "lengths": out}))


if __name__ == "__main__":
    main()
