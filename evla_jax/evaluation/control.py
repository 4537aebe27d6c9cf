"""The per-step control logic of the batch evaluator: action queues, query masks, ensemblers.

Written once as pure JAX on batched state and used by both rollout paths (the MuJoCo C loop on
the CPU calls `control_step` jitted between env steps; the MJX path calls it inside its
`lax.scan`). N environments step in lockstep:

  need   = active & (qpos >= qlen)            an env whose queue ran out (or at t = 0) asks
  pred   = policy(obs) for the WHOLE batch     only if any env asks (`lax.cond`), else skipped
  ensembler.step(state, pred, query=need)      per group of envs (see `Group`)
  queue  = where(need, out.actions, queue); qlen = max(out.horizon, 1); qpos = 0
  action = queue[qpos]; qpos += 1; steps += active

An env whose episode is done stops asking, stops counting steps and gets an idle action: zero
for delta actions, its last executed action for absolute poses (the env latches done / success,
so what it executes no longer matters, but it must stay a sane command).

Groups: one batch may hold several ensemblers, each over a contiguous slice of the envs (so a
whole sweep of one task compiles once); an "adahorizon" group's per-env thresholds are rows of
its state, so a threshold grid is a batch axis of the same compiled program.

Modelled inference latency (asynchronous inference, evla_jax/actions/async_queue.py): when any
group sets `latency_ticks`, the state carries an `AsyncQueue` (`ControlState.aq`) and each step
runs instead:

  arrivals of chunks requested `latency` ticks ago (aligned, horizon from arrival, seam cross-fade)
  need   = active & no chunk in flight & (actions left <= lead)   lead = latency (async) or 0 (sync)
  pred   = policy(obs) if any env asks; its ensembler output waits in flight; latency-0 ones arrive
  action = the next queued action, or a hold when the queue is empty (a tick with no new target)

Latencies, sync / async and the seam settings are per-env state rows, so a latency sweep is one
compiled program; with latency 0 the actions are exactly those of the synchronous path. `steps`
then counts active ticks (the episode's duration, holds included), `idle_ticks(cs)` the active
ticks with no new target.
This file knows nothing of environments, models or files.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from evla_jax.actions import async_queue as aql
from evla_jax.actions import ensemblers as ens_lib
from evla_jax.actions.ensemblers import ChunkPrediction, Ensembler


@dataclasses.dataclass(frozen=True, eq=False)
class Group:
    """`size` consecutive envs driven by one ensembler; `thresholds` ("size" floats) sets the
    adahorizon threshold per env (None: the ensembler's own).

    Modelled latency (None: the synchronous evaluator, no latency): `latency_ticks` (an int or
    "size" ints) ticks from a chunk's observation to its arrival; `asynchronous` (a bool or
    "size" bools) asks ahead (lead = latency) instead of when the queue is empty; `fade_steps`,
    `max_age_ticks`: the seam cross-fade length and the age bound (async_queue.py)."""

    ensembler: Ensembler
    size: int
    thresholds: tuple[float, ...] | None = None
    latency_ticks: int | tuple[int, ...] | None = None
    asynchronous: bool | tuple[bool, ...] = False
    fade_steps: int = aql.DEFAULT_FADE_STEPS
    max_age_ticks: int = aql.DEFAULT_MAX_AGE_TICKS

    def __post_init__(self):
        if self.size < 1:
            raise ValueError(f"group of {self.size} envs: need at least 1")
        for name in ("latency_ticks", "asynchronous"):
            v = getattr(self, name)
            if isinstance(v, (tuple, list)) and len(v) != self.size:
                raise ValueError(f"{len(v)} values of {name} for a group of {self.size} envs: give one "
                                 f"per env or a single value")
        lat = self.latency_ticks
        if lat is not None and any(isinstance(x, bool) or int(x) != x or x < 0
                                   for x in (lat if isinstance(lat, (tuple, list)) else (lat,))):
            raise ValueError(f"latency_ticks={lat!r}: whole control ticks >= 0 (async_queue.ticks_of_ms "
                             f"converts ms)")
        if lat is None and self.asynchronous not in (False, ()) and any(np.atleast_1d(self.asynchronous)):
            raise ValueError("asynchronous=True needs latency_ticks (the modelled inference latency)")
        if self.fade_steps < 0 or self.max_age_ticks < 0:
            raise ValueError(f"fade_steps={self.fade_steps}, max_age_ticks={self.max_age_ticks}: both >= 0")
        if self.thresholds is not None:
            if self.ensembler.name != "adahorizon":
                raise ValueError(f"thresholds only apply to adahorizon, not {self.ensembler.name!r}")
            if len(self.thresholds) != self.size:
                raise ValueError(f"{len(self.thresholds)} thresholds for a group of {self.size} envs")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ControlState:
    """ens: one ensembler state per group; queue "N K D" the chunk being executed; qlen "N" its
    horizon; qpos "N" the next index to execute; active "N" episode still running;
    steps "N" actions executed while active; queries "N" chunks taken; last "N D" the last
    action executed while active; aq: the AsyncQueue of a modelled-latency run (None without
    one; with one, queue / qlen / qpos / last mirror it and steps counts active ticks)."""

    ens: tuple[Any, ...]
    queue: jax.Array
    qlen: jax.Array
    qpos: jax.Array
    active: jax.Array
    steps: jax.Array
    queries: jax.Array
    last: jax.Array
    aq: Any = None


def num_envs(groups: Sequence[Group]) -> int:
    return sum(g.size for g in groups)


def init_control(groups: Sequence[Group], chunk_len: int, action_dim: int) -> ControlState:
    states = []
    for g in groups:
        s = g.ensembler.init(g.size)
        if g.thresholds is not None:
            s = ens_lib.with_thresholds(s, np.asarray(g.thresholds, np.float32))
        states.append(s)
    n = num_envs(groups)
    return ControlState(ens=tuple(states), queue=jnp.zeros((n, chunk_len, action_dim), jnp.float32),
                        qlen=jnp.zeros((n,), jnp.int32), qpos=jnp.zeros((n,), jnp.int32),
                        active=jnp.ones((n,), bool), steps=jnp.zeros((n,), jnp.int32),
                        queries=jnp.zeros((n,), jnp.int32), last=jnp.zeros((n, action_dim), jnp.float32),
                        aq=_init_async(groups, chunk_len, action_dim))


def _per_env(groups: Sequence[Group], field: str, default) -> np.ndarray:
    rows = []
    for g in groups:
        v = getattr(g, field)
        v = default if v is None else v
        rows.append(np.broadcast_to(np.asarray(v), (g.size,)))
    return np.concatenate(rows)


def _init_async(groups: Sequence[Group], chunk_len: int, action_dim: int):
    """The AsyncQueue when any group models a latency, else None (the synchronous path)."""
    if all(g.latency_ticks is None for g in groups):
        return None
    latency = _per_env(groups, "latency_ticks", 0).astype(np.int32)
    lead = np.where(_per_env(groups, "asynchronous", False).astype(bool), latency, 0)
    return aql.init(num_envs(groups), chunk_len, action_dim, lead=lead, latency=latency,
                    max_age=_per_env(groups, "max_age_ticks", 0), fade_steps=_per_env(groups, "fade_steps", 0))


def idle_ticks(cs: ControlState):
    """"N" active ticks with no new target (holds) of a modelled-latency run; None when sync."""
    return None if cs.aq is None else cs.aq.ticks - cs.aq.fresh


def needs_query(cs: ControlState) -> jax.Array:
    return cs.active & (cs.qpos >= cs.qlen)


def mark_done(cs: ControlState, done) -> ControlState:
    """Envs whose episode ended stop counting (done "N" bool, latched by the env)."""
    return dataclasses.replace(cs, active=cs.active & ~jnp.asarray(done, bool))


def restart(groups: Sequence[Group], cs: ControlState, mask, new_task=None) -> ControlState:
    """Start a new episode in the envs of `mask` ("N" bool): empty queue, counters zero, the
    ensembler's episode reset (and its task reset where `new_task` is True). For runners whose
    envs start episodes at different times (LIBERO's workers)."""
    mask = jnp.asarray(mask, bool)
    new_task = jnp.zeros_like(mask) if new_task is None else jnp.asarray(new_task, bool) & mask
    states, a = [], 0
    for g, s in zip(groups, cs.ens):
        b = a + g.size
        s = g.ensembler.reset(s, mask[a:b])
        states.append(g.ensembler.reset_task(s, new_task[a:b]))
        a = b
    zero = lambda x: jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), jnp.zeros_like(x), x)
    aq = None if cs.aq is None else aql.reset(cs.aq, mask)
    return dataclasses.replace(cs, ens=tuple(states), qlen=zero(cs.qlen), qpos=zero(cs.qpos),
                               active=cs.active | mask, steps=zero(cs.steps), queries=zero(cs.queries),
                               last=zero(cs.last), aq=aq)


def _slice(pred: ChunkPrediction, a: int, b: int) -> ChunkPrediction:
    return jax.tree_util.tree_map(lambda x: x[a:b], pred)


def _ensemble(groups: Sequence[Group], cs: ControlState, pred: ChunkPrediction, need):
    """Each group's ensembler on its slice: (states, actions "N K D", horizon "N" (>= 1 where
    queried, else 0), mad "N K")."""
    states, actions, horizons, mads = [], [], [], []
    a = 0
    for g, s in zip(groups, cs.ens):
        b = a + g.size
        s, out = g.ensembler.step(s, _slice(pred, a, b), need[a:b])
        states.append(s)
        actions.append(out.actions)
        horizons.append(out.horizon)
        mads.append(out.mad)
        a = b
    new_actions = jnp.concatenate(actions).astype(jnp.float32)
    horizon = jnp.where(need, jnp.maximum(jnp.concatenate(horizons), 1), 0).astype(jnp.int32)
    mad = jnp.concatenate(mads).astype(jnp.float32)
    return states, new_actions, horizon, mad


def apply_prediction(groups: Sequence[Group], cs: ControlState, pred: ChunkPrediction, need,
                     absolute: bool = False):
    """Feed `pred` ("N K D", unnormalized) to each group's ensembler for the envs in `need`,
    refill their queues, and pop this step's action. Returns (state, action "N D", log) with
    log = dict(query "N" bool, horizon "N" int32 (0 where not queried), mad "N K")."""
    states, new_actions, horizon, mad = _ensemble(groups, cs, pred, need)
    queue = jnp.where(need[:, None, None], new_actions, cs.queue)
    qlen = jnp.where(need, horizon, cs.qlen)
    qpos = jnp.where(need, 0, cs.qpos)
    K = queue.shape[1]
    action = jnp.take_along_axis(queue, jnp.clip(qpos, 0, K - 1)[:, None, None], axis=1)[:, 0]
    idle = cs.last if absolute else jnp.zeros_like(cs.last)
    action = jnp.where(cs.active[:, None], action, idle)
    cs = dataclasses.replace(cs, ens=tuple(states), queue=queue, qlen=qlen,
                             qpos=qpos + cs.active.astype(jnp.int32),
                             steps=cs.steps + cs.active.astype(jnp.int32),
                             queries=cs.queries + need.astype(jnp.int32), last=action)
    return cs, action, {"query": need, "horizon": horizon, "mad": jnp.where(need[:, None], mad, 0.0)}


def control_step(groups: Sequence[Group], policy_apply: Callable, params, cs: ControlState, obs: dict,
                 ctx: dict, done=None, absolute: bool = False):
    """One control step for the batch: mark finished envs, query the policy if any env needs a
    chunk, return (state, action "N D", log). `policy_apply(params, obs, ctx) -> ChunkPrediction`
    is pure; it runs on the whole batch (lockstep) and only the envs that asked take its chunk."""
    if done is not None:
        cs = mark_done(cs, done)
    if cs.aq is not None:
        return _async_step(groups, policy_apply, params, cs, obs, ctx, absolute)
    need = needs_query(cs)
    pred = _maybe_predict(policy_apply, params, obs, ctx, need)
    return apply_prediction(groups, cs, pred, need, absolute)


def _maybe_predict(policy_apply, params, obs, ctx, need):
    shape = jax.eval_shape(lambda: policy_apply(params, obs, ctx))
    zeros = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shape)
    return jax.lax.cond(jnp.any(need), lambda: policy_apply(params, obs, ctx), lambda: zeros)


def _async_step(groups, policy_apply, params, cs: ControlState, obs, ctx, absolute):
    """control_step with a modelled latency (module docstring): the chunk of a request made at
    tick t is computed from tick t's observation and handed to the queue at t + latency."""
    t = jnp.asarray(ctx["t"], jnp.int32)
    aq, arrived = aql.deliver_due(cs.aq, t)
    need = aql.wants_chunk(aq, cs.active)
    pred = _maybe_predict(policy_apply, params, obs, ctx, need)
    states, new_actions, horizon, mad = _ensemble(groups, cs, pred, need)
    aq = aql.request(aq, need, t, new_actions, horizon)
    aq, now = aql.deliver_due(aq, t)  # zero-latency requests
    aq, action, fresh = aql.pop(aq, cs.active, absolute)
    act = cs.active.astype(jnp.int32)
    cs = dataclasses.replace(cs, ens=tuple(states), queue=aq.actions, qlen=aq.qlen, qpos=aq.qpos,
                             steps=cs.steps + act, queries=cs.queries + need.astype(jnp.int32),
                             last=action, aq=aq)
    log = {"query": need, "horizon": horizon, "mad": jnp.where(need[:, None], mad, 0.0), "fresh": fresh,
           "dropped": arrived["dropped"] | now["dropped"]}
    return cs, action, log
