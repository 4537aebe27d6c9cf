"""Per-episode randomness of a task: where things start, how the scene looks, how the mover moves.

`sample_layout(key, task)` is pure jnp and jittable; the task (a Task, or a TaskSpec of arrays) is
data, not program structure: every kind's layout is drawn and the task's selected, so one compiled
program serves every task. Both the MJX env and the MuJoCo C env draw their episodes from it, so
one key gives the same episode on both paths.
The appearance part only feeds the renderer; physics never sees colours, light or the camera.
Nothing here steps physics.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from evla_jax.sim import kinematics, model as sim_model, tasks as sim_tasks

HOME_POSE = (0.20, 0.0, 0.15)  # top-down, yaw 0
OBJ_X, OBJ_Y = (0.16, 0.22), (-0.06, 0.06)
MOVER_PARK = (2.5, 1.0, -0.5)
# candidate clutter spots on the board (a 6 cm grid), filtered per episode
_GX, _GY = np.meshgrid(np.arange(0.12, 0.37, 0.06), np.arange(-0.30, 0.31, 0.06), indexing="ij")
GRID = np.stack([_GX.ravel(), _GY.ravel()], -1).astype(np.float32)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Appearance:
    """Renderer inputs. geom_rgb [G,3]; light_dir [3] (towards the light); light/ambient scalars;
    texture: checker amplitude on the board and table (0 = plain) and its period (m);
    cam_pos [3], cam_mat [3,3] (columns: camera x, y, z axes in world, MuJoCo's convention)."""

    geom_rgb: jax.Array
    light_dir: jax.Array
    light: jax.Array
    ambient: jax.Array
    texture: jax.Array
    texture_period: jax.Array
    cam_pos: jax.Array
    cam_mat: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Layout:
    """qpos0 [nq] the initial configuration; start_xy [2] the manipulated object's start;
    target_xy [2] where the expert puts it (pick_place) or the base (stack);
    mover_* the dynamic distractor's sweep: pos(t) = center + amp * sin(2 pi freq t + phase)."""

    qpos0: jax.Array
    start_xy: jax.Array
    target_xy: jax.Array
    mover_center: jax.Array
    mover_amp: jax.Array
    mover_freq: jax.Array
    mover_phase: jax.Array
    appearance: Appearance


@functools.lru_cache(maxsize=None)
def home_joints() -> np.ndarray:
    """Arm joints of the home pose (IK from a bent elbow-up guess)."""
    with jax.ensure_compile_time_eval():
        q0 = jnp.array([0.0, 0.3, 1.4, 0.0, 1.4, 0.0])
        q = kinematics.ik(jnp.asarray(HOME_POSE), jnp.eye(3), q0, iters=50)
        return np.asarray(q)


def default_appearance() -> Appearance:
    """The in-distribution look: the MJCF's colours, its light and its camera."""
    return Appearance(**{k: jnp.asarray(v) for k, v in _default_appearance_np().items()})


@functools.lru_cache(maxsize=None)
def _default_appearance_np():
    m = sim_model.load_model()
    cam = m.camera("phone")
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, cam.quat)
    light = -np.asarray(m.light_dir[0]) / np.linalg.norm(m.light_dir[0])
    f = lambda x: np.asarray(x, np.float32)  # noqa: E731
    return dict(
        geom_rgb=f(m.geom_rgba[:, :3]), light_dir=f(light), light=f(0.65), ambient=f(0.4),
        texture=f(0.0), texture_period=f(0.05), cam_pos=f(cam.pos), cam_mat=f(R.reshape(3, 3)),
    )


def _yaw_quat(yaw):
    return jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])


def _place(qpos, body, xy, yaw):
    """Put a free body (a name, or its index in FREE_BODIES, possibly traced) upright at xy, yawed."""
    idx = sim_model.FREE_BODIES.index(body) if isinstance(body, str) else body
    a = jnp.asarray(sim_tasks.body_tables()["qadr"])[idx]
    z = sim_tasks.rest_z_idx(idx) + 0.0005
    pose = jnp.concatenate([jnp.stack([xy[0], xy[1], z]), _yaw_quat(yaw)])
    return jax.lax.dynamic_update_slice(qpos, pose.astype(qpos.dtype), (a,))


def _rot_small(k, scale):
    return kinematics.euler_to_mat(jax.random.uniform(k, (3,), minval=-scale, maxval=scale))


def _random_appearance(key) -> Appearance:
    base = default_appearance()
    info = sim_model.scene_info()
    ks = jax.random.split(key, 8)
    rgb = base.geom_rgb * jax.random.uniform(ks[0], (info.ngeom, 1), minval=0.75, maxval=1.2)
    surf = jnp.asarray([info.geom_ids[g] for g in ("board", "table", "floor", "cabinet")])
    rgb = rgb.at[surf].set(jax.random.uniform(ks[1], (4, 3), minval=0.15, maxval=0.95))
    d = base.light_dir + jax.random.uniform(ks[2], (3,), minval=-0.5, maxval=0.5)
    d = d.at[2].set(jnp.abs(d[2]) + 0.3)
    return Appearance(
        geom_rgb=jnp.clip(rgb, 0.0, 1.0), light_dir=d / jnp.linalg.norm(d),
        light=jax.random.uniform(ks[3], (), minval=0.35, maxval=0.9),
        ambient=jax.random.uniform(ks[4], (), minval=0.2, maxval=0.55),
        texture=jax.random.uniform(ks[5], (), minval=0.0, maxval=0.35),
        texture_period=jax.random.uniform(ks[6], (), minval=0.03, maxval=0.1),
        cam_pos=base.cam_pos + jax.random.uniform(ks[7], (3,), minval=-0.03, maxval=0.03),
        cam_mat=_rot_small(jax.random.fold_in(ks[7], 1), 0.04) @ base.cam_mat,
    )


# The training randomization (tasks.APPEARANCE_TRAIN, _TRAIN_HALF): ranges disjoint from
# _random_appearance's (the ood_env suite), so that suite stays unseen. Each parameter is drawn from
# the band just outside ood_env's range (the ranges below; tests/sim/test_appearance.py checks them
# against TRAIN_RANGES / OOD_RANGES), except a surface colour, which has at least one channel
# outside ood_env's [0.15, 0.95] (ood_env draws all three inside it). The light's direction and
# the surfaces' checker period are not randomized in training (kept at the default).
OOD_RANGES = dict(geom_scale=(0.75, 1.2), surface_channel=(0.15, 0.95), light=(0.35, 0.9),
                  ambient=(0.2, 0.55), texture=(0.0, 0.35), cam_offset=(-0.03, 0.03), cam_rot=(-0.04, 0.04))
TRAIN_RANGES = dict(geom_scale=((0.55, 0.75), (1.2, 1.45)), surface_channel=((0.0, 0.15), (0.95, 1.0)),
                    light=((0.2, 0.35), (0.9, 1.05)), ambient=((0.1, 0.2), (0.55, 0.7)),
                    texture=((0.35, 0.5),), cam_offset=((-0.05, -0.03), (0.03, 0.05)),
                    cam_rot=((-0.07, -0.04), (0.04, 0.07)))


def _two_bands(key, bands, shape=()):
    """A draw uniform over the union of two equally wide bands ((lo, hi), (lo2, hi2))."""
    (a, b), (c, d) = bands
    ku, kb = jax.random.split(key)
    u = jax.random.uniform(ku, shape)
    return jnp.where(jax.random.bernoulli(kb, 0.5, shape), a + u * (b - a), c + u * (d - c))


def _outside_box(key, bands, n, extent):
    """A point [n] of the cube [-extent, extent]^n with one coordinate (a random one) moved into
    `bands` (beyond the cube): outside ood_env's cube whatever the other coordinates are."""
    k1, k2, k3 = jax.random.split(key, 3)
    inside = jax.random.uniform(k1, (n,), minval=-extent, maxval=extent)
    axis = jax.random.randint(k2, (), 0, n)
    return jnp.where(jnp.arange(n) == axis, _two_bands(k3, bands, (n,)), inside)


def _train_appearance(key) -> Appearance:
    """One look from the training randomization (TRAIN_RANGES; disjoint from ood_env's)."""
    base = default_appearance()
    info = sim_model.scene_info()
    ks = jax.random.split(key, 8)
    tr = TRAIN_RANGES
    rgb = base.geom_rgb * _two_bands(ks[0], tr["geom_scale"], (info.ngeom, 1))
    surf = jnp.asarray([info.geom_ids[g] for g in ("board", "table", "floor", "cabinet")])
    ch = jax.random.uniform(ks[1], (4, 3))
    axis = jax.random.randint(jax.random.fold_in(ks[1], 1), (4, 1), 0, 3)
    far = _two_bands(jax.random.fold_in(ks[1], 2), tr["surface_channel"], (4, 3))
    rgb = rgb.at[surf].set(jnp.where(jnp.arange(3)[None] == axis, far, ch))
    textured = jax.random.bernoulli(ks[5], 0.5)
    lo, hi = tr["texture"][0]
    return Appearance(
        geom_rgb=jnp.clip(rgb, 0.0, 1.0), light_dir=base.light_dir,
        light=_two_bands(ks[3], tr["light"]), ambient=_two_bands(ks[4], tr["ambient"]),
        texture=jnp.where(textured, jax.random.uniform(ks[6], (), minval=lo, maxval=hi), 0.0),
        texture_period=base.texture_period,
        cam_pos=base.cam_pos + _outside_box(ks[7], tr["cam_offset"], 3, OOD_RANGES["cam_offset"][1]),
        cam_mat=kinematics.euler_to_mat(_outside_box(ks[2], tr["cam_rot"], 3, OOD_RANGES["cam_rot"][1]))
        @ base.cam_mat,
    )


def _look(key, mode) -> Appearance:
    """The episode's look for appearance `mode` (tasks.APPEARANCE_MODES): the default, ood_env's
    randomization (drawn from `key` itself, as before the training modes existed), or the training
    randomization (always, or for half the episodes)."""
    train = jnp.where(mode == sim_tasks.APPEARANCE_TRAIN, True,
                      (mode == sim_tasks.APPEARANCE_TRAIN_HALF) & jax.random.bernoulli(jax.random.fold_in(key, 3)))
    pick = lambda o, t, d: jnp.where(mode == sim_tasks.APPEARANCE_OOD, o, jnp.where(train, t, d))  # noqa: E731
    return jax.tree.map(pick, _random_appearance(key), _train_appearance(jax.random.fold_in(key, 2)),
                        default_appearance())


def _clutter(key, qpos, drawer, keep_out):
    """Place all distractors on free grid spots: away from `keep_out` points [K,2] and the base."""
    grid = jnp.asarray(GRID)
    d_keep = jnp.min(jnp.linalg.norm(grid[:, None] - keep_out[None], axis=-1), axis=1)
    ok = (d_keep > 0.075) & (jnp.linalg.norm(grid, axis=1) > 0.13)
    cab = (grid[:, 0] > 0.13) & (grid[:, 0] < 0.31) & (grid[:, 1] < -0.15)
    cab = cab | (drawer & (grid[:, 0] > 0.13) & (grid[:, 0] < 0.31) & (grid[:, 1] < -0.05))
    ok = ok & ~cab
    k1, k2, k3 = jax.random.split(key, 3)
    order = jnp.argsort(jnp.where(ok, jax.random.uniform(k1, (grid.shape[0],)), 2.0))
    jit = jax.random.uniform(k2, (len(sim_model.DISTRACTORS), 2), minval=-0.012, maxval=0.012)
    yaws = jax.random.uniform(k3, (len(sim_model.DISTRACTORS),), minval=-np.pi, maxval=np.pi)
    for i, b in enumerate(sim_model.DISTRACTORS):
        qpos = _place(qpos, b, grid[order[i]] + jit[i], yaws[i])
    return qpos


def sample_layout(key, task) -> Layout:
    """One episode's layout of `task` (a Task or an unbatched TaskSpec) from `key` (deterministic per key)."""
    sp = sim_tasks.spec(task)
    info = sim_model.scene_info()
    ks = jax.random.split(key, 10)
    qpos = jnp.asarray(sim_model.parked_qpos(), jnp.float32)
    arm = jnp.asarray(home_joints()) + jax.random.uniform(ks[0], (6,), minval=-0.03, maxval=0.03)
    qpos = qpos.at[jnp.asarray(info.arm_qadr)].set(arm)
    qpos = qpos.at[jnp.asarray(info.finger_qadr)].set(sim_model.FINGER_OPEN)
    lo, hi = jnp.array([OBJ_X[0], OBJ_Y[0]]), jnp.array([OBJ_X[1], OBJ_Y[1]])
    pick, stack = sp.kind == sim_tasks.PICK_PLACE, sp.kind == sim_tasks.STACK
    drawer = ~(pick | stack)
    yaw = jax.random.uniform(ks[2], (), minval=-np.pi / 4, maxval=np.pi / 4)
    # pick_place: the object anywhere in the pick area, the target PLACE_DISTANCE along the direction
    p_start = jax.random.uniform(ks[1], (2,), minval=lo, maxval=hi)
    p_target = p_start + sim_tasks.PLACE_DISTANCE * sp.direction
    # stack: the object and the base on either side of the centre line
    side = jnp.where(jax.random.bernoulli(ks[4]), 1.0, -1.0)
    jit = jax.random.uniform(ks[5], (2, 2), minval=-0.012, maxval=0.012)
    s_start = jnp.array([0.19, 0.06]) * jnp.array([1.0, side]) + jit[0]
    s_target = jnp.array([0.19, -0.06]) * jnp.array([1.0, side]) + jit[1]
    start = jnp.where(pick, p_start, jnp.where(stack, s_start, 0.0))
    target = jnp.where(pick, p_target, jnp.where(stack, s_target, 0.0))
    qpos = jnp.where(drawer, qpos, _place(qpos, sp.obj, start, yaw))
    base_yaw = jax.random.uniform(ks[6], (), minval=-0.3, maxval=0.3)
    qpos = jnp.where(stack, _place(qpos, sp.base, target, base_yaw), qpos)
    keep = jnp.where(drawer, 0.0, jnp.stack([start, target, (start + target) / 2]))
    u = jax.random.uniform(ks[3], ())  # the drawer: nearly shut, or open 5.5-7.5 cm to close
    drawer_q = jnp.where(sp.kind == sim_tasks.DRAWER_CLOSE, 0.055 + 0.02 * u, 0.005 * u)
    qpos = qpos.at[info.drawer_qadr].set(drawer_q)
    qpos = jnp.where(sp.distractors == 1, _clutter(ks[7], qpos, drawer, keep), qpos)
    km = jax.random.split(ks[8], 4)
    dyn = sp.distractors == 2
    center = jnp.where(dyn, jnp.array([jax.random.uniform(km[0], minval=0.30, maxval=0.42), 0.0,
                                       jax.random.uniform(km[1], minval=0.10, maxval=0.20)]), jnp.asarray(MOVER_PARK))
    amp = jnp.where(dyn, jnp.array([0.04, 0.32, 0.03]), 0.0)
    freq = jnp.where(dyn, jax.random.uniform(km[2], minval=0.12, maxval=0.3), 0.0)
    phase = jnp.where(dyn, jax.random.uniform(km[3], minval=0.0, maxval=2 * np.pi), 0.0)
    look = _look(ks[9], sp.appearance)
    return Layout(qpos0=qpos, start_xy=start, target_xy=target, mover_center=center, mover_amp=amp,
                  mover_freq=jnp.float32(freq), mover_phase=jnp.float32(phase), appearance=look)


def mover_pos(layout: Layout, t):
    """The dynamic distractor's position at time t (s)."""
    return layout.mover_center + layout.mover_amp * jnp.sin(2 * np.pi * layout.mover_freq * t + layout.mover_phase)
