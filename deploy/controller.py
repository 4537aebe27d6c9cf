"""The control loop: latest frame -> policy -> ensembler -> end-effector target -> IK -> safety
-> the arm, at a fixed rate, with its timing printed live.

One step:
  1. the camera's newest frame (deploy/camera.py); a stale one holds the arm, and a camera
     stale for longer than `camera_grace_s` ends the episode (the arm is then relaxed);
  2. when the action queue is empty, the policy (with its ensembler, AdaHorizon by default)
     is queried and the first `horizon` actions are queued (the serial arm gets keep-alive
     frames while a slow policy runs, so the firmware's watchdog never relaxes it mid-episode);
  3. the next action becomes an end-effector target (delta from the last command, or absolute);
     its position is clipped into the workspace box;
  4. IK warm-started from the last commanded joints; a solution with a large residual is
     rejected: the arm holds and the queue is dropped (re-plan from a fresh frame);
  5. `robot.send_action`: joint limits, per-step change limit, workspace check, the servo
     calibration and the serial protocol's acknowledgement (deploy/arm.py).
A lost serial link, a stop request (key or signal) or the step limit ends the episode.
This file knows nothing of how the policy, the camera or the arm are implemented.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from typing import Callable, Optional

import numpy as np

from deploy import kinematics as K
from deploy.arm import ArmCommand, LinkLost
from deploy.camera import StaleFrameError, to_square
from deploy.safety import Clamped


@dataclasses.dataclass
class LoopConfig:
    hz: float = 10.0  # the rate the policy's actions were recorded at (the simulator's 10 Hz)
    realtime: bool = True  # sleep to hold `hz` (the simulated arm may run as fast as it can)
    max_steps: int = 200
    camera_max_age_s: float = 0.3
    camera_grace_s: float = 1.0
    max_ik_failures: int = 10  # consecutive rejected IK solutions before giving up
    print_every: int = 10  # steps between live timing lines (0: quiet)


@dataclasses.dataclass
class EpisodeReport:
    steps: int
    reason: str  # why it ended: success, max_steps, stopped, camera lost, serial link lost, ik
    success: Optional[bool]  # the simulator's task predicate; None on the real arm
    hz: float  # achieved control rate over the episode (steps / wall time)
    timings: dict  # stage -> {"mean", "p50", "p95", "max"} ms
    policy_calls: int
    ik_rejections: int
    holds: int
    clamps: dict  # kind -> count of steps where that clamp acted

    def summary(self) -> str:
        t = self.timings
        parts = [f"{k} {v['mean']:.1f} ms (p95 {v['p95']:.1f})" for k, v in t.items()]
        succ = "" if self.success is None else f", success={self.success}"
        return (f"{self.steps} steps, ended by {self.reason}{succ}; {self.hz:.1f} Hz; "
                f"{self.policy_calls} policy calls, {self.ik_rejections} IK rejections, "
                f"{self.holds} holds, clamps {self.clamps}; " + ", ".join(parts))


def _stats(xs) -> dict:
    a = np.asarray(xs, dtype=np.float64)
    if a.size == 0:
        return {"mean": 0.0, "p50": 0.0, "p95": 0.0, "max": 0.0}
    return {"mean": float(a.mean()), "p50": float(np.percentile(a, 50)),
            "p95": float(np.percentile(a, 95)), "max": float(a.max())}


class EpisodeEnd(Exception):
    """Raised inside a tick by the shared steps below: the episode ends now, for this reason."""


@dataclasses.dataclass
class Tally:
    """What a loop counts over an episode (both loops: ControlLoop, AsyncControlLoop)."""

    times: dict = dataclasses.field(default_factory=lambda: {k: [] for k in ("loop", "camera", "policy", "ik",
                                                                             "send")})
    clamps: dict = dataclasses.field(default_factory=lambda: dict.fromkeys(("workspace", "joint_limit",
                                                                           "joint_step", "gripper"), 0))
    calls: int = 0
    rejections: int = 0
    holds: int = 0
    ik_fail: int = 0
    stale_since: Optional[float] = None

    def count_clamps(self, sent) -> None:
        for k, flag in (("joint_limit", sent.clamped.joint_limit), ("joint_step", sent.clamped.joint_step),
                        ("gripper", sent.clamped.gripper)):
            self.clamps[k] += int(bool(flag))

    def report(self, steps: int, reason: str, success, wall: float) -> dict:
        """EpisodeReport's fields."""
        return dict(steps=steps, reason=reason, success=success, hz=steps / max(wall, 1e-9),
                    timings={k: _stats(v) for k, v in self.times.items()}, policy_calls=self.calls,
                    ik_rejections=self.rejections, holds=self.holds, clamps=self.clamps)


class ControlLoop:
    def __init__(self, robot, camera, policy, ik, instruction: str, config: LoopConfig = LoopConfig(),
                 stop: Callable[[], bool] = lambda: False, log: Callable[[str], None] = print,
                 on_step: Optional[Callable[[dict], None]] = None):
        if not instruction or not instruction.strip():
            raise ValueError("an instruction is needed, e.g. --instruction \"pick up the ball and place it "
                             "away from the robot\"")
        self.robot, self.camera, self.policy, self.ik = robot, camera, policy, ik
        self.instruction, self.cfg, self.stop, self.log = instruction, config, stop, log
        self.on_step = on_step
        self.mode = policy.action_mode

    def run(self) -> EpisodeReport:
        cfg, robot = self.cfg, self.robot
        period = 1.0 / cfg.hz
        tally = Tally()
        times = tally.times
        queue: list[np.ndarray] = []
        reason, steps = "max_steps", 0
        self.policy.reset(new_task=True)
        t_begin = time.perf_counter()
        next_tick = t_begin
        while steps < cfg.max_steps:
            if self.stop():
                reason = "stopped"
                break
            t0 = time.perf_counter()
            try:
                # 1. camera
                frame = self.read_frame(tally, queue.clear)  # never act on a plan made before the camera went away
                if frame is None:
                    next_tick = self._sleep(next_tick, period)
                    continue
                t1 = time.perf_counter()
                # 2. policy
                policy_ms = 0.0
                if not queue:
                    obs = robot.get_observation()
                    img = to_square(frame, self.policy.input_size)
                    ps, n_alive = self._infer(img, obs.get("proprio"))
                    tally.holds += n_alive
                    tally.calls += 1
                    policy_ms = ps.timing.get("total_ms", (time.perf_counter() - t1) * 1e3)
                    queue = [np.asarray(a) for a in ps.actions[:max(int(ps.horizon), 1)]]
                    self.last_policy_step = ps
                action = queue.pop(0)
                t2 = time.perf_counter()
                # 3-4. target and IK
                res, ws = self.solve(action)
                t3 = time.perf_counter()
                # 5. the arm
                sent = self.send(action, res, ws, tally, queue.clear)
                t4 = time.perf_counter()
            except EpisodeEnd as e:
                reason = str(e)
                break
            except LinkLost as e:
                reason = f"serial link lost ({e})"
                break
            tally.count_clamps(sent)
            steps += 1
            times["camera"].append((t1 - t0) * 1e3)
            times["ik"].append((t3 - t2) * 1e3)
            times["send"].append((t4 - t3) * 1e3)
            if policy_ms:
                times["policy"].append(policy_ms)
            times["loop"].append((t4 - t0) * 1e3)
            if self.on_step is not None:
                self.on_step({"step": steps, "action": action, "sent": sent, "ik": res, "frame": frame})
            if cfg.print_every and steps % cfg.print_every == 0:
                wall = time.perf_counter() - t_begin
                self.log(f"step {steps:4d}  {steps / wall:5.1f} Hz  loop {times['loop'][-1]:6.1f} ms  "
                         f"policy {np.mean(times['policy'] or [0]):6.1f} ms/call  ik {times['ik'][-1]:5.1f} ms  "
                         f"send {times['send'][-1]:5.1f} ms  queue {len(queue)}  holds {tally.holds}")
            if self.finished():
                reason = self.finished()
                break
            if cfg.realtime:
                next_tick = self._sleep(next_tick, period)
        return EpisodeReport(**tally.report(steps, reason, self.success(), time.perf_counter() - t_begin))

    # -- the steps both loops share (AsyncControlLoop runs them too) ----------------------------

    def read_frame(self, tally: Tally, drop_plan: Callable[[], None]):
        """The camera's newest frame; None when it is stale: the arm holds and `drop_plan()` runs
        (never act on a plan made before the camera went away); EpisodeEnd once it has been stale
        for longer than camera_grace_s."""
        try:
            frame, _age = self.camera.read(max_age_s=self.cfg.camera_max_age_s)
            tally.stale_since = None
            return frame
        except StaleFrameError as e:
            now = time.monotonic()
            tally.stale_since = tally.stale_since or now
            self.robot.hold(Clamped(refused=f"camera: {e}"))
            tally.holds += 1
            drop_plan()
            if now - tally.stale_since > self.cfg.camera_grace_s:
                raise EpisodeEnd(f"camera lost ({e})") from None
            return None

    def solve(self, action):
        """(IK result, workspace clipped?) of `action`: its end-effector target from the last
        command (delta or absolute), clipped into the workspace box, IK warm-started there."""
        q_last = self.robot.last.joints
        target = K.action_target(action, K.fk(self.robot.chain, q_last), self.mode)
        target, ws = self.robot.safety.clip_target(target)
        return self.ik.solve(target, q_last), ws

    def send(self, action, res, ws, tally: Tally, drop_plan: Callable[[], None]):
        """The solved target to the arm; a rejected IK solution holds it and drops the plan
        (re-plan from a fresh frame), EpisodeEnd after max_ik_failures in a row."""
        if not res.ok:
            tally.rejections += 1
            tally.ik_fail += 1
            sent = self.robot.hold(Clamped(workspace=ws, refused=f"IK rejected: {res.describe()}"))
            tally.holds += 1
            drop_plan()
            if tally.ik_fail >= self.cfg.max_ik_failures:
                raise EpisodeEnd(f"ik ({tally.ik_fail} targets in a row unreachable, last {res.describe()})")
            return sent
        tally.ik_fail = 0
        sent = self.robot.send_action(ArmCommand(res.q, float(action[6]) if action.size > 6 else 1.0))
        if sent.clamped.refused:
            tally.holds += 1
        tally.clamps["workspace"] += int(ws)
        return sent

    def finished(self) -> Optional[str]:
        """"success" / "max_steps" when the (simulated) arm says the episode is over, else None."""
        if getattr(self.robot, "success", False):
            return "success"
        if getattr(self.robot, "done", False):
            return "max_steps"
        return None

    def success(self) -> Optional[bool]:
        """The simulator's task predicate; None on the real arm."""
        return getattr(self.robot, "success", None) if hasattr(self.robot, "env") else None

    def _infer(self, image, proprio):
        """policy.infer; on an arm with a watchdog (`keepalive_s`, the serial arm: the firmware
        holds after 200 ms and relaxes after 2 s without a frame), the last command is re-sent
        every keepalive_s while a slow policy thinks, so the servos never drop mid-episode."""
        every = getattr(self.robot, "keepalive_s", None)
        if not every:
            return self.policy.infer(image, self.instruction, proprio), 0
        out: dict = {}

        def work():
            try:
                out["step"] = self.policy.infer(image, self.instruction, proprio)
            except BaseException as e:  # re-raised in the control thread
                out["error"] = e

        worker = threading.Thread(target=work, name="policy", daemon=True)
        worker.start()
        sent = 0
        while True:
            worker.join(every)
            if not worker.is_alive():
                break
            self.robot.hold(Clamped(refused="keep-alive while the policy runs"))
            sent += 1
        if "error" in out:
            raise out["error"]
        return out["step"], sent

    @staticmethod
    def _sleep(next_tick: float, period: float) -> float:
        next_tick += period
        delay = next_tick - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        else:  # overran: restart the schedule instead of bursting to catch up
            next_tick = time.perf_counter()
        return next_tick
