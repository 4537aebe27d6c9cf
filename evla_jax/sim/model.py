"""The arm's MJCF loaded once, and the names, addresses and constants the rest of sim/ uses.

Everything here is read from `assets/scene.xml`, so the physics (MuJoCo C and MJX), the
kinematics, the renderer and the task logic agree on one model. This file only loads and
indexes, and builds the physics variants (`physics_model`: solver iterations, substeps, contact
pairs; a copy of the model, the same for MJX and MuJoCo C); it holds no task logic and no stepping.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import os
from typing import Dict, Tuple

import mujoco
import numpy as np

ASSET_DIR = os.path.join(os.path.dirname(__file__), "assets")
SCENE_XML = os.path.join(ASSET_DIR, "scene.xml")

ARM_JOINTS = ("j1", "j2", "j3", "j4", "j5", "j6")
ARM_BODIES = ("link1", "link2", "link3", "link4", "link5", "hand")
FINGER_JOINTS = ("finger_l", "finger_r")
OBJECTS = ("block", "ball", "rock", "block2")
DISTRACTORS = ("d_cube", "d_ball", "d_capsule", "d_tile", "d_marble")
FREE_BODIES = OBJECTS + DISTRACTORS
FINGER_OPEN = 0.035  # m per finger: 1 = open in the gripper command maps here
PARK_X = 2.5  # parked bodies rest on the floor behind the camera
FLOOR_Z = -0.75

# Control: 10 Hz, 25 physics substeps of 4 ms.
CONTROL_HZ = 10.0
# Hobby-servo limits: 0.7 m/s at the tip (paper), about 1.5 rad/s at the joints for a 0.46 m arm.
MAX_TIP_SPEED = 0.7
MAX_JOINT_SPEED = 1.5


@functools.lru_cache(maxsize=None)
def load_model() -> mujoco.MjModel:
    """The scene's MjModel (cached; callers must not mutate it: copy it first)."""
    return mujoco.MjModel.from_xml_path(SCENE_XML)


@dataclasses.dataclass(frozen=True)
class SceneInfo:
    """Addresses into qpos/ctrl/geoms and the arm's kinematic chain, all read from the model."""

    nq: int
    nv: int
    nu: int
    ngeom: int
    substeps: int
    arm_qadr: Tuple[int, ...]
    finger_qadr: Tuple[int, ...]
    drawer_qadr: int
    free_qadr: Dict[str, int]  # body name -> qpos address of its free joint (7 numbers)
    free_vadr: Dict[str, int]
    rest_z: Dict[str, float]  # height of the body origin when resting upright on the board
    footprint: Dict[str, float]  # radius of the body's footprint on the board
    geom_ids: Dict[str, int]
    mocap_id: int
    joint_range: np.ndarray  # [6, 2] arm joint limits
    # chain: for each arm body its (pos [3], quat [4]) in the parent, its joint axis [3]
    chain_pos: np.ndarray
    chain_quat: np.ndarray
    chain_axis: np.ndarray
    eef_pos: np.ndarray  # eef site in the hand body
    eef_quat: np.ndarray

    @property
    def control_dt(self) -> float:
        return 1.0 / CONTROL_HZ


def _geom_rest_z(m: mujoco.MjModel, gid: int) -> Tuple[float, float]:
    """(-lowest z, footprint radius) of a geom in its body frame (body upright)."""
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, m.geom_quat[gid])
    R = R.reshape(3, 3)
    p = m.geom_pos[gid]
    t, s = m.geom_type[gid], m.geom_size[gid]
    if t == mujoco.mjtGeom.mjGEOM_BOX:
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * s
        pts = corners @ R.T + p
    elif t == mujoco.mjtGeom.mjGEOM_SPHERE:
        return float(s[0] - p[2]), float(s[0])
    elif t == mujoco.mjtGeom.mjGEOM_CAPSULE:
        ends = np.array([[0, 0, -s[1]], [0, 0, s[1]]]) @ R.T + p
        return float(s[0] - ends[:, 2].min()), float(s[0] + s[1])
    elif t == mujoco.mjtGeom.mjGEOM_MESH:
        mid = m.geom_dataid[gid]
        a, n = m.mesh_vertadr[mid], m.mesh_vertnum[mid]
        pts = m.mesh_vert[a:a + n] @ R.T + p
    else:
        raise ValueError(f"geom {gid} type {t}: only box/sphere/capsule/mesh objects are supported")
    return float(-pts[:, 2].min()), float(np.linalg.norm(pts[:, :2], axis=1).max())


@functools.lru_cache(maxsize=None)
def scene_info() -> SceneInfo:
    m = load_model()
    name = lambda obj, n: mujoco.mj_name2id(m, obj, n)  # noqa: E731
    J, B, G = mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_GEOM
    arm_j = [name(J, j) for j in ARM_JOINTS]
    if np.any(m.jnt_pos[arm_j] != 0):
        raise ValueError("arm joints must sit at their body origins (kinematics.py assumes it)")
    bodies = [name(B, b) for b in ARM_BODIES]
    for b, j in zip(bodies, arm_j):
        if m.jnt_bodyid[j] != b:
            raise ValueError(f"joint {j} is not on body {b}")
    eef = name(mujoco.mjtObj.mjOBJ_SITE, "eef")
    rest, foot, free_q, free_v = {}, {}, {}, {}
    for b in FREE_BODIES:
        bid = name(B, b)
        jid = m.body_jntadr[bid]
        free_q[b], free_v[b] = int(m.jnt_qposadr[jid]), int(m.jnt_dofadr[jid])
        rest[b], foot[b] = _geom_rest_z(m, int(m.body_geomadr[bid]))
    geoms = {mujoco.mj_id2name(m, G, g): g for g in range(m.ngeom) if mujoco.mj_id2name(m, G, g)}
    return SceneInfo(
        nq=m.nq, nv=m.nv, nu=m.nu, ngeom=m.ngeom,
        substeps=int(round(1.0 / CONTROL_HZ / m.opt.timestep)),
        arm_qadr=tuple(int(m.jnt_qposadr[j]) for j in arm_j),
        finger_qadr=tuple(int(m.jnt_qposadr[name(J, j)]) for j in FINGER_JOINTS),
        drawer_qadr=int(m.jnt_qposadr[name(J, "drawer")]),
        free_qadr=free_q, free_vadr=free_v, rest_z=rest, footprint=foot, geom_ids=geoms,
        mocap_id=int(m.body_mocapid[name(B, "mover")]),
        joint_range=np.array(m.jnt_range[arm_j]),
        chain_pos=np.array(m.body_pos[bodies]), chain_quat=np.array(m.body_quat[bodies]),
        chain_axis=np.array(m.jnt_axis[arm_j]),
        eef_pos=np.array(m.site_pos[eef]), eef_quat=np.array(m.site_quat[eef]),
    )


# Physics variants (benchmarks/gpu_sim_profile.py, benchmarks/physics_fidelity.py): ((name, value), ...) of
# "iterations", "ls_iterations" (solver), "substeps" (per 0.1 s control step: timestep 0.1 / n),
# "contact" ("all" | "no_distractors": the distractors' geoms leave the contype/conaffinity pairs)
PHYSICS_OPTIONS = ("iterations", "ls_iterations", "substeps", "contact")


@functools.lru_cache(maxsize=None)
def physics_model(physics: tuple = ()) -> Tuple[mujoco.MjModel, int]:
    """(MjModel, substeps per control step) of the scene with `physics` options applied (a copy;
    `()` gives the cached scene model itself). Used by MJX (env.py) and MuJoCo C (cpu_env.py) alike."""
    m = load_model()
    opts = dict(physics)
    bad = set(opts) - set(PHYSICS_OPTIONS)
    if bad:
        raise ValueError(f"physics options {sorted(bad)}: use {PHYSICS_OPTIONS}")
    substeps = scene_info().substeps
    if not opts:
        return m, substeps
    m = copy.copy(m)
    if "iterations" in opts:
        m.opt.iterations = int(opts["iterations"])
    if "ls_iterations" in opts:
        m.opt.ls_iterations = int(opts["ls_iterations"])
    if "substeps" in opts:
        substeps = int(opts["substeps"])
        if substeps < 1:
            raise ValueError(f"substeps={substeps}: need >= 1")
        m.opt.timestep = 1.0 / CONTROL_HZ / substeps
    contact = opts.get("contact", "all")
    if contact == "no_distractors":  # 30 of the 54 candidate pairs (fingers / objects x distractors)
        for b in DISTRACTORS:
            first = m.body_geomadr[m.body(b).id]
            for g in range(first, first + m.body_geomnum[m.body(b).id]):
                m.geom_contype[g] = m.geom_conaffinity[g] = 0
    elif contact != "all":
        raise ValueError(f"contact={contact!r}: use 'all' or 'no_distractors'")
    return m, substeps


def parked_qpos() -> np.ndarray:
    """qpos with every free body parked behind the camera and the arm at zero."""
    m, info = load_model(), scene_info()
    q = np.array(m.qpos0)
    for i, b in enumerate(FREE_BODIES):
        a = info.free_qadr[b]
        q[a:a + 3] = [PARK_X + 0.15 * (i // 5), -0.6 + 0.25 * (i % 5), FLOOR_Z + info.rest_z[b]]
        q[a + 3:a + 7] = [1, 0, 0, 0]
    return q
