"""The scripted expert: parameterised trajectory primitives with randomised parameters and noise.

Primitives (paper Section III-D, "parameterized trajectory primitives"): reach above, descend,
close, lift, carry, place, release, retreat. Each episode draws its own hover / lift heights,
grasp depth, speed and action noise from a key, so demonstrations vary like the paper's.

`init(key, task, layout) -> ExpertState` and `act(task, es, qpos, q_cmd, layout) -> (action, es)`
are pure jnp on ONE environment (vmap for batches) and read only the physics configuration, the
last joint command and the layout: the MJX env and the MuJoCo C env call the same functions.
The task may be a Task or a TaskSpec (arrays): the primitives of every kind are computed and the
task's selected, so one compiled program serves every task.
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
# CLOSE_STEPS: the steps the arm holds still after the close command before the next primitive.
# The fingers close within one control step, so every held step after the first shows the same
# arm and scene as the one before it: a policy that sees one frame gets one observation labelled
# "stay" and then "lift", and learns to stay (docs/learning.md 2.9; the expert held 4 steps until
# version 2). 0: the lift starts on the step after the close command, from the first frame whose
# fingers are closed. The drawers keep one held step: pulling at once lost the handle in 3 of 16
# open_drawer episodes (32 of 32 with one), at the cost of one frame seen twice (the pull's first).
CLOSE_STEPS, DRAWER_CLOSE_STEPS, RELEASE_STEPS, STALL_STEPS = 0, 1, 3, 40
# Bumped whenever the expert's behaviour (and so its recorded labels) changes; collected datasets
# record it (recipes/pipeline.collect_record) so a run never trains on an older expert's episodes.
# 2: CLOSE_STEPS 4 -> 0 (drawers 1).
VERSION = 2
# per free body (FREE_BODIES order): the yaw period of its grasp (a cube looks the same every
# quarter turn), and whether it is round (any yaw grasps: keep the wrist still)
GRASP_PERIOD = np.array([np.pi / 2 if b in ("block", "block2", "d_cube") else np.pi for b in sim_model.FREE_BODIES],
                        np.float32)
ROUND = np.array([b in ("ball", "d_ball", "d_marble") for b in sim_model.FREE_BODIES])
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


def _is_drawer(sp):
    return (sp.kind == sim_tasks.DRAWER_OPEN) | (sp.kind == sim_tasks.DRAWER_CLOSE)


def _grasp_target(sp, es, qpos):
    """(grasp point [3], grasp yaw, open command) for the task's object or the drawer handle."""
    info = sim_model.scene_info()
    h = jnp.asarray(DRAWER_BODY_POS + HANDLE_OFFSET) + jnp.array([0.0, 1.0, 0.0]) * qpos[info.drawer_qadr]
    p, quat = sim_tasks.body_pose_idx(qpos, sp.obj)
    yaw = _wrap(_yaw_of(quat), jnp.asarray(GRASP_PERIOD)[sp.obj])
    yaw = jnp.where(jnp.asarray(ROUND)[sp.obj], 0.0, yaw)
    drawer = _is_drawer(sp)
    grasp = jnp.where(drawer, h + jnp.array([0.0, 0.0, 0.002]), p + jnp.array([0.0, 0.0, 1.0]) * es.grasp_dz)
    # fully open on the approach, drawers too: the LIBERO gripper transform training uses
    # (1 - clip(1 - 2g, 0, 1)) maps any command >= 0.5 to 1, so a half-open 0.5 would be TAUGHT
    # as fully open while the recorded fingers show half open, a state the taught action never
    # reproduces (docs/learning.md, section 2)
    return grasp, jnp.where(drawer, 0.0, yaw), jnp.float32(1.0)


def _place_target(sp, es, qpos, layout, grasp_p):
    """Where the eef goes down to when placing (pick_place / stack) or pulls/pushes to (drawer)."""
    info = sim_model.scene_info()
    y, q = jnp.array([0.0, 1.0, 0.0]), qpos[info.drawer_qadr]
    z_obj = sim_tasks.rest_z_idx(sp.obj)
    base = sim_tasks.body_pose_idx(qpos, sp.base)[0]
    stack_z = base[2] + sim_tasks.rest_z_idx(sp.base) + z_obj + es.grasp_dz + 0.006
    pick_z = z_obj + es.grasp_dz + 0.004
    return jnp.select(
        [sp.kind == sim_tasks.DRAWER_OPEN, sp.kind == sim_tasks.DRAWER_CLOSE, sp.kind == sim_tasks.STACK],
        [grasp_p + jnp.array([0.0, 0.072, 0.0]) - y * q, grasp_p - y * (q + 0.006),
         jnp.stack([base[0], base[1], stack_z])],
        jnp.stack([layout.target_xy[0], layout.target_xy[1], pick_z]))


def act(task, es: ExpertState, qpos, q_cmd, layout: sim_layout.Layout):
    """One expert action for one env (task: a Task or an unbatched TaskSpec) and the expert's next state."""
    sp = sim_tasks.spec(task)
    info = sim_model.scene_info()
    p_cmd, R_cmd = kinematics.fk(q_cmd)
    p_meas = kinematics.fk(qpos[jnp.asarray(info.arm_qadr)])[0]
    e_cmd = kinematics.mat_to_euler(R_cmd)
    grasp_p, yaw, g_open = _grasp_target(sp, es, qpos)
    drawer = _is_drawer(sp)
    phase = es.phase
    # the grasp point is tracked live until the gripper closes, then frozen in the carry targets
    place_p = _place_target(sp, es, qpos, layout, grasp_p)
    up = jnp.array([0.0, 0.0, 1.0])
    hover_p = grasp_p + up * es.hover
    lift_p = jnp.concatenate([p_cmd[:2], jnp.maximum(es.lift, p_cmd[2:])])
    carry_p = jnp.concatenate([place_p[:2], jnp.atleast_1d(es.lift)])
    retreat_p = jnp.concatenate([p_cmd[:2], jnp.atleast_1d(es.lift + 0.02)])
    lift_p = jnp.where(drawer, p_cmd, lift_p)  # drawers: pull / push at handle height, no lift
    carry_p = jnp.where(drawer, place_p, carry_p)
    targets = jnp.stack([hover_p, grasp_p, p_cmd, lift_p, carry_p, place_p, p_cmd, retreat_p])
    target = targets[phase]
    grip = jnp.where((phase >= CLOSE) & (phase < RELEASE), 0.0, g_open)
    err = target - p_cmd
    dist_cmd, dist_meas = jnp.linalg.norm(err), jnp.linalg.norm(target - p_meas)
    tol = jnp.where((phase == DESCEND) | (phase == PLACE), 0.004, 0.012)
    reached = (dist_cmd < tol) & (dist_meas < tol + 0.008)
    close_steps = jnp.where(drawer, DRAWER_CLOSE_STEPS, CLOSE_STEPS)
    timed = jnp.select([phase == CLOSE, phase == RELEASE], [es.phase_t >= close_steps, es.phase_t >= RELEASE_STEPS],
                       es.phase_t >= STALL_STEPS)
    advance = jnp.where((phase == CLOSE) | (phase == RELEASE), timed, reached | timed)
    nxt = jnp.where(advance, phase + 1, phase)
    # drawers: after closing on the handle, carry (pull/push) straight away, skip lift and place
    nxt = jnp.where(drawer & advance & (phase == CLOSE), CARRY, nxt)
    nxt = jnp.where(drawer & advance & (phase == CARRY), RELEASE, nxt)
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
