"""A scripted expert in LIBERO's own environments (libero_spatial: "pick up the black bowl ... and
place it on the plate"), and the env glue to run it: one episode from a flattened MuJoCo state.

  env = make_env("libero_spatial", task, resolution=256)      # OffScreenRenderEnv, OSC_POSE
  ep = run_episode(env, init_state, seed=0, record=True)      # {"success", "failure", "steps", ...}

The expert reads the objects' poses and collision geometry from env.sim (the simulator's truth,
never the images) and emits OSC_POSE delta actions in LIBERO's own convention, as the benchmark's
human demonstrations are stored: [dx, dy, dz, dax, day, daz] in [-1, 1] (x 0.05 m / 0.5 rad in the
controller) and the gripper -1 open .. +1 close. Its plan: hover over a rim point of the target
bowl (the side and the wrist yaw with the most clearance from other geoms), descend, close, lift
above every obstacle, carry over the plate, lower, open. Each episode's speeds, heights and rim
depth are drawn from a seeded generator, so demonstrations vary as human ones do.

run_episode follows OpenVLA-OFT's regeneration of the LIBERO demonstrations: env.reset(),
set_init_state, 10 wait steps of [0,0,0,0,0,0,-1] (not recorded), then per step the observation
BEFORE the action is recorded with the action; no-op steps (|move| < 1e-4 and the same gripper as
the last KEPT action) are neither recorded nor executed; the episode ends on the task's success
predicate. Failures are labelled from the simulator: "grasp" (the bowl did not come up with the
hand), "drop" (lost while carrying), "collision" (another object moved > 3 cm), "place"
(released, not on the plate), "timeout". This file writes nothing and imports no JAX/TensorFlow.
"""

from __future__ import annotations

import math

import numpy as np

from evla_jax.evaluation import libero

SUITES = ("libero_spatial",)
OPEN, CLOSE = -1.0, 1.0
POS_SCALE, ROT_SCALE = 0.05, 0.5  # OSC_POSE output_max: metres / radians per unit action
FINGER_REACH = 0.045  # grip site -> outer edge of an open finger pad, along the closing axis
HAND_HALF = (0.105, 0.035)  # the hand's half extent along / across the closing axis
HAND_ABOVE_SITE = 0.06  # the hand's lower face above the grip site
REACH = 0.70  # grasps that put the grip site farther (xy) from the robot's base are penalised


def make_env(suite: str, task: int, resolution: int = 256, cameras: bool = True, hard_reset: bool = True):
    """A LIBERO OffScreenRenderEnv of `task` (its index in `suite`), OSC_POSE, 20 Hz, seeded 0.
    hard_reset=True (LIBERO's and OFT's default) rebuilds the MjSim on every reset: slower, but an
    episode then replays exactly in a fresh env; with False, state outside set_init_state (the
    controllers') carries over from the previous episode and the arm starts ~1 mm elsewhere."""
    why = libero.available()
    if why:
        raise RuntimeError(f"LIBERO is not available: {why}")
    libero.check_gl()
    from libero.libero import benchmark
    from libero.libero.envs import OffScreenRenderEnv

    bench = benchmark.get_benchmark_dict()[suite]()
    kw = dict(camera_heights=resolution, camera_widths=resolution, hard_reset=hard_reset)
    if not cameras:
        kw.update(use_camera_obs=False, has_offscreen_renderer=False)
    try:
        with libero.robosuite_gl():
            env = OffScreenRenderEnv(bddl_file_name=bench.get_task_bddl_file_path(task), **kw)
    except Exception as e:  # noqa: BLE001 - name the GL fix when it is a GL failure
        raise (libero.gl_error(e) or e) from e
    env.seed(0)
    return env


# --------------------------------------------------------------------------- geometry from env.sim

def _mj(env):
    return env.sim.model._model, env.sim.data._data


def _subtree(m, root: int) -> set:
    out = {root}
    for b in range(root + 1, m.nbody):
        if m.body_parentid[b] in out:
            out.add(b)
    return out


def _geom_corners(env, bodies=None):
    """[(geom id, its 8 bounding-box corners in the world (8, 3))] of the collidable geoms (of
    `bodies`, else all)."""
    m, d = _mj(env)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    out = []
    for g in range(m.ngeom):
        if not (m.geom_contype[g] or m.geom_conaffinity[g]):
            continue
        if bodies is not None and m.geom_bodyid[g] not in bodies:
            continue
        c, half = m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
        out.append((g, d.geom_xpos[g] + (c + signs * half) @ d.geom_xmat[g].reshape(3, 3).T))
    return out


def _geom_boxes(env, bodies=None):
    """World axis-aligned boxes (geom id, lo 3, hi 3) of collidable geoms (of `bodies`, else all)."""
    return [(g, pts.min(0), pts.max(0)) for g, pts in _geom_corners(env, bodies)]


class OrientedBoxes:
    """Collidable geoms as oriented boxes (their local bounding boxes, exact for box geoms) for
    point-distance queries: the expert's clearance checks."""

    def __init__(self, centre, R, half):
        self.centre, self.R, self.half = (np.asarray(x, float).copy() for x in (centre, R, half))

    @classmethod
    def of_geoms(cls, env, geoms) -> "OrientedBoxes":
        m, d = _mj(env)
        g = np.asarray(list(geoms), int)
        R = d.geom_xmat[g].reshape(-1, 3, 3)
        return cls(d.geom_xpos[g] + np.einsum("nij,nj->ni", R, m.geom_aabb[g, :3]), R, m.geom_aabb[g, 3:])

    def distance(self, points) -> np.ndarray:
        """Distance of each point (M, 3) to the nearest box (0 inside one)."""
        if len(self.half) == 0:
            return np.full(len(points), np.inf)
        q = np.einsum("nji,nmj->nmi", self.R, np.asarray(points)[None] - self.centre[:, None])
        gap = np.maximum(np.abs(q) - self.half[:, None], 0.0)
        return np.linalg.norm(gap, axis=-1).min(0)


def _body(env, name: str) -> int:
    return env.sim.model.body_name2id(env.env.get_object(name).root_body)


def goal_objects(env) -> tuple[str, str]:
    """(object to move, object to put it on) from the task's BDDL goal (On a b)."""
    goal = env.env.parsed_problem["goal_state"]
    if len(goal) != 1 or goal[0][0].lower() != "on":
        raise ValueError(f"the scripted expert handles tasks with one (On a b) goal (libero_spatial's), this "
                         f"task has {goal}: pick a libero_spatial task, or record demonstrations another way")
    return goal[0][1], goal[0][2]


class BowlToPlateExpert:
    """Closed-loop pick-and-place from simulator poses; act(obs) -> 7 LIBERO actions."""

    def __init__(self, env, seed: int = 0):
        self.env, self.rng = env, np.random.default_rng(seed)
        g = self.rng
        self.vmax = g.uniform(0.7, 1.0)  # action units (x 5 cm goal offset) for the big moves
        self.hover = g.uniform(0.06, 0.10)  # over the rim before the descent
        self.depth = g.uniform(0.012, 0.022)  # grip site below the rim when closing
        self.clear = g.uniform(0.04, 0.07)  # bowl bottom over the highest obstacle when carrying
        self.drop = g.uniform(0.008, 0.02)  # bowl bottom over the plate when opening
        self.close_steps = int(g.integers(10, 15))
        self.open_steps = int(g.integers(6, 10))

    # -- plan -------------------------------------------------------------------------------------
    def reset(self, obs) -> None:
        env = self.env
        m, d = _mj(env)
        self.obj, self.target = goal_objects(env)
        self.obj_body, self.target_body = _body(env, self.obj), _body(env, self.target)
        pts = np.concatenate([c for _, c in _geom_corners(env, _subtree(m, self.obj_body))])
        centre = d.xpos[self.obj_body].copy()
        self.bottom = float(pts[:, 2].min() - centre[2])  # lowest point under the body origin (world z)
        local = (pts - centre) @ d.xmat[self.obj_body].reshape(3, 3)  # the bowl's own frame
        lo, hi = local.min(0), local.max(0)
        self.radius = float(np.mean(hi[:2] - lo[:2]) / 2)
        self.centre_l = np.append((hi[:2] + lo[:2]) / 2, hi[2])  # rim centre, bowl frame
        tb = _geom_boxes(env, _subtree(m, self.target_body))
        self.target_top = float(max(b[2][2] for b in tb) - d.xpos[self.target_body][2])
        robot = {b for b in range(m.nbody) if m.body(b).name.startswith(("robot0_", "gripper0_", "mount0_"))}
        skip = robot | _subtree(m, self.obj_body) | {0}
        boxes = [(g, lo_, hi_) for g, lo_, hi_ in _geom_boxes(env) if m.geom_bodyid[g] not in skip]
        self.obstacles = [(lo_, hi_) for _, lo_, hi_ in boxes]
        self.solid = OrientedBoxes.of_geoms(env, [g for g, _, _ in boxes])
        self.others = {n: _body(env, n) for n in env.env.objects_dict if n != self.obj}
        self.others_start = {n: d.xpos[b].copy() for n, b in self.others.items()}
        self.R0 = _quat_to_mat(obs["robot0_eef_quat"])
        self.base_xy = d.xpos[m.body("robot0_base").id][:2].copy()
        self.centre_xy, self.plate_xy = centre[:2].copy(), d.xpos[self.target_body][:2].copy()
        self.axis0 = self._closing_axis()
        self._choose_grasp()
        self.phase, self.count, self.grip = "approach", 0, OPEN
        self.failure = None

    def rim_site(self, u) -> np.ndarray:
        """Where the grip site closes on the rim in world direction u (the bowl may be tilted)."""
        _, d = _mj(self.env)
        Rb = d.xmat[self.obj_body].reshape(3, 3)
        ul = Rb.T @ np.append(u, 0.0)
        ul[2] = 0.0
        ul /= max(np.linalg.norm(ul), 1e-9)
        p = d.xpos[self.obj_body] + Rb @ (self.centre_l + (self.radius - 0.008) * ul)
        return p - [0.0, 0.0, self.depth]

    def _closing_axis(self) -> np.ndarray:
        m, d = _mj(self.env)
        ids = [m.body(n).id for n in ("gripper0_finger_joint1_tip", "gripper0_finger_joint2_tip")]
        a = d.xpos[ids[1]][:2] - d.xpos[ids[0]][:2]
        return a / np.linalg.norm(a)

    def _clearance(self, u) -> float:
        """Free distance around the outer finger and the hand, over their vertical path from the
        hover height down to the grasp, for a grasp with closing axis u."""
        site = self.rim_site(u)
        perp = np.array([-u[1], u[0]])
        zs = np.linspace(site[2] - 0.012, site[2] + self.hover + 0.05, 7)
        finger = site[:2] + (FINGER_REACH - 0.01) * u
        pts = [np.append(finger + a * perp, z) for z in zs for a in (-0.008, 0.008)]
        hz = np.linspace(site[2] + HAND_ABOVE_SITE + 0.02, site[2] + HAND_ABOVE_SITE + self.hover + 0.06, 4)
        hand = [np.append(site[:2] + a * u + b * perp, z) for z in hz
                for a in np.linspace(-HAND_HALF[0] + 0.02, HAND_HALF[0] - 0.02, 5) for b in (-0.015, 0.015)]
        df = self.solid.distance(np.array(pts)).min() - 0.01
        dh = self.solid.distance(np.array(hand)).min() - 0.02
        return float(max(0.0, min(df, dh)))

    def _choose_grasp(self) -> None:
        """The rim point (16 directions around the bowl) with the most clearance, less a cost for
        turning the wrist, for a low (tilted bowl) rim and for reaching far from the robot's base."""
        a0 = math.atan2(self.axis0[1], self.axis0[0])
        self.candidates = []
        dirs = [np.array([math.cos(2 * math.pi * k / 16), math.sin(2 * math.pi * k / 16)]) for k in range(16)]
        top = max(self.rim_site(u)[2] for u in dirs)
        for u in dirs:
            th = math.atan2(u[1], u[0])
            yaw = (th - a0 + math.pi / 2) % math.pi - math.pi / 2  # fingers are symmetric: |yaw| <= 90 deg
            site = self.rim_site(u)
            # horizontal reach of the grip site from the base, where it takes the bowl and where it
            # puts it down (plate centre + the same rim offset): the elbow straightens near 0.77 m
            place = self.plate_xy + (site[:2] - self.centre_xy)
            reach = max(np.linalg.norm(site[:2] - self.base_xy), np.linalg.norm(place - self.base_xy))
            # a tilted bowl (leaning on the ramekin) is taken at its high side
            score = (min(self._clearance(u), 0.05) - 0.015 * abs(yaw) / (math.pi / 2) - 0.5 * (top - site[2])
                     - 1.0 * max(0.0, reach - REACH) + self.rng.uniform(0, 0.003))
            self.candidates.append((score, yaw, u))
        self.candidates.sort(key=lambda x: -x[0])
        _, self.yaw, self.u = self.candidates[0]
        self.R_goal = _rotz(self.yaw) @ self.R0

    # -- control ----------------------------------------------------------------------------------
    def _move(self, p, R, target, vmax=None, gain=1.0, xy_gain=1.0):
        e = (np.asarray(target) - p) / POS_SCALE * gain
        e[:2] *= xy_gain
        n = np.linalg.norm(e)
        v = vmax or self.vmax
        if n > v:
            e *= v / n
        r = _mat_to_axis_angle(self.R_goal @ R.T) / ROT_SCALE * 1.5
        return np.concatenate([np.clip(e, -1, 1), np.clip(r, -1, 1), [self.grip]])

    def act(self, obs) -> np.ndarray:
        m, d = _mj(self.env)
        p, R = np.asarray(obs["robot0_eef_pos"], float), _quat_to_mat(obs["robot0_eef_quat"])
        bowl = d.xpos[self.obj_body].copy()
        plate = d.xpos[self.target_body].copy()
        site = self.rim_site(self.u)
        above = site + [0, 0, self.hover]
        self.count += 1
        ph = self.phase
        if ph == "approach":
            safe = max(p[2], above[2])
            tgt = above if np.linalg.norm(p[:2] - above[:2]) < 0.03 else np.append(above[:2], safe)
            if np.linalg.norm(p - above) < 0.012 and _angle(self.R_goal @ R.T) < 0.05:
                return self._next("descend", obs)
            if self.count > 100:
                return self._fail("timeout")
            return self._move(p, R, tgt)
        if ph == "descend":
            if (abs(p[2] - site[2]) < 0.006 and np.linalg.norm(p[:2] - site[:2]) < 0.01) or self.count > 40:
                return self._next("close", obs)
            return self._move(p, R, site, vmax=0.6)
        if ph == "close":
            self.grip = CLOSE
            if self.count >= self.close_steps:
                self.lift_from = bowl[2]
                return self._next("lift", obs)
            return self._move(p, R, site, vmax=0.3)
        held = bowl[2] > self.lift_from + 0.01
        if ph == "lift":
            if self.count == 1:
                self.carry_z = self._carry_z(bowl, plate)
            tgt = np.append(p[:2], self.carry_z + p[2] - bowl[2])
            if self.count > 6 and not held and bowl[2] < self.lift_from + 0.005 and p[2] > site[2] + 0.03:
                return self._fail("grasp")
            if p[2] > tgt[2] - 0.015 or self.count > 40:
                return self._next("carry", obs)
            return self._move(p, R, tgt)
        # carry and lower steer the BOWL (as it hangs in the hand now) over the plate's centre
        off = plate[:2] - bowl[:2]
        if ph == "carry":
            if not held:
                return self._fail("drop")
            tgt = np.append(p[:2] + off, self.carry_z + p[2] - bowl[2])
            if np.linalg.norm(off) < 0.01:
                return self._next("lower", obs)
            return self._move(p, R, tgt)
        if ph == "lower":
            if not held and bowl[2] < plate[2] + self.target_top:
                return self._fail("drop")
            gap = bowl[2] + self.bottom - (plate[2] + self.target_top + self.drop)
            if (gap < 0.005 and np.linalg.norm(off) < 0.012) or self.count > 60:
                return self._next("release", obs)
            down = p[2] - gap if np.linalg.norm(off) < 0.02 else p[2]  # re-centre before going lower
            return self._move(p, R, np.append(p[:2] + off, down), vmax=0.6, xy_gain=2.0)
        if ph == "release":
            self.grip = OPEN
            tgt = p if self.count < self.open_steps else p + [0, 0, 0.05]
            return self._move(p, R, tgt, vmax=0.5)
        raise AssertionError(ph)

    def _carry_z(self, bowl, plate) -> float:
        """Bowl-origin height that clears every obstacle between the bowl and the plate."""
        a, b = bowl[:2], plate[:2]
        top = plate[2] + self.target_top
        for lo, hi in self.obstacles:
            if _seg_box_dist(a, b, lo, hi) < self.radius + 0.02:
                top = max(top, hi[2])
        return top - self.bottom + self.clear

    def _next(self, phase, obs):
        self.phase, self.count = phase, 0
        return self.act(obs)

    def _fail(self, kind):
        self.failure = self.failure or kind
        self.phase = "release"
        self.count = 0
        self.grip = OPEN
        return np.array([0, 0, 0, 0, 0, 0, OPEN], float)

    def disturbed(self) -> bool:
        _, d = _mj(self.env)
        return any(np.linalg.norm(d.xpos[b] - self.others_start[n]) > 0.03 for n, b in self.others.items()
                   if n != self.target)


# --------------------------------------------------------------------------- the episode

def is_noop(action, prev_action, threshold: float = 1e-4) -> bool:
    """OFT's no-op: the move part is ~0 and (after the first kept step) the gripper is unchanged."""
    if np.linalg.norm(np.asarray(action)[:-1]) >= threshold:
        return False
    return prev_action is None or float(action[-1]) == float(prev_action[-1])


def run_episode(env, init_state, seed: int = 0, max_steps: int = 300, record: bool = True,
                wrist: bool = True, expert_cls=BowlToPlateExpert) -> dict:
    """One expert episode from a flattened MuJoCo state. Returns {"success", "failure", "length",
    "noops", "init_state", "steps": {image, wrist_image, state, joint_state, action} or None}."""
    env.reset()
    obs = env.set_init_state(np.asarray(init_state))
    for _ in range(libero.NUM_STEPS_WAIT):
        obs, _, _, _ = env.step(list(libero.NOOP))
    expert = expert_cls(env, seed)
    expert.reset(obs)
    rec = {k: [] for k in ("image", "wrist_image", "state", "joint_state", "action")}
    done, noops, kept, prev = False, 0, 0, None
    for _ in range(max_steps):
        a = np.asarray(expert.act(obs), np.float64)
        if is_noop(a, prev):
            noops += 1
            if expert.phase == "release" and expert.failure:
                break
            continue
        if record:
            if "agentview_image" in obs:  # an env made without cameras records the numbers only
                rec["image"].append(np.ascontiguousarray(obs["agentview_image"][::-1, ::-1]))
            if wrist and "robot0_eye_in_hand_image" in obs:
                rec["wrist_image"].append(np.ascontiguousarray(obs["robot0_eye_in_hand_image"][::-1, ::-1]))
            rec["state"].append(proprio(obs))
            rec["joint_state"].append(np.asarray(obs["robot0_joint_pos"], np.float32))
            rec["action"].append(a.astype(np.float32))
        prev = a
        kept += 1
        obs, _, done, _ = env.step(a.tolist())
        if done or (expert.failure and expert.count > 12):
            break
    failure = None
    if not done:
        failure = expert.failure or ("collision" if expert.disturbed() else
                                     ("place" if expert.phase == "release" else "timeout"))
    steps = None
    if record and kept:
        steps = {k: np.stack(v) for k, v in rec.items() if v}
    return {"success": bool(done), "failure": failure, "length": kept, "noops": noops,
            "phase": expert.phase, "init_state": np.asarray(init_state), "steps": steps}


def proprio(obs) -> np.ndarray:
    """The RLDS `state`: eef position (3), eef axis-angle (3), the two finger joints (2)."""
    return np.concatenate([obs["robot0_eef_pos"], libero.quat_to_axis_angle(obs["robot0_eef_quat"]),
                           obs["robot0_gripper_qpos"]]).astype(np.float32)


def sample_init_state(env, seed: int) -> np.ndarray:
    """A fresh layout from the task's own placement sampler (np.random seeded by `seed`)."""
    env.seed(int(seed))
    env.reset()
    return np.asarray(env.get_sim_state(), np.float64).copy()


# --------------------------------------------------------------------------- small math

def _quat_to_mat(q_xyzw) -> np.ndarray:
    x, y, z, w = np.asarray(q_xyzw, float) / np.linalg.norm(q_xyzw)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _angle(R) -> float:
    return float(math.acos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))


def _mat_to_axis_angle(R) -> np.ndarray:
    th = _angle(R)
    if th < 1e-9:
        return np.zeros(3)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th > math.pi - 1e-3:  # near pi: R ~ 2uu^T - I, the axis from its largest column
        k = int(np.argmax(np.diag(R)))
        u = (R[:, k] + R[k, :]) / 2
        u[k] = math.sqrt(max((R[k, k] + 1) / 2, 0.0))
        u[[i for i in range(3) if i != k]] /= 2 * u[k]
        u /= np.linalg.norm(u)
        if v @ u < 0:  # keep the sign the antisymmetric part still carries
            u = -u
        return u * th
    return v / (2 * math.sin(th)) * th


def _rotz(a) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _box_dist(p, half, lo, hi) -> float:
    """xy distance between a square (centre p, half size) and a box's xy extent (0 if overlapping)."""
    return _box_dist_rect(p, np.array([half, half]), lo, hi)


def _box_dist_rect(c, r, lo, hi) -> float:
    gap = np.maximum(0.0, np.maximum(lo[:2] - (c + r), (c - r) - hi[:2]))
    return float(np.linalg.norm(gap))


def _seg_box_dist(a, b, lo, hi, n: int = 12) -> float:
    return min(_box_dist(a + (b - a) * t, 0.0, lo, hi) for t in np.linspace(0, 1, n))
