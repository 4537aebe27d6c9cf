"""Batch rollouts in the arm's twin: one batch of envs under one policy and its ensembler groups.

  run_batch(backend, policy, groups, task, task_id, keys, ...) -> BatchResult
  episode_keys(seed, suite, task_index, episodes); resolve_suite(name); GENERALIZATION
Sweeps over cells, tasks and seeds are sweep.py's; `evaluate`, the one-call entry point train.py
uses, is in evaluation/__init__.py (above both, so this file imports neither).

Two paths share control.py's queue / mask / ensembler logic:
  cpu  MuJoCo C envs (sim.cpu_env, one thread per core) stepped in NumPy, the policy + control
       step jitted between env steps (XLA CPU runs MJX slowly and a vmapped mjx.step may hang at
       batch >= 128). On a GPU host the renderer and the policy run on the GPU: no per-task
       compile of physics, so it suits sweeps over many tasks.
  mjx  reset, then ONE jitted `lax.scan` over control steps: policy, control step, mjx env step,
       for all N envs in lockstep (GPUs). Compiles once per (task, batch layout); the episode
       keys, policy weights and AdaHorizon thresholds are arguments, so new seeds, new batches
       and new thresholds reuse the program.
Each env runs one episode per batch; an episode ends at success or at its task's max_steps
(as LIBERO's per-suite limits) and stops counting; results are per env.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from evla_jax.evaluation import control
from evla_jax.sim import tasks as sim_tasks

SUITE_ALIASES = {"in_distribution": "real", "ood_tasks": "ood_tasks", "ood_environments": "ood_env",
                 "ood_env": "ood_env", "static_distractors": "static_distractors",
                 "dynamic_distractors": "dynamic_distractor", "dynamic_distractor": "dynamic_distractor",
                 "real": "real"}
# paper Table III, in its order
GENERALIZATION = ("in_distribution", "ood_tasks", "ood_environments", "static_distractors", "dynamic_distractors")


def resolve_suite(name: str) -> str:
    if name not in SUITE_ALIASES:
        raise ValueError(f"suite {name!r}: use one of {sorted(SUITE_ALIASES)}")
    return SUITE_ALIASES[name]


def episode_keys(seed: int, suite: str, task_index: int, episodes) -> jax.Array:
    """Key of each episode id: the same (seed, suite, task, episode) gives the same layout under
    every ensembler and threshold, so cells are compared on the same episodes."""
    base = jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), sim_tasks.SUITES.index(suite)), task_index)
    return jax.vmap(lambda e: jax.random.fold_in(base, e))(jnp.asarray(episodes, jnp.uint32))


@dataclasses.dataclass
class BatchResult:
    """Per env: success "N" bool, length "N" (actions executed), queries "N"; per step:
    query "T N", horizon "T N", mad "T N K"; frames "T+1 V H W 3" of the `video_rows` envs (or None);
    idle "N" active ticks with no new target, for groups with a modelled latency (None otherwise;
    with one, length counts active ticks, holds included: control.py)."""

    success: np.ndarray
    length: np.ndarray
    queries: np.ndarray
    query: np.ndarray
    horizon: np.ndarray
    mad: np.ndarray
    frames: np.ndarray | None = None
    idle: np.ndarray | None = None


def _idle(cs):
    idle = control.idle_ticks(cs)
    return None if idle is None else np.asarray(idle)


def _ctx(n: int, task_id: int, t):
    return {"task_id": jnp.full((n,), task_id, jnp.int32), "t": jnp.asarray(t, jnp.int32),
            "env": jnp.arange(n, dtype=jnp.int32)}


def _obs(o: dict) -> dict:
    return {"image": o.get("image"), "wrist_image": o.get("wrist_image"), "proprio": o["proprio"]}


_CPU_STEPS: dict = {}


def _layout(policy, groups) -> tuple:
    """What a compiled program depends on: the policy's code and sizes, each group's ensembler
    configuration and size (weights, keys and thresholds are arguments)."""
    return (program_key(policy),) + tuple((g.ensembler.name, g.ensembler.config, g.size) for g in groups)


def program_key(policy):
    return getattr(policy, "cache_key", None) or id(policy)


def _cpu_step(policy, groups, absolute: bool):
    key = (_layout(policy, groups), absolute)
    if key not in _CPU_STEPS:
        def step(params, cs, obs, task_id, t, done):
            n = cs.active.shape[0]
            return control.control_step(groups, policy.apply, params, cs, obs, _ctx(n, task_id, t), done, absolute)

        _CPU_STEPS[key] = (policy, jax.jit(step))  # the policy is kept alive with its program
    return _CPU_STEPS[key][1]


def run_batch_cpu(policy, groups: Sequence[control.Group], task: sim_tasks.Task, task_id: int, keys,
                  render_size: int = 64, render: bool | None = None, video_rows: Sequence[int] = ()
                  ) -> BatchResult:
    """One batch of episodes (one per env, N = sum of group sizes) on MuJoCo C."""
    from evla_jax.sim import cpu_env

    n = control.num_envs(groups)
    if keys.shape[0] != n:
        raise ValueError(f"{keys.shape[0]} episode keys for {n} envs")
    render = policy.needs_images if render is None else render
    absolute = policy.action_mode == "absolute"
    rows = np.asarray(video_rows, int)
    # MuJoCo C threads: all cores (a GPU host has many; rendering and the policy run on the device)
    env = cpu_env.CpuEnv(task, n, image_size=render_size, wrist=policy.needs_wrist, render=render,
                         absolute=absolute, nthread=max(1, min(os.cpu_count() or 1, n)))
    try:
        params = policy.batch_params(task, keys, "cpu")
        obs = env.reset(keys)
        step = _cpu_step(policy, groups, absolute)
        # Committed to the device, as the step's outputs are: restored weights are committed, and
        # a first call with an uncommitted state would compile the whole step a second time.
        cs = jax.device_put(control.init_control(groups, policy.chunk_len, policy.action_dim), jax.devices()[0])
        done = np.zeros(n, bool)
        logs, frames = [], []
        for t in range(task.max_steps):
            if render and video_rows:
                frames.append(obs["image"][rows])
            cs, action, log = step(params, cs, _obs(obs), task_id, t, done)
            obs, done, _ = env.step(np.asarray(action))
            logs.append(jax.device_get(log))
            if done.all():
                break
        if render and video_rows:
            frames.append(obs["image"][rows])
        cs = control.mark_done(cs, done)
        stack = lambda k: np.stack([lg[k] for lg in logs])
        return BatchResult(success=env.success.copy(), length=np.asarray(cs.steps), queries=np.asarray(cs.queries),
                           query=stack("query"), horizon=stack("horizon"), mad=stack("mad"),
                           frames=np.stack(frames) if frames else None, idle=_idle(cs))
    finally:
        env.close()


_MJX_PROGRAMS: dict = {}


def _mjx_program(policy, groups, task, cfg, video_rows: tuple, mjx_env):
    key = (_layout(policy, groups), task, cfg, video_rows, id(mjx_env))
    rows = np.asarray(video_rows, np.int32)
    if key in _MJX_PROGRAMS:
        return _MJX_PROGRAMS[key][1]
    absolute = cfg.absolute

    def run(params, keys, cs, task_id):
        n = keys.shape[0]
        state, obs = mjx_env.reset(keys, task, cfg)

        def body(carry, t):
            state, obs, cs = carry
            cs, action, log = control.control_step(groups, policy.apply, params, cs, _obs(obs),
                                                   _ctx(n, task_id, t), state.done, absolute)
            frame = obs["image"][rows] if video_rows else None
            state, obs, _, _ = mjx_env.step(state, action, task, cfg)
            return (state, obs, cs), (log, frame)

        (state, obs, cs), (logs, frames) = jax.lax.scan(body, (state, obs, cs), jnp.arange(task.max_steps))
        cs = control.mark_done(cs, state.done)
        if video_rows:
            frames = jnp.concatenate([frames, obs["image"][rows][None]])
        return state.success, cs.steps, cs.queries, logs, frames, control.idle_ticks(cs)

    _MJX_PROGRAMS[key] = (policy, jax.jit(run))
    return _MJX_PROGRAMS[key][1]


def run_batch_mjx(policy, groups: Sequence[control.Group], task: sim_tasks.Task, task_id: int, keys,
                  render_size: int = 64, render: bool | None = None, video_rows: Sequence[int] = (),
                  env=None) -> BatchResult:
    """One batch of episodes as one jitted lax.scan over control steps on the MJX env (`env`: a
    module-like object with sim.env's reset / step / EnvConfig; default evla_jax.sim.env)."""
    if env is None:
        from evla_jax.sim import env
    mjx_env = env

    n = control.num_envs(groups)
    if keys.shape[0] != n:
        raise ValueError(f"{keys.shape[0]} episode keys for {n} envs")
    render = policy.needs_images if render is None else render
    cfg = mjx_env.EnvConfig(image_size=render_size, wrist=policy.needs_wrist, render=render,
                            absolute=policy.action_mode == "absolute")
    video_rows = tuple(int(i) for i in video_rows) if render else ()
    params = policy.batch_params(task, keys, "mjx")
    cs = control.init_control(groups, policy.chunk_len, policy.action_dim)
    run = _mjx_program(policy, groups, task, cfg, video_rows, mjx_env)
    success, steps, queries, logs, frames, idle = jax.device_get(run(params, keys, cs, jnp.int32(task_id)))
    T = int(max(1, steps.max()))  # drop the lockstep tail after the last episode ended
    return BatchResult(success=np.asarray(success), length=np.asarray(steps), queries=np.asarray(queries),
                       query=logs["query"][:T], horizon=logs["horizon"][:T], mad=logs["mad"][:T],
                       frames=None if frames is None else np.asarray(frames)[:T + 1],
                       idle=None if idle is None else np.asarray(idle))


def default_backend() -> str:
    return "cpu" if jax.default_backend() == "cpu" else "mjx"


def run_batch(backend: str, *args, **kw) -> BatchResult:
    if backend == "auto":
        backend = default_backend()
    if backend == "cpu":
        return run_batch_cpu(*args, **kw)
    if backend == "mjx":
        return run_batch_mjx(*args, **kw)
    raise ValueError(f"backend {backend!r}: use 'cpu' (MuJoCo C), 'mjx' (one jitted scan) or 'auto'")
