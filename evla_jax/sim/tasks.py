"""The task suites of the arm's twin and a success predicate for each task.

Suites (paper Section IV and Table III):
- "real": the real-world suite: pick and place {block, ball, rock} {away, left, right}, block
  stacking, drawer open / close (12 tasks); the in-distribution suite.
- "ood_tasks": object / instruction pairs the "real" suite never shows.
- "ood_env": the "real" tasks under new table / object colours and textures, lighting and camera pose.
- "static_distractors": the "real" tasks with clutter re-arranged every episode.
- "dynamic_distractor": the "real" tasks with a body sweeping through the scene during the episode.

A `Task` is the user-facing, hashable description. Inside the env it becomes a `TaskSpec`: the same
facts as arrays (kind, object and base ids, direction, distractor mode, appearance flag, max_steps),
so ONE jitted program serves every task of every suite and a batch may mix tasks (`spec`,
`stack_specs`). Per-episode randomness lives in `layout.Layout`. `success(task, start_xy, qpos)`
(a Task or a TaskSpec) is pure jnp on one environment and is the single predicate both the MJX and
the MuJoCo C paths use. Nothing here steps physics or renders.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Dict, Sequence, Tuple, Union

import jax
import jax.numpy as jnp
import numpy as np

from evla_jax.sim import kinematics, model as sim_model

SUITES = ("real", "ood_tasks", "ood_env", "static_distractors", "dynamic_distractor")
DIRECTIONS = {"away": (1.0, 0.0), "left": (0.0, 1.0), "right": (0.0, -1.0)}
DIRECTION_TEXT = {"away": "away from the robot", "left": "to the left", "right": "to the right"}
PLACE_DISTANCE = 0.08  # m the expert carries an object in the named direction
SUCCESS_ALONG = 0.05  # m of displacement along the direction that counts as placed there
SUCCESS_PERP = 0.05
DRAWER_OPEN_Q = 0.05  # m the drawer must be pulled out
DRAWER_CLOSED_Q = 0.01
KINDS = ("pick_place", "stack", "drawer_open", "drawer_close")
PICK_PLACE, STACK, DRAWER_OPEN, DRAWER_CLOSE = range(4)
DISTRACTOR_MODES = ("none", "static", "dynamic")
# how an episode looks (layout.py): the MJCF's look; ood_env's randomisation; the training
# randomisation over ranges disjoint from ood_env's (layout.TRAIN_RANGES), for every episode or for
# half of them (the other half the default look). Only collection uses the training modes
APPEARANCE_MODES = ("default", "ood", "train", "train_half")
APPEARANCE_DEFAULT, APPEARANCE_OOD, APPEARANCE_TRAIN, APPEARANCE_TRAIN_HALF = range(4)
OBJECT_TEXT = {"block": "block", "ball": "ball", "rock": "rock", "block2": "blue block",
               "d_cube": "green cube", "d_ball": "purple ball"}


@dataclasses.dataclass(frozen=True)
class Task:
    """One task. kind: "pick_place" | "stack" | "drawer_open" | "drawer_close"."""

    name: str
    suite: str
    kind: str
    instruction: str
    max_steps: int
    obj: str = ""  # the manipulated body (pick_place, stack)
    direction: str = ""  # pick_place: away / left / right
    base: str = ""  # stack: the body to stack on
    distractors: str = "none"  # "none" | "static" | "dynamic"
    appearance: int = 0  # APPEARANCE_MODES: 0 the default look, 1 ood_env's randomisation (True), 2 / 3 training's

    def __post_init__(self):
        if self.kind not in ("pick_place", "stack", "drawer_open", "drawer_close"):
            raise ValueError(f"task kind {self.kind!r}: use pick_place, stack, drawer_open or drawer_close")
        if self.kind == "pick_place" and self.direction not in DIRECTIONS:
            raise ValueError(f"direction {self.direction!r}: use one of {sorted(DIRECTIONS)}")
        if self.kind in ("pick_place", "stack") and self.obj not in sim_model.FREE_BODIES:
            raise ValueError(f"object {self.obj!r}: use one of {sim_model.FREE_BODIES}")
        if self.distractors not in ("none", "static", "dynamic"):
            raise ValueError(f"distractors {self.distractors!r}: use none, static or dynamic")
        if int(self.appearance) not in range(len(APPEARANCE_MODES)):
            raise ValueError(f"appearance {self.appearance!r}: use 0..{len(APPEARANCE_MODES) - 1} ({APPEARANCE_MODES})")


def _pick_place(obj: str, direction: str, suite: str = "real", **kw) -> Task:
    text = OBJECT_TEXT[obj]
    return Task(name=f"pick_{obj}_{direction}", suite=suite, kind="pick_place", obj=obj, direction=direction,
                instruction=f"pick up the {text} and place it {DIRECTION_TEXT[direction]}", max_steps=120, **kw)


def _stack(obj: str, base: str, suite: str = "real", **kw) -> Task:
    top, bottom = OBJECT_TEXT[obj], OBJECT_TEXT[base]
    if obj == "block":
        top = "red block"
    return Task(name=f"stack_{obj}_on_{base}", suite=suite, kind="stack", obj=obj, base=base,
                instruction=f"stack the {top} on the {bottom}", max_steps=130, **kw)


def _real_tasks(suite: str = "real", **kw) -> Tuple[Task, ...]:
    tasks = [_pick_place(o, d, suite, **kw) for o in ("block", "ball", "rock") for d in ("away", "left", "right")]
    tasks.append(_stack("block", "block2", suite, **kw))
    tasks.append(Task(name="open_drawer", suite=suite, kind="drawer_open", instruction="open the drawer",
                      max_steps=110, **kw))
    tasks.append(Task(name="close_drawer", suite=suite, kind="drawer_close", instruction="close the drawer",
                      max_steps=110, **kw))
    return tuple(tasks)


def _build() -> Dict[str, Tuple[Task, ...]]:
    ood = (
        _stack("rock", "block2", "ood_tasks"),
        _stack("ball", "block2", "ood_tasks"),
        _pick_place("d_cube", "left", "ood_tasks"),
        _pick_place("d_ball", "away", "ood_tasks"),
    )
    return {
        "real": _real_tasks(),
        "ood_tasks": ood,
        "ood_env": _real_tasks("ood_env", appearance=APPEARANCE_OOD),
        "static_distractors": _real_tasks("static_distractors", distractors="static"),
        "dynamic_distractor": _real_tasks("dynamic_distractor", distractors="dynamic"),
    }


_SUITES = _build()


def suite(name: str) -> Tuple[Task, ...]:
    """The tasks of a suite, in a fixed order."""
    if name not in _SUITES:
        raise ValueError(f"suite {name!r}: use one of {SUITES}")
    return _SUITES[name]


def get_task(name: str) -> Task:
    """A task by "suite/name" (or a bare name of the "real" suite)."""
    s, _, n = name.rpartition("/")
    for t in suite(s or "real"):
        if t.name == n:
            return t
    raise ValueError(f"task {name!r}: use one of {[t.suite + '/' + t.name for t in suite(s or 'real')]}")


# ---------------------------------------------------------------- tasks as arrays

@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """A task as arrays (leading batch axes allowed): kind (index into KINDS), obj / base (indices
    into model.FREE_BODIES; 0 where unused), direction [2] (pick_place; zeros otherwise),
    distractors (index into DISTRACTOR_MODES), appearance (index into APPEARANCE_MODES), max_steps (int32)."""

    kind: jax.Array
    obj: jax.Array
    base: jax.Array
    direction: jax.Array
    distractors: jax.Array
    appearance: jax.Array
    max_steps: jax.Array


def _spec_np(task: Task) -> dict:
    bodies = sim_model.FREE_BODIES
    return dict(kind=np.int32(KINDS.index(task.kind)), obj=np.int32(bodies.index(task.obj) if task.obj else 0),
                base=np.int32(bodies.index(task.base) if task.base else 0),
                direction=np.asarray(DIRECTIONS.get(task.direction, (0.0, 0.0)), np.float32),
                distractors=np.int32(DISTRACTOR_MODES.index(task.distractors)),
                appearance=np.int32(int(task.appearance)), max_steps=np.int32(task.max_steps))


def spec(task: Union[Task, TaskSpec]) -> TaskSpec:
    """The arrays of a Task (a TaskSpec passes through)."""
    if isinstance(task, TaskSpec):
        return task
    if not isinstance(task, Task):
        raise TypeError(f"task {task!r}: pass a tasks.Task (tasks.get_task(name)) or a tasks.TaskSpec")
    return TaskSpec(**{k: jnp.asarray(v) for k, v in _spec_np(task).items()})


def stack_specs(tasks: Sequence[Task]) -> TaskSpec:
    """One TaskSpec [N] for a batch of tasks (a batch may mix tasks and suites)."""
    rows = [_spec_np(t) for t in tasks]
    if not rows:
        raise ValueError("stack_specs got no tasks: pass at least one tasks.Task")
    return TaskSpec(**{k: jnp.asarray(np.stack([r[k] for r in rows])) for k in rows[0]})


def batch_spec(task: Union[Task, TaskSpec], n: int) -> TaskSpec:
    """A TaskSpec [n]: one task broadcast, or a TaskSpec already [n] (checked)."""
    sp = spec(task)
    if sp.kind.ndim == 0:
        return jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), sp)
    if sp.kind.shape[0] != n:
        raise ValueError(f"TaskSpec of batch {sp.kind.shape[0]} for {n} envs: pass one task or a spec of {n}")
    return sp


@functools.lru_cache(maxsize=None)
def body_tables() -> Dict[str, np.ndarray]:
    """Per free body (model.FREE_BODIES order): qpos address, rest height."""
    info = sim_model.scene_info()
    return {"qadr": np.array([info.free_qadr[b] for b in sim_model.FREE_BODIES], np.int32),
            "rest_z": np.array([info.rest_z[b] for b in sim_model.FREE_BODIES], np.float32)}


def body_pose_idx(qpos, idx):
    """(position [3], quaternion [4]) of free body number idx (traced) in qpos."""
    a = jnp.asarray(body_tables()["qadr"])[idx]
    return jax.lax.dynamic_slice(qpos, (a,), (3,)), jax.lax.dynamic_slice(qpos, (a + 3,), (4,))


def rest_z_idx(idx):
    return jnp.asarray(body_tables()["rest_z"])[idx]


# ---------------------------------------------------------------- success predicates (one env, jnp)

def body_pos(qpos, body: str):
    a = sim_model.scene_info().free_qadr[body]
    return qpos[a:a + 3]


def fingers(qpos):
    return qpos[jnp.asarray(sim_model.scene_info().finger_qadr)]


def eef_pos(qpos):
    return kinematics.fk(qpos[jnp.asarray(sim_model.scene_info().arm_qadr)])[0]


def held(qpos, body: str):
    """The gripper is closed on `body` (fingers not open and the object between the pads)."""
    closed = jnp.all(fingers(qpos) < 0.8 * sim_model.FINGER_OPEN)
    return closed & (jnp.linalg.norm(eef_pos(qpos) - body_pos(qpos, body)) < 0.035)


def on_board(qpos, body: str, tol: float = 0.012):
    info = sim_model.scene_info()
    return body_pos(qpos, body)[2] < info.rest_z[body] + tol


def _held_idx(qpos, idx):
    closed = jnp.all(fingers(qpos) < 0.8 * sim_model.FINGER_OPEN)
    return closed & (jnp.linalg.norm(eef_pos(qpos) - body_pose_idx(qpos, idx)[0]) < 0.035)


def success(task: Union[Task, TaskSpec], start_xy, qpos):
    """Whether `task` (a Task or an unbatched TaskSpec) is done in configuration `qpos` ([nq]);
    `start_xy` is the object's start (layout). Every kind is evaluated, the task's kind selected."""
    sp = spec(task)
    info = sim_model.scene_info()
    obj, z_obj = body_pose_idx(qpos, sp.obj)[0], rest_z_idx(sp.obj)
    base, z_base = body_pose_idx(qpos, sp.base)[0], rest_z_idx(sp.base)
    not_held = ~_held_idx(qpos, sp.obj)
    u = sp.direction
    d = obj[:2] - start_xy
    along, perp = d @ u, jnp.abs(d[0] * u[1] - d[1] * u[0])
    placed = (along >= SUCCESS_ALONG) & (perp <= SUCCESS_PERP) & (obj[2] < z_obj + 0.012) & not_held
    base_top = base[2] + z_base  # the base's upper face, for an upright box
    resting = jnp.abs(obj[2] - (base_top + z_obj)) < 0.012
    stacked = (jnp.linalg.norm(obj[:2] - base[:2]) < 0.025) & resting & (base[2] < z_base + 0.012) & not_held
    q = qpos[info.drawer_qadr]
    return jnp.select([sp.kind == PICK_PLACE, sp.kind == STACK, sp.kind == DRAWER_OPEN],
                      [placed, stacked, q >= DRAWER_OPEN_Q], q <= DRAWER_CLOSED_Q)
