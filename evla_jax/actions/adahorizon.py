"""AdaHorizon (paper Algorithm 1): how many discrete actions of one chunk to execute.

The model emits a discrete chunk and a continuous chunk in one forward pass. Their mean absolute
difference per step (MAD, over all D action dims, in UNNORMALIZED units) measures uncertainty:

  mad_t    = mean_d |cont_t,d - disc_t,d|
  horizon  = min_actions, then extended over t = min_actions .. T-1 (0-based) while
             mad_t < threshold (stop at the first step that fails).
  replan   : if some mad_t > replan_threshold for t < min_actions (and min_actions > 1),
             replan_ctr += 1; max_replan_ctr = max(max_replan_ctr, replan_ctr).
  if max_replan_ctr >= max_replan_count and replan_ctr >= next_task_thresh:
             horizon = T (the whole discrete chunk).

The caller executes `actions[:horizon]` (the discrete chunk) open loop, then queries again.

Everything here is a pure function of fixed-shape arrays, for ONE environment; `jax.vmap` it
over a batch of environments. Every config field is a pytree leaf, so a sweep can vmap over
`threshold` (or any other field) as well. This file knows nothing of models, normalization or
batching across environments (see ensemblers.py for that).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

Array = Any


def _concrete(x):
    """The values of x as a NumPy array if they are known now (numbers, NumPy or JAX arrays
    outside tracing), else None (tracers, and the placeholders pytree utilities insert)."""
    try:
        v = np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError, TypeError):
        return None  # a tracer inside jit / vmap
    return v if v.dtype.kind in "biuf" else None


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class AdaHorizonConfig:
    """The authors' defaults (SPEC section 3). Every field is a leaf: floats may be arrays.

    threshold:         a step extends the horizon only if its mad < threshold.
    replan_threshold:  a mad > this in the first `min_actions` steps counts one replan.
    min_actions:       actions always executed (the paper's real-time floor, 4 of 8).
    max_replan_count:  the episode's highest replan count that arms the whole-chunk rule.
    next_task_thresh:  replans in this episode needed (with the above) to return the whole chunk.
    """

    threshold: Array = 0.03
    replan_threshold: Array = 0.06
    min_actions: Array = 4
    max_replan_count: Array = 8
    next_task_thresh: Array = 2

    def check(self, chunk_len: int | None = None) -> AdaHorizonConfig:
        """Raise a clear error for bad concrete values (traced values pass). Returns self.

        Not run in __init__: pytree utilities (tree_map, vmap's in_axes) rebuild this class with
        arbitrary leaves such as 0 or None, which must not raise."""
        for name in ("threshold", "replan_threshold"):
            v = _concrete(getattr(self, name))
            if v is not None and not np.all(v >= 0.0):
                raise ValueError(
                    f"AdaHorizonConfig.{name}={getattr(self, name)!r} must be >= 0 (a mean "
                    f"absolute difference in unnormalized action units, e.g. 0.03)"
                )
        for name in ("min_actions", "max_replan_count", "next_task_thresh"):
            v = _concrete(getattr(self, name))
            if v is not None and (np.any(v != np.round(v)) or np.any(v < 0)):
                raise ValueError(
                    f"AdaHorizonConfig.{name}={getattr(self, name)!r} must be a non-negative integer"
                )
        v = _concrete(self.min_actions)
        if v is not None and np.any(v < 1):
            raise ValueError(
                f"AdaHorizonConfig.min_actions={self.min_actions!r} must be >= 1 (at least one "
                f"action is executed per query; the paper uses 4 of 8)"
            )
        if v is not None and chunk_len is not None and np.any(v > chunk_len):
            raise ValueError(
                f"AdaHorizonConfig.min_actions={self.min_actions!r} exceeds the chunk length "
                f"{chunk_len}; use min_actions <= {chunk_len}"
            )
        return self


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class AdaHorizonState:
    """Counters carried across the calls of one task (int32 scalars per environment).

    replan_ctr:      replans counted in the current episode (reset by `reset_episode`).
    max_replan_ctr:  highest replan_ctr seen in the current task (reset by `reset_task`).
    """

    replan_ctr: Array
    max_replan_ctr: Array

    @classmethod
    def zeros(cls, shape=()) -> AdaHorizonState:
        z = jnp.zeros(shape, jnp.int32)
        return cls(replan_ctr=z, max_replan_ctr=z)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class AdaHorizonOutput:
    """actions: "T D" the discrete chunk (execute actions[:horizon]); horizon: int32 in
    [min_actions, T]; mad: "T" float32 per-step mean absolute difference."""

    actions: Array
    horizon: Array
    mad: Array


def chunk_mad(cont: Array, disc: Array) -> Array:
    """Mean over the last (action) axis of |cont - disc|, float32. Any leading shape.

    The sum over D is unrolled into slices: XLA:CPU reduces a minor axis of 7 about twice as
    slowly (same result up to float32 summation order)."""
    cont = jnp.asarray(cont, jnp.float32)
    disc = jnp.asarray(disc, jnp.float32)
    diffs = [jnp.abs(cont[..., d] - disc[..., d]) for d in range(cont.shape[-1])]
    return functools.reduce(jnp.add, diffs) / cont.shape[-1]


def _check_chunks(cont, disc) -> None:
    if cont.ndim != 2 or cont.shape != disc.shape:
        raise ValueError(
            f"adahorizon takes one environment's chunks of shape (T, D); got cont {cont.shape} "
            f"and disc {disc.shape}. For a batch, jax.vmap(adahorizon, in_axes=(0, 0, 0, None))"
        )


def adahorizon(
    cont: Array,
    disc: Array,
    state: AdaHorizonState,
    config: AdaHorizonConfig = AdaHorizonConfig(),
) -> tuple[AdaHorizonOutput, AdaHorizonState]:
    """One AdaHorizon decision for one environment. cont, disc: "T D" unnormalized chunks."""
    cont = jnp.asarray(cont)
    disc = jnp.asarray(disc)
    _check_chunks(cont, disc)
    T = cont.shape[0]
    config.check(T)

    mad = chunk_mad(cont, disc)
    # NaN mads never count as a replan (a comparison with NaN is False), as in the paper's
    # Python; NaN after min_actions stops the horizon (mad < threshold is False).
    horizon, new_state = horizon_rule(mad < config.threshold, mad > config.replan_threshold, state, config)
    out = AdaHorizonOutput(actions=disc, horizon=horizon, mad=mad)
    return out, new_state


def horizon_rule(extend_ok: Array, over_replan: Array, state: AdaHorizonState,
                 config: AdaHorizonConfig) -> tuple[Array, AdaHorizonState]:
    """Algorithm 1's decision from per-step flags, for ONE environment: extend_ok "T" bool (step
    t may extend the horizon; the paper: mad_t < threshold), over_replan "T" bool (step t counts
    toward a replan; the paper: mad_t > replan_threshold). Only config's min_actions,
    max_replan_count and next_task_thresh are read. Returns (horizon int32, new counters).
    Shared by `adahorizon` and the variants of variants.py, so they differ only in the flags."""
    T = extend_ok.shape[0]
    t = jnp.arange(T)
    min_actions = jnp.asarray(config.min_actions, jnp.int32)
    head = t < min_actions
    replan = jnp.any(head & over_replan) & (min_actions > 1)
    replan_ctr = state.replan_ctr + replan.astype(jnp.int32)
    max_replan_ctr = jnp.maximum(state.max_replan_ctr, replan_ctr)
    whole_chunk = (max_replan_ctr >= config.max_replan_count) & (
        replan_ctr >= config.next_task_thresh
    )
    # Prefix rule: the first min_actions steps always count, then the leading run of extend_ok.
    ok = jnp.where(head, True, extend_ok)
    horizon = jnp.sum(jnp.cumprod(ok.astype(jnp.int32)))
    horizon = jnp.where(whole_chunk, T, horizon).astype(jnp.int32)
    return horizon, AdaHorizonState(replan_ctr=replan_ctr, max_replan_ctr=max_replan_ctr)


def reset_episode(state: AdaHorizonState) -> AdaHorizonState:
    """Start of a new episode of the same task: replan_ctr = 0, max_replan_ctr kept."""
    return AdaHorizonState(
        replan_ctr=jnp.zeros_like(state.replan_ctr), max_replan_ctr=state.max_replan_ctr
    )


def reset_task(state: AdaHorizonState) -> AdaHorizonState:
    """Start of a new task: both counters = 0."""
    return AdaHorizonState(
        replan_ctr=jnp.zeros_like(state.replan_ctr),
        max_replan_ctr=jnp.zeros_like(state.max_replan_ctr),
    )
