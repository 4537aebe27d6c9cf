"""Test policies for asynchronous inference on the simulated arm: the scripted expert made to
plan chunks, and a wrapper that makes any policy slow.

    policy = LookaheadExpert(sim_arm, chunk_len=8)     # chunks of 8 expert actions
    policy = SlowPolicy(policy, delay_s=0.2)            # every call takes at least 200 ms

The scripted expert (evla_jax.sim.expert) acts one step at a time from the simulator's state.
LookaheadExpert plans K steps ahead by running it in a scratch copy of the simulator: at each
request the control thread calls `snapshot(executed)`, which copies the physics state (so the
policy thread never reads the live simulator); `infer` then rolls the expert K steps on the
copy (the env's own delta controller, no rendering) and returns those K actions, horizon K.
The expert's phase state advances along the executed plan: after n actions executed since the
previous snapshot, the expert state of step n of the previous plan is the current one.
This file is for the twin only (the expert needs the simulator) and drives no arm itself.
"""

from __future__ import annotations

import time

import numpy as np

from evla_jax.export_runtime import PolicyStep


class LookaheadExpert:
    action_mode = "delta"
    action_dim = 7

    def __init__(self, robot, chunk_len: int = 8, seed: int = 0):
        if getattr(robot, "env", None) is None or not hasattr(robot.env, "expert_action"):
            raise ValueError("the lookahead expert needs --robot=sim (it plans in a copy of the simulator)")
        if chunk_len < 1:
            raise ValueError(f"chunk_len={chunk_len}: need >= 1")
        from evla_jax.sim import cpu_env

        self.robot, self.seed, self.chunk_len = robot, seed, int(chunk_len)
        self.input_size = robot.image_size
        self.name = f"lookahead scripted expert (chunks of {self.chunk_len})"
        self.scratch = cpu_env.CpuEnv(robot.task, 1, render=False, nthread=1)
        self._snap = None
        self._plan = None  # (executed count at its snapshot, expert state after k steps, k = 0..K)
        self.reset()
        self.infer(None, "warm up")  # compiles the expert and the env step here, not mid-episode

    def reset(self, new_task: bool = False):
        import jax

        env = self.robot.env
        env.expert_init(jax.random.split(jax.random.PRNGKey(self.seed + 1), 1))
        self.scratch.reset(jax.random.split(jax.random.PRNGKey(self.robot.seed), 1))  # the same layout
        self._expert, self._plan, self._snap = env.expert_state, None, None

    def snapshot(self, executed: int = 0):
        """Copy the live simulator (call in the control thread, when the observation is taken)."""
        env = self.robot.env
        if self._plan is not None:
            start, states = self._plan
            self._expert = states[min(max(executed - start, 0), len(states) - 1)]
        self._snap = dict(state=env._state.copy(), time=env.time, t=env.t.copy(), q_cmd=np.array(env.q_cmd),
                          done=env.done.copy(), success=env.success.copy(), expert=self._expert, executed=executed)

    def infer(self, image, instruction, proprio=None) -> PolicyStep:
        t0 = time.perf_counter()
        if self._snap is None:
            self.snapshot(0)
        s, env = self._snap, self.scratch
        env._state, env.time, env.t, env.q_cmd = s["state"].copy(), s["time"], s["t"].copy(), s["q_cmd"].copy()
        env.done, env.success, env.expert_state = s["done"].copy(), s["success"].copy(), s["expert"]
        acts, states = [], [s["expert"]]
        for _ in range(self.chunk_len):
            a = np.asarray(env.expert_action()[0], np.float32)
            states.append(env.expert_state)
            acts.append(a)
            env.step(a[None])
        self._plan = (s["executed"], states)
        self._snap = None
        a = np.stack(acts)
        ms = (time.perf_counter() - t0) * 1e3
        return PolicyStep(actions=a, horizon=self.chunk_len, mad=np.zeros(self.chunk_len, np.float32), cont=a,
                          disc=a, confidence=np.ones_like(a), timing={"device_ms": ms, "total_ms": ms})

    def close(self):
        self.scratch.close()


class SlowPolicy:
    """`policy`, but every infer takes at least `delay_s` (a stand-in for a slow GPU or link)."""

    def __init__(self, policy, delay_s: float):
        if delay_s < 0:
            raise ValueError(f"delay_s={delay_s}: need >= 0")
        self.inner, self.delay_s = policy, float(delay_s)
        self.name = f"{policy.name}, slowed to {1e3 * self.delay_s:.0f} ms"

    def __getattr__(self, name):  # input_size, action_mode, chunk_len, snapshot, ...
        return getattr(self.inner, name)

    def infer(self, image, instruction, proprio=None) -> PolicyStep:
        t0 = time.perf_counter()
        out = self.inner.infer(image, instruction, proprio)
        left = self.delay_s - (time.perf_counter() - t0)
        if left > 0:
            time.sleep(left)
        total = (time.perf_counter() - t0) * 1e3
        return PolicyStep(out.actions, out.horizon, out.mad, out.cont, out.disc, out.confidence,
                          {**out.timing, "total_ms": total})

    def reset(self, new_task: bool = False):
        self.inner.reset(new_task)

    def close(self):
        self.inner.close()
