"""Asynchronous inference: an action queue that asks for the next chunk before it runs dry.

One implementation, pure JAX on batched state ("N" envs, jittable, fixed shapes), used by the
batch evaluator (evaluation/control.py, with a MODELLED latency in control ticks per env), the
real-arm controller and the simulated arm (deploy/async_controller.py, with the policy running
in a thread and its chunk handed in when it arrives). Time is counted in control ticks.

The rules (every number is per env):

  request   A new chunk is asked for when none is in flight and the actions left in the queue
            cover the expected latency: `pending == False and qlen - qpos <= lead`.
            Synchronous inference is `lead = 0` (ask when the queue is empty, hold while
            waiting); asynchronous is `lead = expected latency in ticks`. The observation is
            taken at the request tick (`obs_tick`); `since` counts the actions EXECUTED after it.
  arrival   The chunk (K actions, its ensembler's horizon h >= 1, both computed from that
            observation) arrives at tick `tick`. The evaluator models it as arriving
            `latency` ticks after the request (`deliver_due`); the controller calls `receive`.
  drop      A chunk is dropped (the queue is left as it was, a new request follows) when it is
            older than the bound, `tick - obs_tick > max_age`, or when nothing of it is left
            after alignment (`since >= K`).
  align     Action i of the chunk was planned for the i-th action executed after its
            observation, so the `e = since` actions that ran meanwhile are skipped:
            aligned = chunk[e:]. Executed actions, not ticks, are counted: a tick on which the
            arm held moved nothing, so it consumes no planned action (sync mode never skips).
  horizon   AdaHorizon's horizon counts from the arrival: the new queue is
            aligned[:n], n = min(max(h, 1), K - e).
  seam      The old queue's r = qlen - qpos unexecuted actions overlap the new ones in time.
            Over F = min(fade_steps, r, n) steps the two are cross-faded linearly:
              q_i = (1 - w_i) * old[qpos + i] + w_i * aligned[i],  w_i = (i + 1) / (F + 1),
            i < F; then aligned[i] for F <= i < n. The gripper dimension (`gripper_dim`, a
            binary open/close command) is never blended: it takes the new chunk's value.
            Angles are blended as plain numbers (right for delta actions; absolute Euler angles
            near +-pi would need a wrap, which no dataset here has).
  pop       Each tick an active env executes queue[qpos] if qpos < qlen (a "fresh" target),
            else it HOLDS: delta actions hold with a zero pose delta and the last gripper
            command, absolute actions repeat the last executed one. Envs whose episode is done
            get the evaluator's idle action (zeros for deltas, the last action for absolute).

Slew limits are not this file's business: the arm's safety filter (deploy/safety.py, per-step
joint change) and the firmware's slew limit act on every command after it, and the seam's
cross-fade only makes steps smaller. With latency 0 and lead 0 the queue is exactly the
synchronous one of control.py (tests/evaluation/test_async_control.py checks it).
This file knows nothing of models, ensemblers, environments, threads or clocks.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

Array = Any
DEFAULT_FADE_STEPS = 2
DEFAULT_MAX_AGE_TICKS = 16  # 1.6 s at the 10 Hz control rate


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class AsyncQueue:
    """Per env ("N" leading axis). Queue: actions "N K D", qlen, qpos, last "N D" (the last
    fresh action executed). Pipeline: pending (a request is in flight), obs_tick (its
    observation's tick), since (actions executed after that observation), inflight "N K D" and
    inflight_len (the evaluator's modelled chunk in flight; unused by the controller).
    Settings (rows, so a sweep varies them without recompiling): lead, latency, max_age,
    fade_steps (int32). Counters: ticks (active ticks), fresh (active ticks with a new target),
    dropped (chunks dropped), skipped (planned actions skipped by alignment), chunks (accepted)."""

    actions: Array
    qlen: Array
    qpos: Array
    last: Array
    pending: Array
    obs_tick: Array
    since: Array
    inflight: Array
    inflight_len: Array
    lead: Array
    latency: Array
    max_age: Array
    fade_steps: Array
    ticks: Array
    fresh: Array
    dropped: Array
    skipped: Array
    chunks: Array


def _row(x, n, name, lo=0):
    try:
        v = np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError, TypeError):
        v = None  # traced: checked by whoever made it
    if v is not None:
        if v.dtype.kind not in "iub" and np.any(v != np.round(v)):
            raise ValueError(f"async queue {name}={x!r} must be whole control ticks (int)")
        if np.any(v < lo):
            raise ValueError(f"async queue {name}={x!r} must be >= {lo}")
        if v.ndim > 1 or (v.ndim == 1 and v.shape[0] != n):
            raise ValueError(f"async queue {name} has shape {v.shape}: give a scalar or one value per env ({n},)")
    return jnp.broadcast_to(jnp.asarray(x, jnp.int32), (n,))


def init(n: int, chunk_len: int, action_dim: int, lead=0, latency=0, max_age=DEFAULT_MAX_AGE_TICKS,
         fade_steps=DEFAULT_FADE_STEPS) -> AsyncQueue:
    """An empty queue for n envs. lead / latency / max_age / fade_steps: ticks, scalar or "N"."""
    if n < 1 or chunk_len < 1 or action_dim < 1:
        raise ValueError(f"async queue of n={n} envs, chunk_len={chunk_len}, action_dim={action_dim}: all >= 1")
    zi = jnp.zeros((n,), jnp.int32)
    zq = jnp.zeros((n, chunk_len, action_dim), jnp.float32)
    return AsyncQueue(actions=zq, qlen=zi, qpos=zi, last=jnp.zeros((n, action_dim), jnp.float32),
                      pending=jnp.zeros((n,), bool), obs_tick=zi, since=zi, inflight=zq, inflight_len=zi,
                      lead=_row(lead, n, "lead"), latency=_row(latency, n, "latency"),
                      max_age=_row(max_age, n, "max_age"), fade_steps=_row(fade_steps, n, "fade_steps"),
                      ticks=zi, fresh=zi, dropped=zi, skipped=zi, chunks=zi)


def _sel(mask, new, old):
    mask = jnp.asarray(mask, bool)
    return jnp.where(mask.reshape(mask.shape + (1,) * (jnp.ndim(new) - 1)), new, old)


def left(q: AsyncQueue) -> Array:
    """Actions left in each env's queue ("N" int32)."""
    return jnp.maximum(q.qlen - q.qpos, 0)


def wants_chunk(q: AsyncQueue, active) -> Array:
    """"N" bool: the envs that should take an observation and ask for a chunk now."""
    return jnp.asarray(active, bool) & ~q.pending & (left(q) <= q.lead)


def request(q: AsyncQueue, mask, tick, actions=None, horizon=None) -> AsyncQueue:
    """Mark a request (observation taken at `tick`) for the envs of `mask`. The evaluator, which
    computes the chunk at once, passes it (actions "N K D", horizon "N") to be held in flight."""
    mask = jnp.asarray(mask, bool)
    tick = jnp.broadcast_to(jnp.asarray(tick, jnp.int32), mask.shape)
    q = dataclasses.replace(q, pending=q.pending | mask, obs_tick=jnp.where(mask, tick, q.obs_tick),
                            since=jnp.where(mask, 0, q.since))
    if actions is not None:
        h = jnp.asarray(horizon, jnp.int32)
        q = dataclasses.replace(q, inflight=_sel(mask, jnp.asarray(actions, jnp.float32), q.inflight),
                                inflight_len=jnp.where(mask, h, q.inflight_len))
    return q


def align(chunk, horizon, elapsed):
    """(aligned "N K D", n "N"): chunk[e:] shifted to the front (zero-padded) and the number of
    its actions to queue, n = min(max(h, 1), K - e), 0 when e >= K."""
    chunk = jnp.asarray(chunk, jnp.float32)
    K = chunk.shape[1]
    e = jnp.asarray(elapsed, jnp.int32)
    idx = jnp.arange(K)[None, :] + e[:, None]  # "N K"
    aligned = jnp.take_along_axis(chunk, jnp.clip(idx, 0, K - 1)[..., None], axis=1)
    aligned = jnp.where((idx < K)[..., None], aligned, 0.0)
    n = jnp.clip(jnp.minimum(jnp.maximum(jnp.asarray(horizon, jnp.int32), 1), K - e), 0, K)
    return aligned, n


def seam(old, old_pos, old_left, new, new_len, fade_steps, gripper_dim: int | None = -1):
    """The new queue "N K D": the first F = min(fade_steps, old_left, new_len) actions of `new`
    cross-faded with old[old_pos:] (weights w_i = (i+1)/(F+1) on the new one), the rest `new`;
    the gripper dimension is `new`'s throughout (None: blend every dimension)."""
    old = jnp.asarray(old, jnp.float32)
    new = jnp.asarray(new, jnp.float32)
    K, D = new.shape[1], new.shape[2]
    F = jnp.minimum(jnp.minimum(jnp.asarray(fade_steps, jnp.int32), old_left), new_len)  # "N"
    i = jnp.arange(K)[None, :]
    w = (i + 1).astype(jnp.float32) / (F[:, None] + 1).astype(jnp.float32)  # "N K"
    idx = jnp.clip(i + jnp.asarray(old_pos, jnp.int32)[:, None], 0, K - 1)
    old_al = jnp.take_along_axis(old, idx[..., None], axis=1)
    blended = (1.0 - w[..., None]) * old_al + w[..., None] * new
    fade = jnp.broadcast_to((i < F[:, None])[..., None], new.shape)
    if gripper_dim is not None:
        fade = fade & (jnp.arange(D) != gripper_dim % D)[None, None, :]
    return jnp.where(fade, blended, new)


def receive(q: AsyncQueue, mask, actions, horizon, tick, gripper_dim: int | None = -1):
    """The chunk requested at q.obs_tick arrives at `tick` for the envs of `mask` (which must be
    pending). Returns (queue, info) with info = dict(accepted, dropped) "N" bool: accepted
    chunks replace the queue (aligned, horizon from arrival, seam cross-faded); dropped ones
    (older than max_age, or all elapsed) leave it as it was."""
    mask = jnp.asarray(mask, bool) & q.pending
    tick = jnp.asarray(tick, jnp.int32)
    aligned, n = align(actions, horizon, q.since)
    stale = (tick - q.obs_tick) > q.max_age
    ok = mask & ~stale & (n > 0)
    drop = mask & ~ok
    merged = seam(q.actions, q.qpos, left(q), aligned, n, q.fade_steps, gripper_dim)
    q = dataclasses.replace(
        q, actions=_sel(ok, merged, q.actions), qlen=jnp.where(ok, n, q.qlen), qpos=jnp.where(ok, 0, q.qpos),
        pending=q.pending & ~mask, dropped=q.dropped + drop.astype(jnp.int32),
        skipped=q.skipped + jnp.where(ok, q.since, 0), chunks=q.chunks + ok.astype(jnp.int32))
    return q, {"accepted": ok, "dropped": drop}


def due(q: AsyncQueue, tick) -> Array:
    """"N" bool: modelled arrivals now (pending and `latency` ticks since the observation)."""
    return q.pending & (jnp.asarray(tick, jnp.int32) - q.obs_tick >= q.latency)


def deliver_due(q: AsyncQueue, tick, gripper_dim: int | None = -1):
    """The evaluator's modelled latency: `receive` the in-flight chunks that are due now."""
    return receive(q, due(q, tick), q.inflight, q.inflight_len, tick, gripper_dim)


def pop(q: AsyncQueue, active, absolute: bool = False, gripper_dim: int | None = -1):
    """This tick's action "N D" and fresh "N" bool (a new target from the queue, else a hold;
    see the module docstring), with the queue advanced and the counters updated."""
    active = jnp.asarray(active, bool)
    K, D = q.actions.shape[1], q.actions.shape[2]
    fresh = active & (q.qpos < q.qlen)
    nxt = jnp.take_along_axis(q.actions, jnp.clip(q.qpos, 0, K - 1)[:, None, None], axis=1)[:, 0]
    if absolute:
        hold, idle = q.last, q.last
    else:
        keep = jnp.zeros((D,), bool) if gripper_dim is None else jnp.arange(D) == gripper_dim % D
        hold, idle = jnp.where(keep[None], q.last, 0.0), jnp.zeros_like(q.last)
    action = jnp.where(fresh[:, None], nxt, jnp.where(active[:, None], hold, idle))
    f = fresh.astype(jnp.int32)
    q = dataclasses.replace(q, qpos=q.qpos + f, last=jnp.where(fresh[:, None], nxt, q.last),
                            since=q.since + (f * q.pending.astype(jnp.int32)),
                            ticks=q.ticks + active.astype(jnp.int32), fresh=q.fresh + f)
    return q, action, fresh


def clear(q: AsyncQueue, mask) -> AsyncQueue:
    """Drop the queue and forget the request in flight for the envs of `mask` (the camera went
    stale, IK refused a target): the next tick holds and asks again. Counters are kept."""
    mask = jnp.asarray(mask, bool)
    return dataclasses.replace(q, qlen=jnp.where(mask, 0, q.qlen), qpos=jnp.where(mask, 0, q.qpos),
                               pending=q.pending & ~mask)


def reset(q: AsyncQueue, mask) -> AsyncQueue:
    """New episodes in the envs of `mask`: empty queue, nothing in flight, counters zero
    (settings kept)."""
    mask = jnp.asarray(mask, bool)
    z = lambda x: _sel(mask, jnp.zeros_like(x), x)
    return dataclasses.replace(q, actions=z(q.actions), qlen=z(q.qlen), qpos=z(q.qpos), last=z(q.last),
                               pending=q.pending & ~mask, obs_tick=z(q.obs_tick), since=z(q.since),
                               inflight=z(q.inflight), inflight_len=z(q.inflight_len), ticks=z(q.ticks),
                               fresh=z(q.fresh), dropped=z(q.dropped), skipped=z(q.skipped), chunks=z(q.chunks))


def ticks_of_ms(ms, hz: float = 10.0) -> int:
    """A latency in ms as control ticks at `hz`: the first tick at or after the chunk is there,
    ceil(ms * hz / 1000) (0, 50, 100, 200, 400 ms at 10 Hz -> 0, 1, 1, 2, 4)."""
    if ms < 0 or hz <= 0:
        raise ValueError(f"latency {ms} ms at {hz} Hz: need ms >= 0 and hz > 0")
    return int(np.ceil(round(ms * hz / 1000.0, 9)))
