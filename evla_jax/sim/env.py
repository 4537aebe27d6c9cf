"""Batched, jittable MJX environments of the arm's twin (the accelerator path).

API (everything the evaluator needs; `cfg` is static, hashable; `task` is data):

  from evla_jax.sim import env, tasks
  tasks.SUITES; tasks.suite("real") -> (Task, ...)      # .name .instruction .max_steps .suite
  cfg = env.EnvConfig(image_size=224, wrist=False, render=True, absolute=False)
  state, obs = env.reset(keys, task, cfg)                # keys [N] -> EnvState [N], obs [N]
  state, obs, done, success = env.step(state, action, task, cfg)   # action [N, 7]
    obs["image"] uint8 [N,H,W,3], obs["wrist_image"] (cfg.wrist), obs["proprio"] float32 [N,8]
    (eef xyz, eef ZYX euler, two fingers), obs["joint_state"] [N,7]; done / success bool [N], latched.
  Both are vmapped over N and jittable end to end; `lax.scan` over steps works. `task` is a Task
  (one for the batch), or a tasks.TaskSpec [N] (tasks.stack_specs: a batch may mix tasks); it is
  turned into arrays and kept in the state (`state.task`), so step / expert_act use the task the
  episode was reset with. Pass the TaskSpec as a jit ARGUMENT and one executable serves every task
  of every suite (`env.make(task, cfg)` does: its programs are cached per cfg, not per task); a
  Task closed over inside jit is a constant, and each task then compiles its own program.
  Action (7): [dx, dy, dz, droll, dpitch, dyaw, gripper] per control step (10 Hz), metres and
  radians, gripper 1 = open .. 0 = closed; cfg.absolute: [x, y, z, roll, pitch, yaw, gripper].
  The scripted expert: es = env.expert_init(keys, state, task); action, es = env.expert_act(es, state, task).
  The CPU twin with the same task logic and observations: evla_jax.sim.cpu_env.CpuEnv.

Physics: 25 substeps of 4 ms per control step (MJX; cfg.physics may change the solver iterations,
the substeps and the contact pairs, for benchmarks/gpu_sim_profile.py to measure each cut against the
expert's success and MuJoCo C); actions become joint targets through the
jittable damped-least-squares IK of kinematics.py. Rendering: render.py (analytic ray casting).
On XLA CPU a vmapped mjx.step can hang with jax 0.10 at batch >= 128: see sim/xla_cpu.py.
This file knows nothing of models or datasets.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from mujoco import mjx

from evla_jax.sim import expert as sim_expert, kinematics, layout as sim_layout
from evla_jax.sim import model as sim_model, render as sim_render, tasks as sim_tasks


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    image_size: int = 224
    wrist: bool = False
    render: bool = True
    absolute: bool = False
    render_chunk: int = 256  # envs rendered at once (ray casting holds [pixels, geoms] per env)
    # physics cuts to measure (benchmarks/gpu_sim_profile.py): ((name, value), ...) of
    # model.PHYSICS_OPTIONS, built by model.physics_model (cpu_env.CpuEnv(physics=...) the same)
    physics: tuple = ()

    def __post_init__(self):
        if self.render and not 8 <= self.image_size <= 512:
            raise ValueError(f"image_size={self.image_size}: use 8..512 (224 for the 7B model)")
        bad = {k for k, _ in self.physics} - set(PHYSICS_OPTIONS)
        if bad:
            raise ValueError(f"physics options {sorted(bad)}: use {PHYSICS_OPTIONS}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EnvState:
    """One env (batched along a leading axis by vmap): MJX data, last joint command [6],
    control step t, the episode's layout, latched done / success, the task as arrays."""

    data: mjx.Data
    q_cmd: jax.Array
    t: jax.Array
    layout: sim_layout.Layout
    done: jax.Array
    success: jax.Array
    task: sim_tasks.TaskSpec


PHYSICS_OPTIONS = sim_model.PHYSICS_OPTIONS
physics_model = sim_model.physics_model  # (MjModel, substeps) of a variant: the C twin builds the same


@functools.lru_cache(maxsize=None)
def mjx_model(physics: tuple = ()) -> mjx.Model:
    with jax.ensure_compile_time_eval():  # first use may be inside a trace: build concrete arrays
        return mjx.put_model(physics_model(physics)[0])


def _images(data: mjx.Data, layout: sim_layout.Layout, cfg: EnvConfig):
    mx = mjx_model(cfg.physics)
    qpos = data.qpos
    obs = {}
    if cfg.render:
        # geom poses of the CURRENT configuration (mjx.step leaves those of the step's start)
        mocap = data.mocap_pos.at[0].set(sim_layout.mover_pos(layout, data.time))
        d = mjx.kinematics(mx, data.replace(mocap_pos=mocap))
        look = layout.appearance
        obs["image"] = sim_render.render(mx, d.geom_xpos, d.geom_xmat, look, cfg.image_size, cfg.image_size)
        if cfg.wrist:
            p, R = kinematics.fk(qpos[jnp.asarray(sim_model.scene_info().arm_qadr)])
            obs["wrist_image"] = sim_render.render_wrist(mx, d.geom_xpos, d.geom_xmat, look, p, R,
                                                         cfg.image_size, cfg.image_size)
    return obs


def _observe(data: mjx.Data, layout: sim_layout.Layout, cfg: EnvConfig):
    """Observations of a batch of envs; images rendered `cfg.render_chunk` envs at a time."""
    obs = {"proprio": jax.vmap(kinematics.proprio)(data.qpos),
           "joint_state": jax.vmap(kinematics.joint_state)(data.qpos)}
    if cfg.render:
        chunk = min(data.qpos.shape[0], cfg.render_chunk)
        obs.update(jax.lax.map(lambda x: _images(x[0], x[1], cfg), (data, layout), batch_size=chunk))
    return obs


def reset_one(key, task, cfg: EnvConfig):
    """One env from its key and its (unbatched) TaskSpec or Task."""
    mx = mjx_model(cfg.physics)
    task = sim_tasks.spec(task)
    layout = sim_layout.sample_layout(key, task)
    data = mjx.make_data(mx)
    data = data.replace(qpos=layout.qpos0, mocap_pos=data.mocap_pos.at[0].set(sim_layout.mover_pos(layout, 0.0)))
    info = sim_model.scene_info()
    return EnvState(data=data, q_cmd=layout.qpos0[jnp.asarray(info.arm_qadr)], t=jnp.int32(0), layout=layout,
                    done=jnp.bool_(False), success=jnp.bool_(False), task=task)


def step_one(state: EnvState, action, cfg: EnvConfig):
    mx = mjx_model(cfg.physics)
    task = state.task
    q_new, ctrl = kinematics.controller(state.q_cmd, action, absolute=cfg.absolute)
    layout = state.layout

    def substep(d, _):
        d = d.replace(mocap_pos=d.mocap_pos.at[0].set(sim_layout.mover_pos(layout, d.time)))
        return mjx.step(mx, d), None

    data, _ = jax.lax.scan(substep, state.data.replace(ctrl=ctrl), None, length=physics_model(cfg.physics)[1])
    success = state.success | sim_tasks.success(task, layout.start_xy, data.qpos)
    t = state.t + 1
    done = state.done | success | (t >= task.max_steps)
    return dataclasses.replace(state, data=data, q_cmd=q_new, t=t, done=done, success=success)


def reset(keys, task, cfg: EnvConfig = EnvConfig()):
    """keys [N], task (a Task or a TaskSpec [N]) -> (EnvState [N], obs [N]); deterministic per key."""
    spec = sim_tasks.batch_spec(task, keys.shape[0])
    state = jax.vmap(lambda k, sp: reset_one(k, sp, cfg))(keys, spec)
    return state, _observe(state.data, state.layout, cfg)


def step(state: EnvState, action, task=None, cfg: EnvConfig = EnvConfig()):
    """(EnvState [N], action [N,7]) -> (EnvState, obs, done [N], success [N]). The task is the one
    the state was reset with (`state.task`); the `task` argument is accepted for the callers and unused."""
    del task
    state = jax.vmap(lambda s, a: step_one(s, a, cfg))(state, action)
    return state, _observe(state.data, state.layout, cfg), state.done, state.success


def expert_init(keys, state: EnvState, task=None):
    del task  # the state's own task
    return jax.vmap(lambda k, sp, lay: sim_expert.init(k, sp, lay))(keys, state.task, state.layout)


def expert_act(es, state: EnvState, task=None):
    """The scripted expert's action [N,7] for the current state (its own task), and its next state."""
    del task
    return jax.vmap(lambda e, sp, d, q, lay: sim_expert.act(sp, e, d.qpos, q, lay))(es, state.task, state.data,
                                                                                     state.q_cmd, state.layout)


@dataclasses.dataclass(frozen=True)
class Env:
    """Jitted batched reset/step for one task and cfg; the programs are shared by every task (and
    every mix of tasks) with the same cfg: the task travels as arrays."""

    task: object
    cfg: EnvConfig
    reset: object
    step: object
    expert_init: object
    expert_act: object


@functools.lru_cache(maxsize=None)
def programs(cfg: EnvConfig = EnvConfig()):
    """The jitted (reset(keys, spec), step(state, action), expert_init(keys, state),
    expert_act(es, state)) for one cfg; `spec` a tasks.TaskSpec (one task or [N])."""
    return (jax.jit(lambda keys, spec: reset(keys, spec, cfg)),
            jax.jit(lambda s, a: step(s, a, None, cfg)),
            jax.jit(lambda keys, s: expert_init(keys, s)),
            jax.jit(lambda es, s: expert_act(es, s)))


def make(task, cfg: EnvConfig = EnvConfig()) -> Env:
    """task: a Task, a sequence of Tasks (one per env: pass as many keys), or a TaskSpec."""
    spec = sim_tasks.stack_specs(task) if isinstance(task, (list, tuple)) else sim_tasks.spec(task)
    r, s, ei, ea = programs(cfg)
    return Env(task=task, cfg=cfg, reset=lambda keys: r(keys, spec), step=s, expert_init=ei, expert_act=ea)
