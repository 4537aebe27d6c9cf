"""The CPU path: N environments of one task on MuJoCo C (`mujoco.rollout`, threaded).

Same MJCF, same task logic, same observation as the MJX env (env.py): the layout, the
action -> joint-target controller, the success predicate, the proprio and the renderer are the
very jnp functions the MJX env uses (run here under XLA CPU); only the physics integrator is
MuJoCo C instead of MJX. Data collection and the CPU tests use this path. `physics` builds the
model from the same variants as the MJX env's EnvConfig.physics (model.physics_model), so the C twin
checks a cut's fidelity cheaply (benchmarks/physics_fidelity.py).
Not jittable (it is a Python object holding numpy state); it knows nothing of models.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Dict, Optional

import jax
import jax.numpy as jnp
import mujoco
import mujoco.rollout
import numpy as np

from evla_jax.sim import expert as sim_expert
from evla_jax.sim import kinematics, layout as sim_layout, model as sim_model, render as sim_render
from evla_jax.sim import tasks as sim_tasks

STATE_SPEC = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
CONTROL_SPEC = int(mujoco.mjtState.mjSTATE_CTRL) | int(mujoco.mjtState.mjSTATE_MOCAP_POS)


@functools.lru_cache(maxsize=None)
def _task_fns():
    """Layout, observation + success, and expert programs: ONE set for every task (the task's
    TaskSpec [N] is an argument), so a suite compiles them once per batch size."""
    reset = jax.jit(jax.vmap(sim_layout.sample_layout))
    post = jax.jit(jax.vmap(lambda sp, lay, q: (kinematics.proprio(q), kinematics.joint_state(q),
                                                sim_tasks.success(sp, lay.start_xy, q))))
    ex_init = jax.jit(jax.vmap(lambda k, sp, lay: sim_expert.init(k, sp, lay)))
    ex_act = jax.jit(jax.vmap(lambda sp, es, q, qc, lay: sim_expert.act(sp, es, q, qc, lay)))
    return reset, post, ex_init, ex_act


# the arm's start pose moved by start_jitter x these (rad, per arm joint: base yaw, shoulder, elbow,
# wrist pitch / roll / yaw): at jitter 1 the gripper starts up to ~6 cm sideways and ~3 cm off in
# reach and height from the home pose, still above the board
START_JITTER_RAD = (0.3, 0.12, 0.12, 0.0, 0.0, 0.0)


@functools.partial(jax.jit, static_argnums=(3,))
def _jitter_start(qpos0, keys, scale, arm_qadr):
    """The layouts' start poses with every arm joint moved by U(-1, 1) x scale x START_JITTER_RAD
    (deterministic per reset key, drawn apart from the layout's own numbers)."""
    u = jax.vmap(lambda k: jax.random.uniform(jax.random.fold_in(k, 0x5EED), (6,), minval=-1.0, maxval=1.0))(keys)
    idx = jnp.asarray(arm_qadr)
    return qpos0.at[:, idx].add(u * scale * jnp.asarray(START_JITTER_RAD, qpos0.dtype))


@functools.lru_cache(maxsize=None)
def _controller(absolute: bool):
    return jax.jit(jax.vmap(functools.partial(kinematics.controller, absolute=absolute)))


@functools.lru_cache(maxsize=None)
def _renderer(height: int, width: int, wrist: bool):
    def _render(gx, gm, look, qpos):
        img = sim_render.render(None, gx, gm, look, height, width)
        if not wrist:
            return img, None
        p, R = kinematics.fk(qpos[jnp.asarray(sim_model.scene_info().arm_qadr)])
        return img, sim_render.render_wrist(None, gx, gm, look, p, R, height, width)

    return jax.jit(jax.vmap(_render))


class CpuEnv:
    """Batched MuJoCo C environments of one task. Observations are numpy:
    image uint8 [N,H,W,3] (if render), wrist_image (if wrist), proprio [N,8], joint_state [N,7]."""

    def __init__(self, task: sim_tasks.Task, num_envs: int, image_size: int = 224, wrist: bool = False,
                 render: bool = True, absolute: bool = False, nthread: Optional[int] = None,
                 start_jitter: float = 0.0, physics: tuple = ()):
        if num_envs < 1:
            raise ValueError(f"num_envs={num_envs}: need at least 1")
        if render and not 8 <= image_size <= 512:
            raise ValueError(f"image_size={image_size}: use 8..512 (224 for the 7B model)")
        self.task, self.n, self.size, self.wrist, self.render = task, num_envs, image_size, wrist, render
        if not 0.0 <= start_jitter <= 1.0:
            raise ValueError(f"start_jitter={start_jitter}: use 0 (the layout's start pose) .. 1")
        self.start_jitter = float(start_jitter)
        # physics: the MJX env's variants (EnvConfig.physics, model.physics_model); () is the scene as built
        self.physics = tuple(physics)
        self.model, self.substeps = sim_model.physics_model(self.physics)
        self.info = sim_model.scene_info()
        self.physics_s = 0.0  # wall time of the last step's MuJoCo C rollout (informative)
        self.spec = sim_tasks.batch_spec(task, num_envs)
        self._reset, self._post, self._ex_init, self._ex_act = _task_fns()
        self._ctrl = _controller(absolute)
        self._render = _renderer(image_size, image_size, wrist) if render else None
        nthread = nthread or min(2, num_envs)
        self._datas = [mujoco.MjData(self.model) for _ in range(nthread)]
        self._scratch = mujoco.MjData(self.model)
        self._pool = mujoco.rollout.Rollout(nthread=nthread if nthread > 1 else 0)
        self._qadr = mujoco.mj_stateSize(self.model, int(mujoco.mjtState.mjSTATE_TIME))
        self._mocap_quat = np.array(self.model.body_quat[self.model.body("mover").id])

    # ------------------------------------------------------------------ state <-> arrays
    def _state_from_qpos(self, qpos: np.ndarray, mocap: np.ndarray) -> np.ndarray:
        out = np.zeros((self.n, mujoco.mj_stateSize(self.model, STATE_SPEC)))
        d = self._scratch
        for i in range(self.n):
            mujoco.mj_resetData(self.model, d)
            d.qpos[:] = qpos[i]
            d.mocap_pos[0] = mocap[i]
            mujoco.mj_forward(self.model, d)
            mujoco.mj_getState(self.model, d, out[i], STATE_SPEC)
        return out

    @property
    def qpos(self) -> np.ndarray:
        return self._state[:, self._qadr:self._qadr + self.model.nq]

    def _mover(self, t: float) -> np.ndarray:
        """The dynamic distractor's positions [N,3] at time t (numpy twin of layout.mover_pos)."""
        c, a, f, ph = self._mover_params
        return c + a * np.sin(2 * np.pi * f[:, None] * t + ph[:, None])

    def _observe(self) -> Dict[str, np.ndarray]:
        qpos = self.qpos.astype(np.float32)
        prop, js, succ = (np.asarray(x) for x in self._post(self.spec, self.layout, qpos))
        obs = {"proprio": prop, "joint_state": js}
        if self.render:
            gx = np.zeros((self.n, self.model.ngeom, 3), np.float32)
            gm = np.zeros((self.n, self.model.ngeom, 3, 3), np.float32)
            d, mocap = self._scratch, self._mover(self.time)
            for i in range(self.n):
                d.qpos[:] = self.qpos[i]
                d.mocap_pos[0] = mocap[i]
                mujoco.mj_kinematics(self.model, d)
                gx[i], gm[i] = d.geom_xpos, d.geom_xmat.reshape(-1, 3, 3)
            img, wimg = self._render(gx, gm, self.layout.appearance, qpos)
            obs["image"] = np.asarray(img)
            if self.wrist:
                obs["wrist_image"] = np.asarray(wimg)
        self.success = self.success | succ
        return obs

    # ------------------------------------------------------------------ API
    def reset(self, keys) -> Dict[str, np.ndarray]:
        """Start one episode per key ([N] keys); deterministic per key."""
        if keys.shape[0] != self.n:
            raise ValueError(f"got {keys.shape[0]} keys for {self.n} envs: pass jax.random.split(key, {self.n})")
        self.layout = self._reset(keys, self.spec)
        if self.start_jitter > 0:
            self.layout = dataclasses.replace(self.layout, qpos0=_jitter_start(self.layout.qpos0, keys, self.start_jitter,
                                                                   tuple(self.info.arm_qadr)))
        lay = self.layout
        self._mover_params = tuple(np.asarray(x, np.float64) for x in
                                   (lay.mover_center, lay.mover_amp, lay.mover_freq, lay.mover_phase))
        self.time = 0.0
        qpos0 = np.asarray(self.layout.qpos0, np.float64)
        self._state = self._state_from_qpos(qpos0, self._mover(0.0))
        self.q_cmd = qpos0[:, list(self.info.arm_qadr)].astype(np.float32)
        self.t = np.zeros(self.n, np.int32)
        self.done = np.zeros(self.n, bool)
        self.success = np.zeros(self.n, bool)
        return self._observe()

    def step(self, action):
        """Apply action [N,7]; returns (obs, done [N], success [N]). Success and done latch."""
        action = np.asarray(action, np.float32)
        if action.shape != (self.n, 7):
            raise ValueError(f"action shape {action.shape}: expected ({self.n}, 7) "
                             "[dx, dy, dz, droll, dpitch, dyaw, gripper(1=open)]")
        q_new, ctrl = self._ctrl(self.q_cmd, action)
        self.q_cmd = np.asarray(q_new)
        S, dt = self.substeps, self.model.opt.timestep
        times = self.time + dt * np.arange(S)
        mocap = np.stack([self._mover(t) for t in times], 1)  # a parked mover has amplitude 0
        control = np.concatenate([np.broadcast_to(np.asarray(ctrl, np.float64)[:, None], (self.n, S, self.model.nu)),
                                  mocap], -1)
        # a cold solver start every control step keeps episodes independent of thread scheduling
        t0 = time.perf_counter()
        state, _ = self._pool.rollout(self.model, self._datas, self._state, control,
                                      control_spec=CONTROL_SPEC, nstep=S, skip_checks=False,
                                      initial_warmstart=np.zeros((self.n, self.model.nv)))
        self._state = np.array(state[:, -1])
        self.physics_s = time.perf_counter() - t0
        self.time += S * dt
        self.t += 1
        obs = self._observe()
        self.done = self.done | self.success | (self.t >= self.task.max_steps)
        return obs, self.done.copy(), self.success.copy()

    # ------------------------------------------------------------------ the scripted expert
    def expert_init(self, keys):
        self.expert_state = self._ex_init(keys, self.spec, self.layout)

    def expert_action(self) -> np.ndarray:
        action, self.expert_state = self._ex_act(self.spec, self.expert_state, self.qpos.astype(np.float32),
                                                 self.q_cmd, self.layout)
        return np.asarray(action)

    # ------------------------------------------------------------------ training-only simulator state
    def object_position(self) -> np.ndarray:
        """[N, 6] the manipulated object's position and its target in the arm's base frame, now
        (sim/object_state.py): the state the last observation's image shows. Training data only."""
        from evla_jax.sim import object_state

        return np.asarray(object_state.batched()(self.spec, self.layout, self.qpos.astype(np.float32)))

    def close(self):
        self._pool.close()
