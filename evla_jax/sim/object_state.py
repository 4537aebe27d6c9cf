"""The manipulated object's position, as a training-only target (issue 39: the auxiliary loss).

`object_position(task, layout, qpos)` -> [6] float32: the position (m) of what the task acts on,
then where it should go, both in the arm's base frame (the "base" body of the MJCF; it sits at the
world origin unrotated today, and the transform is read from the model so a moved base stays right):
  - pick_place: the object's origin; its target is layout.target_xy at the object's rest height;
  - stack: the top object's origin; its target is the base object's origin raised by both rest
    heights (where the top object's origin rests once stacked);
  - drawer_open / drawer_close: the handle's centre (geom "handle", moving with the drawer joint);
    its target is the handle at the drawer's goal (tasks.DRAWER_OPEN_Q pulled out, or shut).
Pure jnp on one environment (vmap for batches), a function of the state at one step, so a value
recorded beside an image describes the state that image was rendered from (sim/collect.py records
it then; tests/sim/test_object_state.py checks it against MuJoCo's own data.xpos / geom_xpos).
It is a SIMULATOR fact: the collector stores it, training may regress on it; no policy input and
nothing at evaluation or export reads it. Nothing here steps physics or renders.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from evla_jax.sim import model as sim_model, tasks as sim_tasks

DIMS = 6  # object xyz, target xyz


@functools.lru_cache(maxsize=None)
def _frames():
    """(base position [3], base rotation [3,3], handle centre in the world at drawer q = 0 [3],
    the drawer joint's axis in the world [3]) read from the model at its reference pose."""
    m = sim_model.load_model()
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    base = m.body("base").id
    jid = m.joint("drawer").id
    axis = d.xmat[m.jnt_bodyid[jid]].reshape(3, 3) @ m.jnt_axis[jid]
    return (np.array(d.xpos[base], np.float32), np.array(d.xmat[base].reshape(3, 3), np.float32),
            np.array(d.geom_xpos[m.geom("handle").id], np.float32), np.array(axis, np.float32))


def to_base_frame(p_world):
    """World position(s) [..., 3] -> the arm's base frame."""
    pos, rot, _, _ = _frames()
    return (jnp.asarray(p_world) - jnp.asarray(pos)) @ jnp.asarray(rot)


def handle_position(q_drawer):
    """The handle's centre in the world at drawer opening q (m)."""
    _, _, h0, axis = _frames()
    return jnp.asarray(h0) + jnp.asarray(axis) * q_drawer


def object_position(task, layout, qpos):
    """[6] float32: the manipulated object's position then its target, base frame (module docstring).
    task: a Task or an unbatched TaskSpec; layout: the episode's sim.layout.Layout; qpos [nq]."""
    sp = sim_tasks.spec(task)
    info = sim_model.scene_info()
    obj = sim_tasks.body_pose_idx(qpos, sp.obj)[0]
    z_obj = sim_tasks.rest_z_idx(sp.obj)
    base = sim_tasks.body_pose_idx(qpos, sp.base)[0]
    pick, stack = sp.kind == sim_tasks.PICK_PLACE, sp.kind == sim_tasks.STACK
    drawer = ~(pick | stack)
    handle = handle_position(qpos[info.drawer_qadr])
    goal_q = jnp.where(sp.kind == sim_tasks.DRAWER_OPEN, sim_tasks.DRAWER_OPEN_Q, 0.0)
    pick_target = jnp.stack([layout.target_xy[0], layout.target_xy[1], z_obj])
    stack_target = base + jnp.array([0.0, 0.0, 1.0]) * (sim_tasks.rest_z_idx(sp.base) + z_obj)
    pos = jnp.where(drawer, handle, obj)
    target = jnp.where(drawer, handle_position(goal_q), jnp.where(stack, stack_target, pick_target))
    return to_base_frame(jnp.stack([pos, target])).reshape(DIMS).astype(jnp.float32)


@functools.lru_cache(maxsize=None)
def batched():
    """object_position over a batch (TaskSpec [N], Layout [N], qpos [N, nq]), jitted once."""
    return jax.jit(jax.vmap(object_position))
