"""Batch rollouts in the arm's twin: one batch of envs under one policy and its ensembler groups.

  run_batch(backend, policy, groups, task, task_id, keys, ...) -> BatchResult
  rollout_program(policy, groups, cfg, ...) -> the one jitted MJX rollout; MAX_STEPS; task_spec
  episode_keys(seed, suite, task_index, episodes); resolve_suite(name); GENERALIZATION
Sweeps over cells, tasks and seeds are sweep.py's; `evaluate`, the one-call entry point train.py
uses, is in evaluation/__init__.py (above both, so this file imports neither).

Two paths share control.py's queue / mask / ensembler logic:
  cpu  MuJoCo C envs (sim.cpu_env, one thread per core) stepped in NumPy, the policy + control
       step jitted between env steps (XLA CPU runs MJX slowly and a vmapped mjx.step may hang at
       batch >= 128). On a GPU host the renderer and the policy run on the GPU: no per-task
       compile of physics, so it suits sweeps over many tasks.
  mjx  reset, then ONE jitted loop over control steps: policy, control step, mjx env step,
       for all N envs in lockstep (GPUs). ONE program per (policy layout, groups, env config,
       video rows): the task is a TaskSpec ARGUMENT (a batch may mix tasks and suites), the loop
       runs to the longest episode of any task (MAX_STEPS) with a done mask and stops once every
       env is done; episode keys, policy weights and AdaHorizon thresholds are arguments too, so
       new tasks, seeds, batches and thresholds reuse the executable (`rollout_program`; the
       evaluator, sweeps and the evidence harness all come through here). The persistent XLA
       cache (evla_jax/jax_cache.py, on by default on accelerators) keeps it across runs.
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


def _ctx(n: int, task_id, t):
    return {"task_id": jnp.broadcast_to(jnp.asarray(task_id, jnp.int32), (n,)), "t": jnp.asarray(t, jnp.int32),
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
# The scan bound of the one MJX program: the longest episode of any task of any suite. Every task
# runs through the same program (its TaskSpec is an argument); a batch stops early once every
# env's episode is done, so shorter tasks pay nothing for the bound.
MAX_STEPS = max(t.max_steps for s in sim_tasks.SUITES for t in sim_tasks.suite(s))


def scan_steps(spec) -> int:
    """The program's step bound for a TaskSpec: MAX_STEPS, or longer for a task longer than every suite's."""
    return max(MAX_STEPS, int(np.max(np.asarray(spec.max_steps))))


def task_spec(task, n: int):
    """The TaskSpec [n] of a Task (broadcast), a sequence of n Tasks (a mixed batch) or a TaskSpec."""
    if isinstance(task, (list, tuple)):
        if len(task) != n:
            raise ValueError(f"{len(task)} tasks for {n} envs: pass one task or one per env")
        return sim_tasks.stack_specs(task)
    return sim_tasks.batch_spec(task, n)


def rollout_program(policy, groups, cfg, video_rows: tuple = (), mjx_env=None, steps: int = MAX_STEPS):
    """The ONE jitted rollout for (policy layout, groups, cfg, video rows, env, step bound):
    run(params, keys, cs, task_id, spec) -> (success "N", steps "N", queries "N", logs "T N ...",
    frames "T+1 V H W 3" or None, idle "N" or None), T = `steps`. `spec` is the TaskSpec [N]
    (task_spec), `task_id` an int32 scalar or "N" (the policy's prompt rows): both are ARGUMENTS,
    so every task and every mix of tasks reuses the executable. A `lax.while_loop` over at most
    `steps` control steps stops once every env is done; the logs of steps not run stay zero (as
    those of envs that are done)."""
    if mjx_env is None:
        from evla_jax.sim import env as mjx_env
    video_rows = tuple(int(i) for i in video_rows)
    key = (_layout(policy, groups), cfg, video_rows, id(mjx_env), int(steps))
    if key in _MJX_PROGRAMS:
        return _MJX_PROGRAMS[key][1]
    rows = np.asarray(video_rows, np.int32)
    absolute = cfg.absolute
    T = int(steps)

    def control_part(params, task_id, state, obs, cs, t):
        n = cs.active.shape[0]
        return control.control_step(groups, policy.apply, params, cs, _obs(obs), _ctx(n, task_id, t),
                                    state.done, absolute)

    def one_step(params, task_id, spec, state, obs, cs, t):
        cs, action, log = control_part(params, task_id, state, obs, cs, t)
        frame = obs["image"][rows] if video_rows else None
        state, obs, _, _ = mjx_env.step(state, action, spec, cfg)
        return state, obs, cs, log, frame

    def _rollout_program(params, keys, cs, task_id, spec):
        state, obs = mjx_env.reset(keys, spec, cfg)
        log_shape = jax.eval_shape(lambda: control_part(params, task_id, state, obs, cs, jnp.int32(0)))[2]
        logs = jax.tree.map(lambda s: jnp.zeros((T,) + s.shape, s.dtype), log_shape)
        frames = jnp.zeros((T + 1,) + obs["image"][rows].shape, obs["image"].dtype) if video_rows else None

        def cond(carry):
            t, state = carry[0], carry[1]
            return (t < T) & ~jnp.all(state.done)

        def body(carry):
            t, state, obs, cs, logs, frames = carry
            state, obs_next, cs, log, frame = one_step(params, task_id, spec, state, obs, cs, t)
            logs = jax.tree.map(lambda b, x: jax.lax.dynamic_update_index_in_dim(b, x, t, 0), logs, log)
            if video_rows:
                frames = jax.lax.dynamic_update_index_in_dim(frames, frame, t, 0)
            return t + 1, state, obs_next, cs, logs, frames

        t, state, obs, cs, logs, frames = jax.lax.while_loop(
            cond, body, (jnp.int32(0), state, obs, cs, logs, frames))
        cs = control.mark_done(cs, state.done)
        if video_rows:
            frames = jax.lax.dynamic_update_index_in_dim(frames, obs["image"][rows], t, 0)
        return state.success, cs.steps, cs.queries, logs, frames, control.idle_ticks(cs)

    _MJX_PROGRAMS[key] = (policy, jax.jit(_rollout_program))  # the policy is kept alive with its program
    return _MJX_PROGRAMS[key][1]


def run_batch_mjx(policy, groups: Sequence[control.Group], task, task_id, keys,
                  render_size: int = 64, render: bool | None = None, video_rows: Sequence[int] = (),
                  env=None) -> BatchResult:
    """One batch of episodes through the one MJX rollout program (`rollout_program`); `task` a
    Task, a sequence of one Task per env, or a TaskSpec [N]; `task_id` an int or one per env.
    `env`: a module-like object with sim.env's reset / step / EnvConfig (default evla_jax.sim.env)."""
    if env is None:
        from evla_jax.sim import env
    mjx_env = env
    from evla_jax import jax_cache

    jax_cache.enable()  # on by default on accelerators (EVLA_JAX_CACHE decides first)
    n = control.num_envs(groups)
    if keys.shape[0] != n:
        raise ValueError(f"{keys.shape[0]} episode keys for {n} envs")
    render = policy.needs_images if render is None else render
    cfg = mjx_env.EnvConfig(image_size=render_size, wrist=policy.needs_wrist, render=render,
                            absolute=policy.action_mode == "absolute")
    video_rows = tuple(int(i) for i in video_rows) if render else ()
    spec = task_spec(task, n)
    params = policy.batch_params(task, keys, "mjx")
    cs = control.init_control(groups, policy.chunk_len, policy.action_dim)
    run = rollout_program(policy, groups, cfg, video_rows, mjx_env, scan_steps(spec))
    tid = jnp.broadcast_to(jnp.asarray(task_id, jnp.int32), (n,))  # one shape for one task or a mix
    success, steps, queries, logs, frames, idle = jax.device_get(run(params, keys, cs, tid, spec))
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
