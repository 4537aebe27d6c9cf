"""The scripted expert: parameterised trajectory primitives with randomised parameters and noise.

Primitives (paper Section III-D, "parameterized trajectory primitives"): reach above, descend,
close, lift, carry, place, release, retreat. Each episode draws its own hover / lift heights,
grasp depth, speed and action noise from a key, so demonstrations vary like the paper's.

`init(key, task, layout) -> ExpertState` and `act(task, es, qpos, q_cmd, layout) -> (action, es)`
are pure jnp on ONE environment (vmap for batches) and read only the physics configuration, the
last joint command and the layout: the MJX env and the MuJoCo C env call the same functions.
The action is the env's delta action (7): [dx, dy, dz, droll, dpitch, dyaw, gripper 1=open].
The expert knows nothing of images or models.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from evla_jax.sim import kinematics, layout as sim_layout, model as sim_model, tasks as sim_tasks

REACH_ABOVE, DESCEND, CLOSE, LIFT, CARRY, PLACE, RELEASE, RETREAT = range(8)
PHASES = ("reach_above", "descend", "close", "lift", "carry", "place", "release", "retreat")
CLOSE_STEPS, RELEASE_STEPS, STALL_STEPS = 4, 3, 40
HANDLE_OFFSET = np.array(sim_model.load_model().geom("handle").pos)  # handle centre in the drawer body
DRAWER_BODY_POS = np.array(sim_model.load_model().body("drawer").pos)  # drawer body at q = 0


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ExpertState:
    """phase / phase_t: current primitive and steps spent in it; the rest are per-episode parameters."""

    phase: jax.Array
    phase_t: jax.Array
    hover: jax.Array  # m above the grasp point for reach-above / retreat
    lift: jax.Array  # m above the board while carrying
    grasp_dz: jax.Array  # eef height above the object's centre at the grasp
    speed: jax.Array  # m per control step
    noise: jax.Array  # action noise std (m)
    key: jax.Array


def init(key, task: sim_tasks.Task, layout: sim_layout.Layout) -> ExpertState:
    del task, layout
    ks = jax.random.split(key, 6)
    u = lambda k, lo, hi: jax.random.uniform(k, (), minval=lo, maxval=hi)  # noqa: E731
    return ExpertState(phase=jnp.int32(0), phase_t=jnp.int32(0), hover=u(ks[0], 0.05, 0.08),
                       lift=u(ks[1], 0.07, 0.10), grasp_dz=u(ks[2], 0.006, 0.011), speed=u(ks[3], 0.015, 0.03),
                       noise=u(ks[4], 0.0, 0.0015), key=ks[5])


def _yaw_of(quat):
    w, x, y, z = quat[0], quat[1], quat[2], quat[3]
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _wrap(a, period):
    return (a + period / 2) % period - period / 2


def _grasp_target(task, es, qpos):
    """(grasp point [3], grasp yaw, open command) for the task's object or the drawer handle."""
    info = sim_model.scene_info()
    if task.kind in ("drawer_open", "drawer_close"):
        h = jnp.asarray(DRAWER_BODY_POS + HANDLE_OFFSET) + jnp.array([0.0, 1.0, 0.0]) * qpos[info.drawer_qadr]
        # fully open on the approach, as for objects: the LIBERO gripper transform training uses
        # (1 - clip(1 - 2g, 0, 1)) maps any command >= 0.5 to 1, so a half-open 0.5 would be
        # TAUGHT as fully open while the recorded fingers show half open: a state the taught
        # action never reproduces (docs/learning.md, section 1)
        return h + jnp.array([0.0, 0.0, 0.002]), jnp.float32(0.0), jnp.float32(1.0)
    a = info.free_qadr[task.obj]
    p = qpos[a:a + 3]
    period = np.pi / 2 if task.obj in ("block", "block2", "d_cube") else np.pi
    yaw = _wrap(_yaw_of(qpos[a + 3:a + 7]), period)
    if task.obj in ("ball", "d_ball", "d_marble"):  # round: any yaw grasps, keep the wrist still
        yaw = jnp.float32(0.0)
    return p + jnp.array([0.0, 0.0, 1.0]) * es.grasp_dz, yaw, jnp.float32(1.0)


def _place_target(task, es, qpos, layout, grasp_p):
    """Where the eef goes down to when placing (pick_place / stack) or pulls/pushes to (drawer)."""
    info = sim_model.scene_info()
    if task.kind == "drawer_open":
        return grasp_p + jnp.array([0.0, 0.072, 0.0]) - jnp.array([0.0, 1.0, 0.0]) * qpos[info.drawer_qadr]
    if task.kind == "drawer_close":
        return grasp_p - jnp.array([0.0, 1.0, 0.0]) * (qpos[info.drawer_qadr] + 0.006)
    if task.kind == "stack":
        b = info.free_qadr[task.base]
        base = qpos[b:b + 3]
        z = base[2] + info.rest_z[task.base] + info.rest_z[task.obj] + es.grasp_dz + 0.006
        return jnp.array([base[0], base[1], z])
    z = info.rest_z[task.obj] + es.grasp_dz + 0.004
    return jnp.array([layout.target_xy[0], layout.target_xy[1], z])


def act(task: sim_tasks.Task, es: ExpertState, qpos, q_cmd, layout: sim_layout.Layout):
    """One expert action for one env and the expert's next state."""
    info = sim_model.scene_info()
    p_cmd, R_cmd = kinematics.fk(q_cmd)
    p_meas = kinematics.fk(qpos[jnp.asarray(info.arm_qadr)])[0]
    e_cmd = kinematics.mat_to_euler(R_cmd)
    grasp_p, yaw, g_open = _grasp_target(task, es, qpos)
    drawer = task.kind in ("drawer_open", "drawer_close")
    phase = es.phase
    # the grasp point is tracked live until the gripper closes, then frozen in the carry targets
    place_p = _place_target(task, es, qpos, layout, grasp_p)
    up = jnp.array([0.0, 0.0, 1.0])
    hover_p = grasp_p + up * es.hover
    lift_p = jnp.concatenate([p_cmd[:2], jnp.maximum(es.lift, p_cmd[2:])])
    carry_p = jnp.concatenate([place_p[:2], jnp.atleast_1d(es.lift)])
    retreat_p = jnp.concatenate([p_cmd[:2], jnp.atleast_1d(es.lift + 0.02)])
    if drawer:  # drawers: pull / push at handle height, no lift
        lift_p, carry_p = p_cmd, place_p
    targets = jnp.stack([hover_p, grasp_p, p_cmd, lift_p, carry_p, place_p, p_cmd, retreat_p])
    target = targets[phase]
    grip = jnp.where((phase >= CLOSE) & (phase < RELEASE), 0.0, g_open)
    err = target - p_cmd
    dist_cmd, dist_meas = jnp.linalg.norm(err), jnp.linalg.norm(target - p_meas)
    tol = jnp.where((phase == DESCEND) | (phase == PLACE), 0.004, 0.012)
    reached = (dist_cmd < tol) & (dist_meas < tol + 0.008)
    timed = jnp.select([phase == CLOSE, phase == RELEASE], [es.phase_t >= CLOSE_STEPS, es.phase_t >= RELEASE_STEPS],
                       es.phase_t >= STALL_STEPS)
    advance = jnp.where((phase == CLOSE) | (phase == RELEASE), timed, reached | timed)
    nxt = jnp.where(advance, phase + 1, phase)
    if drawer:  # after closing on the handle: carry (pull/push) straight away, skip lift and place
        nxt = jnp.where(advance & (phase == CLOSE), CARRY, nxt)
        nxt = jnp.where(advance & (phase == CARRY), RELEASE, nxt)
    nxt = jnp.minimum(nxt, RETREAT)
    step = es.speed * jnp.where((phase == DESCEND) | (phase == PLACE), 0.6, 1.0)
    dp = err * jnp.minimum(1.0, step / (jnp.linalg.norm(err) + 1e-9))
    key, kn = jax.random.split(es.key)
    dp = dp + es.noise * jax.random.normal(kn, (3,)) * (phase != CLOSE) * (phase != RELEASE)
    rot = jnp.stack([-e_cmd[0], -e_cmd[1], _wrap(yaw - e_cmd[2], 2 * np.pi)])
    rot = jnp.where(phase <= DESCEND, rot, rot.at[2].set(0.0))  # hold yaw once grasped
    rot = jnp.clip(rot, -0.2, 0.2)
    action = jnp.concatenate([dp, rot, jnp.atleast_1d(grip)]).astype(jnp.float32)
    new = dataclasses.replace(es, phase=nxt.astype(jnp.int32),
                              phase_t=jnp.where(nxt != phase, 0, es.phase_t + 1).astype(jnp.int32), key=key)
    return action, new
