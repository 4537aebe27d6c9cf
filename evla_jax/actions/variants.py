"""Ensembler variants beside the paper's (issue 40): AdaHorizon judged in the units the model
learns in, and ACT / CogACT with parameters that are not degenerate at a small arm's action scale.

Why: the paper's thresholds (0.03 / 0.06, mean |cont - disc| over all 7 dims in RAW units) come
from LIBERO, whose delta actions span about +-1. This arm's q01..q99 span 0.03-0.05 m per axis, so
a raw MAD of 0.03 is reached only when the heads disagree on the gripper (0..1) or on yaw: the
paper's rule becomes a gripper-disagreement detector (docs/evidence.md section 3.3).

  adahorizon_norm   Algorithm 1 (adahorizon.horizon_rule, the same prefix rule and counters) on
                    m_t = mean over the D-1 pose dims of |cont - disc| / s_d, s = (q99 - q01) / 2
                    (the dataset's BOUNDS_Q99 statistics: a difference in the model's normalized
                    units, unclipped), the gripper (last dim, raw 0..1) judged on its own:
                    G_t = |cont_g - disc_g| > gripper_threshold (0.5: with both in [0, 1], the two
                    heads are on opposite sides of 0.5, one says open and the other closed);
                    gripper_threshold=None leaves the gripper out.
                      step t extends the horizon  iff  m_t < threshold and not G_t
                      step t counts to a replan   iff  m_t > replan_threshold or G_t
                    Defaults 0.03 / 0.06: the paper's numbers read in normalized units (LIBERO's
                    translation half-ranges are about 0.85, so there the two readings nearly
                    coincide); meant to be replaced by thresholds calibrated on validation
                    episodes (calibrate.py). source="disc" (default) executes the discrete chunk
                    as the paper does, source="cont" the continuous one. EnsembleOutput.mad is m
                    (what the thresholds are compared with, so the Calibrator reads it directly).
  act_decay         ACT temporal ensembling (ensemblers._history, weights exp(-m i), i = 0 the
                    oldest) with m = span / (K - 1), span 0.99: the oldest-to-newest weight ratio
                    e^0.99 ~= 2.7 that ACT's m = 0.01 gives over its 100-step chunks. m = 0.01
                    over K = 8 predictions gives 1.07: a plain average.
  cogact_norm       CogACT adaptive ensembling with cos(a_i, a_ref) over the NORMALIZED pose dims
                    n = 2 (x - q01) / (q99 - q01) - 1 (the gripper, a 0/1 value that dominates a raw
                    cosine of ~0.005 m deltas, left out), alpha = 1.0: a prediction orthogonal to
                    the newest weighs e^-1 of one aligned with it (alpha 0.1: e^-0.1, uniform).

q01 / q99 are tuples of D floats (the gripper's entries are ignored); registry.resolve_options
fills them from a checkpoint's statistics. Pure and jittable like ensemblers.py; this file knows
nothing of models, statistics files or environments.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from evla_jax.actions import adahorizon as ada
from evla_jax.actions import ensemblers as E

STATS_KEYS = ("q01", "q99")


def _stats(name: str, q01, q99, D: int):
    """(lo "D-1", half-range "D-1") float32 NumPy from the dataset's q01 / q99 (D values each)."""
    if q01 is None or q99 is None:
        raise ValueError(
            f"{name} needs the dataset's action statistics q01= and q99= (D={D} floats each): pass "
            f"them, or build it with registry.build(..., q01=, q99=) which takes them from the "
            f"checkpoint (benchmarks/evidence.py and evla_jax/export.py do)")
    lo, hi = (np.asarray(x, np.float64).reshape(-1) for x in (q01, q99))
    if lo.shape != (D,) or hi.shape != (D,):
        raise ValueError(f"{name}: q01 / q99 have {lo.size} / {hi.size} values, the actions {D} dims")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi[:-1] > lo[:-1])):
        raise ValueError(f"{name}: q01={lo.tolist()} q99={hi.tolist()} must be finite with q99 > q01 on every "
                         f"pose dim (were these statistics computed on an empty or constant dataset?)")
    return lo[:-1].astype(np.float32), ((hi[:-1] - lo[:-1]) / 2.0).astype(np.float32)


def normalized_pose_mad(cont, disc, half_range):
    """mean over the D-1 pose dims of |cont - disc| / half_range (the difference in normalized
    units), any leading shape; the sum is unrolled as in adahorizon.chunk_mad."""
    cont = jnp.asarray(cont, jnp.float32)
    disc = jnp.asarray(disc, jnp.float32)
    P = cont.shape[-1] - 1
    terms = [jnp.abs(cont[..., d] - disc[..., d]) / float(half_range[d]) for d in range(P)]
    return functools.reduce(jnp.add, terms) / P


def make_adahorizon_norm(
    chunk_len: int = 8,
    action_dim: int = 7,
    q01=None,
    q99=None,
    threshold: float = 0.03,
    replan_threshold: float = 0.06,
    gripper_threshold: float | None = 0.5,
    min_actions: int = 4,
    max_replan_count: int = 8,
    next_task_thresh: int = 2,
    source: str = "disc",
) -> E.Ensembler:
    K, D = chunk_len, action_dim
    if D < 2:
        raise ValueError(f"adahorizon_norm needs pose dims plus a gripper (action_dim >= 2), got {D}")
    if source not in ("cont", "disc"):
        raise ValueError(f"adahorizon_norm: source={source!r} must be 'disc' (the paper) or 'cont'")
    if gripper_threshold is not None and not float(gripper_threshold) >= 0.0:
        raise ValueError(f"adahorizon_norm: gripper_threshold={gripper_threshold!r} must be >= 0 or None "
                         f"(None: the gripper is left out)")
    _, half = _stats("adahorizon_norm", q01, q99, D)
    config = ada.AdaHorizonConfig(
        float(threshold), float(replan_threshold), min_actions, max_replan_count, next_task_thresh
    )
    config.check(K)
    gthr = None if gripper_threshold is None else float(gripper_threshold)

    def init(batch):
        return E.AdaHorizonEnsState(
            counters=ada.AdaHorizonState.zeros((batch,)),
            threshold=jnp.full((batch,), config.threshold, jnp.float32),
            replan_threshold=jnp.full((batch,), config.replan_threshold, jnp.float32),
        )

    def one(m, g, ctr, thr, rthr):
        grip = jnp.zeros_like(m, bool) if gthr is None else g > gthr
        return ada.horizon_rule((m < thr) & ~grip, (m > rthr) | grip, ctr, config)

    def step(state, pred, query=None):
        cont, disc, _, query, _ = E._prepare(pred, query, K, D)
        m = normalized_pose_mad(cont, disc, half)  # "B K"
        g = jnp.abs(cont[..., -1] - disc[..., -1])
        horizon, ctr = jax.vmap(one)(m, g, state.counters, state.threshold, state.replan_threshold)
        state = dataclasses.replace(state, counters=E._pick(query, ctr, state.counters))
        horizon = jnp.where(query, horizon, 0).astype(jnp.int32)
        actions = disc if source == "disc" else cont
        return state, E.EnsembleOutput(actions=actions, horizon=horizon, mad=m)

    def reset(state, done):
        done = E._mask(done, state.threshold.shape[0])
        return dataclasses.replace(state, counters=E._pick(done, ada.reset_episode(state.counters), state.counters))

    def reset_task(state, mask):
        mask = E._mask(mask, state.threshold.shape[0])
        return dataclasses.replace(state, counters=E._pick(mask, ada.reset_task(state.counters), state.counters))

    return E.Ensembler("adahorizon_norm", (), init, step, reset, reset_task)


def act_decay_m(chunk_len: int, span: float = 0.99) -> float:
    """ACT's weight decay for K stored predictions with the oldest-to-newest ratio e^span."""
    return float(span) / max(1, int(chunk_len) - 1)


def make_act_decay(chunk_len: int = 8, action_dim: int = 7, span: float = 0.99, source: str = "cont") -> E.Ensembler:
    if not (math.isfinite(float(span)) and float(span) >= 0.0):
        raise ValueError(f"act_decay: span={span!r} must be >= 0 (log of the oldest-to-newest weight ratio)")
    m = act_decay_m(chunk_len, span)
    ens = E._history("act_decay", chunk_len, action_dim, source, lambda p, ref, j: m * j)
    return ens


def make_cogact_norm(chunk_len: int = 8, action_dim: int = 7, q01=None, q99=None, alpha: float = 1.0,
                     source: str = "cont") -> E.Ensembler:
    D = action_dim
    if D < 2:
        raise ValueError(f"cogact_norm needs pose dims plus a gripper (action_dim >= 2), got {D}")
    lo, half = _stats("cogact_norm", q01, q99, D)
    alpha = float(alpha)
    center = lo + half  # n = (x - center) / half == 2 (x - q01) / (q99 - q01) - 1

    def norm(x):
        return [(x[..., d] - float(center[d])) / float(half[d]) for d in range(D - 1)]

    def logits(p, ref, j):
        a, b = norm(p), norm(ref)
        dot = functools.reduce(jnp.add, [x * y for x, y in zip(a, b)])
        na = jnp.sqrt(functools.reduce(jnp.add, [x * x for x in a]))
        nb = jnp.sqrt(functools.reduce(jnp.add, [y * y for y in b]))
        return alpha * dot / (na * nb + 1e-7)

    return E._history("cogact_norm", chunk_len, action_dim, source, logits)
