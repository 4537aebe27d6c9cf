"""One robot interface for the deploy loop, with the serial arm and the simulated arm behind it.

    robot = SerialArm("/dev/ttyACM0", Calibration.load("calibration.json"))   # or SimArm(task)
    robot.connect()                        # boot handshake, limits, home pose
    obs = robot.get_observation()          # joints, gripper, eef_pose, proprio (+ image for sim)
    sent = robot.send_action(ArmCommand(q, gripper))   # what was actually sent, after clipping
    robot.disconnect()                     # relaxes the servos

`send_action` is where the host-side safety layer (deploy/safety.py) runs for every caller
(policy loop, teleoperation): joint limits, the per-step change limit and the workspace check
of the forward kinematics; the serial arm then clips to each servo's calibrated pulse range and
reports the angles those pulses mean. Joint angles are radians in URDF order (j1..j6); the
gripper is 1 = open .. 0 = closed. A lost serial link raises `LinkLost`; nothing is retried
beyond the protocol's own retries. This file knows nothing of policies or cameras.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from typing import Optional

import numpy as np

from deploy import kinematics as K
from deploy.calibration import Calibration, default_calibration
from deploy.safety import Clamped, SafetyConfig, SafetyFilter

HOME_POSE = (0.20, 0.0, 0.15, 0.0, 0.0, 0.0)  # the simulator's home (evla_jax/sim/layout.py): top-down
HOME_GUESS = (0.0, 0.3, 1.4, 0.0, 1.4, 0.0)  # elbow-up start for the home IK
FINGER_OPEN = 0.035  # m per finger at gripper = 1 (evla_jax/sim/model.py), for the proprio
SIM_MAX_JOINT_STEP = 1.5 / 10.0  # rad per 10 Hz step: the simulator's joint speed limit


class LinkLost(RuntimeError):
    """The serial link to the arm failed (no acknowledgement, the port vanished, the arm reset)."""


@dataclasses.dataclass(frozen=True)
class ArmCommand:
    joints: np.ndarray  # "J" rad
    gripper: float  # 1 open .. 0 closed


@dataclasses.dataclass(frozen=True)
class SentCommand:
    joints: np.ndarray  # "J" rad actually commanded (after every clamp)
    gripper: float
    clamped: Clamped  # what the safety layer changed or refused
    pulses: Optional[np.ndarray] = None  # serial arm: the 7 pulses (us) sent
    ms: float = 0.0  # time spent sending (serial round trip, or the simulator's step)


def home_joints(chain=None) -> np.ndarray:
    from deploy.ik import IKSolver

    solver = IKSolver(backend="jax")
    res = solver.solve(K.pose_to_matrix(HOME_POSE), np.asarray(HOME_GUESS))
    if not res.ok:
        raise RuntimeError(f"the home pose {HOME_POSE} is unreachable ({res.describe()}): check the URDF")
    return res.q


def proprio_of(joints, gripper: float, chain) -> np.ndarray:
    """The 8-dim state the simulator records: eef xyz + ZYX Euler, the two finger openings."""
    pose = K.matrix_to_pose(K.fk(chain, joints))
    f = float(np.clip(gripper, 0, 1)) * FINGER_OPEN
    return np.concatenate([pose, [f, f]]).astype(np.float32)


class Arm:
    """The shared part: safety filter, last command, observation from the commanded state."""

    name = "arm"

    def __init__(self, safety: Optional[SafetyFilter] = None):
        self.chain = K.load_chain()
        self.safety = safety or SafetyFilter(SafetyConfig.for_chain(self.chain), fk=lambda q: K.fk(self.chain, q))
        self.last: Optional[SentCommand] = None
        self.connected = False

    # subclasses
    def _send(self, q: np.ndarray, g: float, clamped: Clamped) -> SentCommand:
        raise NotImplementedError

    def send_action(self, cmd: ArmCommand) -> SentCommand:
        if not self.connected:
            raise RuntimeError(f"{self.name}: connect() first")
        prev = None if self.last is None else self.last.joints
        q, g, clamped = self.safety.clamp(cmd.joints, prev, cmd.gripper)
        if not self.safety.in_workspace(q, prev):
            refused = dataclasses.replace(clamped, refused="forward kinematics outside the workspace box")
            return self.hold(refused)
        self.last = self._send(q, g, clamped)
        return self.last

    def hold(self, why: Clamped = Clamped(refused="hold")) -> SentCommand:
        """Keep the last command (also a keep-alive for the firmware's watchdog)."""
        if self.last is None:
            raise RuntimeError(f"{self.name}: nothing to hold before the first command")
        sent = self._send(self.last.joints, self.last.gripper, why)
        self.last = dataclasses.replace(sent, clamped=why)
        return self.last

    def get_observation(self) -> dict:
        if self.last is None:
            raise RuntimeError(f"{self.name}: connect() first")
        q, g = self.last.joints, self.last.gripper
        return {"joints": q.copy(), "gripper": g, "eef": K.fk(self.chain, q),
                "proprio": proprio_of(q, g, self.chain)}

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc):
        self.disconnect()


# ----------------------------------------------------------------------------- the serial arm


def _protocol():
    from deploy import protocol

    return protocol


class SerialArm(Arm):
    """The real arm: Arduino Uno + PCA9685 behind deploy/protocol.py's ArmLink."""

    # re-send the last command this often while waiting: the firmware holds after 200 ms without a
    # frame, and 4x margin keeps a loaded host (USB latency, a busy CPU) from reaching it
    keepalive_s = 0.05

    def __init__(self, port: str, calibration: Optional[Calibration] = None, safety=None,
                 timeout: float = 0.1, retries: int = 3, boot_timeout: float = 3.0, link=None):
        cal = calibration or default_calibration()
        chain = K.load_chain()
        if safety is None:  # the calibrated servo ranges narrow the URDF limits
            lo, hi = cal.joint_range()
            safety = SafetyFilter(SafetyConfig.for_chain(chain, joint_lower=lo, joint_upper=hi),
                                  fk=lambda q: K.fk(chain, q))
        super().__init__(safety)
        self.port, self.cal = port, cal
        self.timeout, self.retries, self.boot_timeout = timeout, retries, boot_timeout
        self.link = link
        self.name = f"serial {port}"

    def _wrap(self, what: str, fn, *args, **kw):
        hp = _protocol()
        try:
            return fn(*args, **kw)
        except hp.ArmRebooted as e:
            self.connected = False
            raise LinkLost(f"{self.name}: the arm reset during {what} ({e}); its servos are off") from e
        except (hp.ArmLinkError, OSError) as e:
            self.connected = False
            raise LinkLost(f"{self.name}: serial link lost during {what}: {type(e).__name__}: {e}") from e
        except Exception as e:  # pyserial's SerialException is an OSError subclass; anything else too
            if type(e).__name__ == "SerialException":
                self.connected = False
                raise LinkLost(f"{self.name}: serial port failed during {what}: {e}") from e
            raise

    def connect(self, home: Optional[np.ndarray] = None):
        hp = _protocol()
        if self.link is None:
            self.link = self._wrap("open", hp.ArmLink.open, self.port, 115200,
                                   timeout=self.timeout, retries=self.retries)
        self._wrap("the boot handshake", self.link.connect, self.boot_timeout)
        self._wrap("oscillator calibration", self.link.set_oscillator, int(self.cal.oscillator_hz))
        limits = [hp.ChannelLimit(*lim) for lim in self.cal.limits()]
        self._wrap("setting limits", self.link.set_limits, limits)
        self.connected = True
        q = home_joints() if home is None else np.asarray(home, dtype=np.float64)
        # The first command has no predecessor: the servos move to it at their own speed (the
        # firmware's slew limit still applies). Later commands are rate limited from it.
        self.last = None
        return self.send_action(ArmCommand(q, 1.0))

    def _send(self, q, g, clamped) -> SentCommand:
        t0 = time.perf_counter()
        pulses, clipped = self.cal.to_pulses(q, g)
        self._wrap("SET_TARGETS", self.link.set_targets, [int(p) for p in pulses])
        q_sent, g_sent = self.cal.from_pulses(pulses)
        if clipped:
            clamped = dataclasses.replace(clamped, joint_limit=tuple(sorted(set(clamped.joint_limit) | set(clipped))))
        return SentCommand(q_sent, float(np.clip(g_sent, 0, 1)), clamped, pulses,
                           (time.perf_counter() - t0) * 1e3)

    def status(self):
        return self._wrap("STATUS", self.link.status)

    def relax(self):
        if self.link is not None and self.connected:
            self._wrap("RELAX", self.link.relax)

    def disconnect(self):
        if self.link is not None:
            with contextlib.suppress(Exception):
                if self.connected:
                    self.link.relax()
            self.link.close()
            self.link = None
        self.connected = False


class DryRunArm(Arm):
    """--dry-run: the whole loop runs and the pulses are computed from the calibration, but
    nothing is sent (no port is opened). The commanded joints are the arm's state."""

    def __init__(self, calibration: Optional[Calibration] = None, log=None):
        cal = calibration or default_calibration()
        chain = K.load_chain()
        lo, hi = cal.joint_range()
        super().__init__(SafetyFilter(SafetyConfig.for_chain(chain, joint_lower=lo, joint_upper=hi),
                                      fk=lambda q: K.fk(chain, q)))
        self.cal, self.log, self.name = cal, log, "dry run (nothing sent)"
        self.sent_pulses: list[np.ndarray] = []

    def connect(self, home=None):
        self.connected = True
        self.last = None
        q = home_joints() if home is None else np.asarray(home, dtype=np.float64)
        return self.send_action(ArmCommand(q, 1.0))

    def _send(self, q, g, clamped) -> SentCommand:
        pulses, clipped = self.cal.to_pulses(q, g)
        self.sent_pulses.append(pulses)
        if self.log is not None:
            self.log(f"dry run: would send pulses {pulses.tolist()} us")
        q_sent, g_sent = self.cal.from_pulses(pulses)
        if clipped:
            clamped = dataclasses.replace(clamped, joint_limit=tuple(sorted(set(clamped.joint_limit) | set(clipped))))
        return SentCommand(q_sent, float(np.clip(g_sent, 0, 1)), clamped, pulses)

    def relax(self):
        pass

    def disconnect(self):
        self.connected = False


# ----------------------------------------------------------------------------- the simulated arm


class SimArm(Arm):
    """The simulator's twin of the arm (evla_jax.sim, MuJoCo C), driven by joint targets exactly
    as the real arm is: the deploy IK and safety layer produce the joints, the simulator only
    integrates physics and renders the phone camera."""

    def __init__(self, task: str = "real/pick_ball_away", image_size: int = 128, seed: int = 0,
                 safety=None, max_joint_step: float = SIM_MAX_JOINT_STEP):
        chain = K.load_chain()
        safety = safety or SafetyFilter(SafetyConfig.for_chain(chain, max_joint_step=max_joint_step),
                                        fk=lambda q: K.fk(chain, q))
        super().__init__(safety)
        self.task_name, self.image_size, self.seed = task, int(image_size), int(seed)
        self.name = f"sim {task}"
        self.env = None
        self.obs = None
        self.success = False
        self.done = False

    def connect(self, home=None):
        import jax

        from evla_jax.sim import cpu_env, tasks

        self.task = tasks.get_task(self.task_name)
        self.instruction = self.task.instruction
        self.max_steps = self.task.max_steps
        self.env = cpu_env.CpuEnv(self.task, 1, image_size=self.image_size, nthread=1)
        self.obs = self.env.reset(jax.random.split(jax.random.PRNGKey(self.seed), 1))
        self.connected = True
        self.success = self.done = False
        q0 = np.asarray(self.env.q_cmd[0], dtype=np.float64)
        self.last = SentCommand(q0, 1.0, Clamped())
        if home is not None:
            self.send_action(ArmCommand(np.asarray(home, dtype=np.float64), 1.0))
        return self.last

    def _send(self, q, g, clamped) -> SentCommand:
        t0 = time.perf_counter()
        self.obs, done, success = step_joints(self.env, q, g)
        self.done, self.success = bool(done[0]), bool(success[0])
        return SentCommand(np.asarray(q, dtype=np.float64), float(g), clamped, None,
                           (time.perf_counter() - t0) * 1e3)

    def render(self) -> np.ndarray:
        return self.obs["image"][0]

    def get_observation(self) -> dict:
        obs = super().get_observation()
        info = self.env.info
        obs["measured_joints"] = np.asarray(self.env.qpos[0, list(info.arm_qadr)], dtype=np.float64)
        obs["proprio"] = np.asarray(self.obs["proprio"][0])
        obs["image"] = self.render()
        return obs

    def relax(self):
        pass  # a simulated servo needs no relaxing; the episode simply ends

    def disconnect(self):
        if self.env is not None:
            self.env.close()
            self.env = None
        self.connected = False


def step_joints(env, q, g):
    """One 10 Hz control step of a 1-env CpuEnv with joint targets instead of an EEF action.

    Uses CpuEnv.step_joints when the simulator provides it; otherwise the same steps as
    CpuEnv.step without its action -> joint controller (the physics, the mover, the latched
    success and done)."""
    q = np.asarray(q, dtype=np.float32)[None]
    g = np.asarray([g], dtype=np.float32)
    if hasattr(env, "step_joints"):
        return env.step_joints(q, g)
    import mujoco.rollout  # noqa: F401

    from evla_jax.sim import cpu_env, model as sim_model

    finger = np.clip(g, 0.0, 1.0) * sim_model.FINGER_OPEN
    ctrl = np.concatenate([q, finger[:, None], finger[:, None]], -1).astype(np.float64)
    env.q_cmd = q
    S, dt = env.info.substeps, env.model.opt.timestep
    times = env.time + dt * np.arange(S)
    mocap = (np.stack([env._mover(t) for t in times], 1) if env.task.distractors == "dynamic"
             else np.broadcast_to(env._mover(0.0)[:, None], (env.n, S, 3)))
    control = np.concatenate([np.broadcast_to(ctrl[:, None], (env.n, S, env.model.nu)), mocap], -1)
    state, _ = env._pool.rollout(env.model, env._datas, env._state, control,
                                 control_spec=cpu_env.CONTROL_SPEC, nstep=S, skip_checks=False)
    env._state = np.array(state[:, -1])
    env.time += S * dt
    env.t += 1
    obs = env._observe()
    env.done = env.done | env.success | (env.t >= env.task.max_steps)
    return obs, env.done.copy(), env.success.copy()
