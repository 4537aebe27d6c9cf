"""The control loop with asynchronous inference: the policy thinks in a thread while the arm
executes its queue, so a slow policy no longer makes the arm stop and go.

The queue rules are evla_jax/actions/async_queue.py's, the same pure functions the batch
evaluator runs with a modelled latency (here on one env, jitted once): the next chunk is asked
for when the actions left cover the expected latency (`lead`, in ticks, from the slowest of
the last few measured calls; 0 in `sync` mode, the stop-and-go baseline through the same code);
the chunk that comes back is aligned to its observation (the actions executed meanwhile are
skipped), AdaHorizon's horizon counts from its arrival, the seam is cross-faded over
`fade_steps`, and a chunk older than `max_chunk_age_s` is dropped. One tick:

  1. stop request? -> end now (the worker thread is never waited for: a stop takes effect
     within one control period however slow the policy is);
  2. the camera's newest frame (a stale one holds the arm, drops the queue; as ControlLoop);
  3. a finished policy call: its chunk goes through `receive` (aligned, cross-faded or dropped);
  4. no call in flight and `wants_chunk`: the observation is taken now (frame, proprio, and
     `policy.snapshot(executed)` for policies that read the simulator), the call starts;
  5. `pop`: a fresh action -> target, IK, safety, `send_action` (joint limits and the per-step
     joint change limit, then the firmware's slew limit, act on every command as before);
     none -> `robot.hold()` (a tick with no new target; it also keeps the firmware's watchdog fed).

The episode report adds the fraction of ticks with no new target, the duration in seconds,
chunks accepted / dropped and the measured policy latency. Ticks are wall-clock periods, so
the loop always runs in real time. The camera, IK and send steps are ControlLoop's own
(read_frame, solve, send: one core, the sync loop's), so the two loops differ only in when the
policy is asked and what the queue is. This file knows nothing of how the policy, the camera or
the arm are implemented.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import threading
import time
from typing import Optional

import numpy as np

from deploy.arm import LinkLost
from deploy.camera import to_square
from deploy.controller import ControlLoop, EpisodeEnd, EpisodeReport, LoopConfig, Tally, _stats
from deploy.safety import Clamped


@dataclasses.dataclass
class AsyncLoopConfig(LoopConfig):
    sync: bool = False  # lead 0: ask only when the queue is empty and hold while waiting
    latency_s: Optional[float] = None  # first guess of the policy latency (None: 0 until measured)
    latency_window: int = 5  # lead covers the slowest of the last this-many calls
    max_chunk_age_s: float = 1.0  # chunks whose observation is older are dropped
    fade_steps: int = 2  # seam cross-fade length (async_queue.py)


@dataclasses.dataclass
class AsyncEpisodeReport(EpisodeReport):
    ticks_no_target: int = 0  # ticks on which no new target was sent (held)
    duration_s: float = 0.0
    chunks: int = 0  # chunks accepted into the queue
    dropped: int = 0  # chunks dropped (too old, or wholly elapsed)
    skipped: int = 0  # planned actions skipped by alignment
    latency_ms: dict = dataclasses.field(default_factory=dict)  # observation -> arrival, per call
    mode: str = "async"

    @property
    def no_target_fraction(self) -> float:
        return self.ticks_no_target / max(self.steps, 1)

    def summary(self) -> str:
        return (super().summary() + f"; {self.mode}: {100 * self.no_target_fraction:.1f}% of ticks without a new "
                f"target ({self.ticks_no_target}/{self.steps}), episode {self.duration_s:.1f} s, {self.chunks} chunks "
                f"({self.dropped} dropped, {self.skipped} elapsed actions skipped), latency "
                f"{self.latency_ms.get('mean', 0.0):.0f} ms (p95 {self.latency_ms.get('p95', 0.0):.0f})")


@functools.cache
def _queue_fns(absolute: bool):
    import jax

    from evla_jax.actions import async_queue as aql

    return (jax.jit(aql.receive), jax.jit(aql.wants_chunk), jax.jit(aql.request),
            jax.jit(functools.partial(aql.pop, absolute=absolute)), jax.jit(aql.clear))


class _Call:
    """One policy call in a daemon thread; `tick`/`t0` are when its observation was taken."""

    def __init__(self, policy, image, instruction, proprio, tick):
        self.tick, self.t0, self.out, self.error = tick, time.perf_counter(), None, None
        self.t1 = None
        self.discard = False  # the queue was dropped meanwhile: ignore the answer
        self.thread = threading.Thread(target=self._work, args=(policy, image, instruction, proprio),
                                       name="policy", daemon=True)
        self.thread.start()

    def _work(self, policy, image, instruction, proprio):
        try:
            self.out = policy.infer(image, instruction, proprio)
        except BaseException as e:  # re-raised in the control thread
            self.error = e
        self.t1 = time.perf_counter()

    def done(self) -> bool:
        return not self.thread.is_alive()


class AsyncControlLoop(ControlLoop):
    def __init__(self, robot, camera, policy, ik, instruction: str, config: AsyncLoopConfig = AsyncLoopConfig(),
                 **kw):
        super().__init__(robot, camera, policy, ik, instruction, config, **kw)
        self.chunk_len = int(getattr(policy, "chunk_len", 8))
        self.action_dim = int(getattr(policy, "action_dim", 7))
        if self.chunk_len < 2 and not config.sync:
            raise ValueError(f"policy {getattr(policy, 'name', policy)!r} returns chunks of {self.chunk_len} "
                             f"action(s): asynchronous inference needs chunks longer than the latency "
                             f"(use --policy=expert, the lookahead expert on the sim, or a chunked export)")

    def warm_up(self):
        """Compile the queue's jitted functions now, not on the episode's first tick."""
        from evla_jax.actions import async_queue as aql

        receive, wants, request, pop, clear = _queue_fns(self.mode == "absolute")
        q, one = aql.init(1, self.chunk_len, self.action_dim), np.ones(1, bool)
        q = request(q, one, np.int32(0))
        q, _ = receive(q, one, np.zeros((1, self.chunk_len, self.action_dim), np.float32), np.ones(1, np.int32),
                       np.int32(0))
        wants(q, one)
        pop(q, one)
        clear(q, one)

    def _chunk(self, ps):
        """PolicyStep -> (actions "1 K D", horizon "1"), padded / cut to the queue's K."""
        a = np.asarray(ps.actions, np.float32).reshape(-1, self.action_dim)[: self.chunk_len]
        out = np.zeros((1, self.chunk_len, self.action_dim), np.float32)
        out[0, : len(a)] = a
        return out, np.array([min(max(int(ps.horizon), 1), len(a))], np.int32)

    def run(self) -> AsyncEpisodeReport:
        from evla_jax.actions import async_queue as aql

        cfg, robot = self.cfg, self.robot
        self.warm_up()
        period = 1.0 / cfg.hz
        receive, wants, request, pop, clear = _queue_fns(self.mode == "absolute")
        ticks = lambda s: int(math.ceil(round(s * cfg.hz, 9)))
        lat_hist = [] if cfg.latency_s is None else [float(cfg.latency_s)]
        tick_s: list[float] = []  # measured tick lengths: an overrunning loop has longer ticks than 1/hz

        def lead():
            if cfg.sync or not lat_hist:
                return 0
            per = max(period, float(np.median(tick_s[-10:])) if tick_s else period)
            return int(math.ceil(round(max(lat_hist[-cfg.latency_window:]) / per, 9)))
        q = aql.init(1, self.chunk_len, self.action_dim, lead=lead(), max_age=ticks(cfg.max_chunk_age_s),
                     fade_steps=cfg.fade_steps)
        tally = Tally()
        times = tally.times
        active = np.ones(1, bool)
        call: Optional[_Call] = None
        idle = executed = old_chunks = 0
        reason, steps = "max_steps", 0
        self.policy.reset(new_task=True)
        t_begin = time.perf_counter()
        next_tick = t_begin

        def drop_plan():  # the queue cleared; an answer in flight is for the dropped plan
            nonlocal q
            q = clear(q, active)
            if call is not None:
                call.discard = True

        while steps < cfg.max_steps:
            if self.stop():
                reason = "stopped"
                break
            t0 = time.perf_counter()
            try:
                # 2. camera
                frame = self.read_frame(tally, drop_plan)
                if frame is None:
                    next_tick = self._sleep(next_tick, period)
                    continue
                t1 = time.perf_counter()
                # 3. arrival
                if call is not None and call.done():
                    if call.error is not None:
                        raise call.error
                    lat_hist.append(call.t1 - call.t0)
                    times["policy"].append((call.t1 - call.t0) * 1e3)
                    self.last_policy_step = call.out
                    if time.perf_counter() - call.t0 > cfg.max_chunk_age_s:  # the bound in seconds;
                        old_chunks += 1  # async_queue's tick bound is the same at the nominal rate;
                        q = dataclasses.replace(q, pending=np.zeros(1, bool))  # the queue goes on
                    elif not call.discard:
                        acts, h = self._chunk(call.out)
                        q, _ = receive(q, active, acts, h, np.int32(steps))
                    call = None
                    q = dataclasses.replace(q, lead=np.full(1, lead(), np.int32))
                # 4. request
                if call is None and bool(wants(q, active)[0]):
                    obs = robot.get_observation()
                    if hasattr(self.policy, "snapshot"):
                        self.policy.snapshot(executed)
                    img = to_square(frame, self.policy.input_size)
                    call = _Call(self.policy, img, self.instruction, obs.get("proprio"), steps)
                    tally.calls += 1
                    q = request(q, active, np.int32(steps))
                # 5. the next action, or a hold
                q, action, fresh = pop(q, active)
                action = np.asarray(action[0])
                t2 = time.perf_counter()
                res, ws = None, False
                if bool(fresh[0]):
                    executed += 1
                    res, ws = self.solve(action)
                t3 = time.perf_counter()
                if res is None:
                    idle += 1
                    sent = robot.hold(Clamped(refused="no new target (waiting for the policy)"))
                else:
                    sent = self.send(action, res, ws, tally, drop_plan)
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
            times["loop"].append((t4 - t0) * 1e3)
            if self.on_step is not None:
                self.on_step({"step": steps, "action": action, "fresh": bool(fresh[0]), "sent": sent, "ik": res,
                              "frame": frame})
            if cfg.print_every and steps % cfg.print_every == 0:
                wall = time.perf_counter() - t_begin
                self.log(f"step {steps:4d}  {steps / wall:5.1f} Hz  loop {times['loop'][-1]:6.1f} ms  "
                         f"policy {np.mean(times['policy'] or [0]):6.1f} ms/call  lead {int(q.lead[0])}  "
                         f"queue {int(q.qlen[0] - q.qpos[0])}  no target {idle}/{steps}")
            if self.finished():
                reason = self.finished()
                break
            next_tick = self._sleep(next_tick, period)
            tick_s.append(time.perf_counter() - t0)
        wall = time.perf_counter() - t_begin
        return AsyncEpisodeReport(
            **tally.report(steps, reason, self.success(), wall), ticks_no_target=idle, duration_s=wall,
            chunks=int(q.chunks[0]), dropped=int(q.dropped[0]) + old_chunks, skipped=int(q.skipped[0]),
            latency_ms=_stats(times["policy"]), mode="sync" if cfg.sync else "async")
