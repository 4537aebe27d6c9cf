"""One interface for every way of turning the model's chunks into the next actions to execute.

Both the evaluator and the deploy runtime drive an `Ensembler` the same way:

    ens = get_ensembler("adahorizon", threshold=0.03)    # or from a config mapping
    state = ens.init(batch)
    state, out = ens.step(state, ChunkPrediction(cont, disc, confidence), query)
    # env b executes out.actions[b, :out.horizon[b]] open loop, then queries again
    state = ens.reset(state, done)                        # per-env episode ends

Inputs are UNNORMALIZED chunks "B K D" (the caller unnormalizes the model's PolicyOutput; see
`ChunkPrediction.from_policy_output`). `query` "B" bool says which envs got a fresh prediction
this call; the other rows' state is left unchanged and their horizon is 0 (execute nothing;
their actions/mad rows are computed from `pred` but mean nothing). All `step`s are pure and
jittable; the state is a pytree of fixed-shape arrays.

Names (SPEC sections 3-4, paper Table IV; the one list of names, with the variants of
variants.py, is registry.py's):
  cont          the whole continuous (L1) chunk, horizon K.
  ar            the whole discrete chunk, horizon K.
  adahorizon    paper Algorithm 1 per env (adahorizon.py); thresholds live in the state ("B"),
                so a threshold grid or per-task calibrated thresholds are just state rows.
  act_temporal  ACT temporal ensembling, horizon 1 (query every step), weights exp(-m i) with
                i = 0 the OLDEST stored prediction of the step, m = 0.01.
  cogact        CogACT adaptive ensembling, horizon 1, weights exp(alpha cos(a_i, a_ref)) with
                the newest prediction as the reference, alpha = 0.1.
  hybridvla     HybridVLA confidence fusion per chunk step, horizon K.

Choices the SPEC leaves open (documented here, tested in tests/actions/test_ensemblers.py):
  * act_temporal / cogact keep the last K chunks in a fixed-size buffer, newest first; a chunk
    queried j calls ago predicts the current step at its index j. Fewer than K chunks (episode
    start, after `reset`): only the stored ones are averaged. The weights are normalised, so for
    ACT "i = 0 the oldest" is the same as weights proportional to exp(m * age).
    actions[:, k] is the same ensemble for step t+k over the predictions known now (k = 0 is the
    one executed); horizon is 1. Both read `source` = "cont" by default (Table IV:
    "COGAct (Use Cont-L1)"); pass source="disc" to ensemble the discrete chunk. Their state is
    B*K*K*D floats: callers stepping big batches may jit with donate_argnums=0.
  * cogact's cosine similarity is over all D dims (gripper included), with 1e-7 added to the
    norm product, as CogACT does.
  * hybridvla: fuse step k when mean(confidence[k, :D-1]) > theta (strict), i.e. sum > theta*(D-1);
    the HybridVLA code's "sum > 5.8 of 6" is theta = 5.8/6 ~= 0.967; the default is the paper's
    Table IV theta = 0.8. Fused = (cont + disc)/2 with the gripper set to gripper_high if the
    averaged gripper > gripper_threshold (0.5), else gripper_low. Unfused steps are the raw
    continuous action (gripper not binarised).
Build one by name with registry.get_ensembler (registry.py imports this file; this file never
imports it). This file must not know about models, normalization statistics files, or environments.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from evla_jax.actions import adahorizon as ada
from evla_jax.actions.normalize import unnormalize

Array = Any


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ChunkPrediction:
    """One query's chunks, UNNORMALIZED: cont, disc "B K D" float; confidence "B K D" max softmax
    probability of each discrete token (only hybridvla needs it; None otherwise)."""

    cont: Array
    disc: Array
    confidence: Array | None = None

    @classmethod
    def from_policy_output(cls, out, q01, q99, mask=None) -> ChunkPrediction:
        """Unnormalize a PolicyOutput (evla_jax.types) with the dataset's BOUNDS_Q99 stats."""
        return cls(
            cont=unnormalize(out.cont_actions, q01, q99, mask),
            disc=unnormalize(out.disc_actions, q01, q99, mask),
            confidence=out.disc_confidence,
        )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EnsembleOutput:
    """actions "B K D" (execute actions[b, :horizon[b]]); horizon "B" int32; mad "B K" float32
    (mean |cont - disc| per chunk step, logged by every ensembler for calibration)."""

    actions: Array
    horizon: Array
    mad: Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class AdaHorizonEnsState:
    counters: ada.AdaHorizonState  # "B" int32 each
    threshold: Array  # "B" float32
    replan_threshold: Array  # "B" float32


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class HistoryState:
    preds: Array  # "B j k D" float32: the prediction of step t+k by the chunk queried j calls ago
    count: Array  # "B" int32: chunks stored (<= K); preds[:, j, k] exists iff j < count, j + k < K


@dataclasses.dataclass(frozen=True, eq=False)
class Ensembler:
    """Pure functions over one ensembler's state; hashable, so it can be a jit static arg."""

    name: str
    config: tuple  # ((key, value), ...) as given to get_ensembler, for logs
    init: Callable[[int], Any]
    step: Callable[[Any, ChunkPrediction, Any], tuple]
    reset: Callable[[Any, Any], Any]  # (state, done "B" bool) -> state; episode ends
    reset_task: Callable[[Any, Any], Any]  # (state, mask "B" bool) -> state; new task


def with_thresholds(state: AdaHorizonEnsState, threshold, replan_threshold=None):
    """Set per-env AdaHorizon thresholds ("B" or scalar), e.g. from a Calibrator or a grid."""
    if not isinstance(state, AdaHorizonEnsState):
        raise TypeError(f"with_thresholds needs an adahorizon state, got {type(state).__name__}")
    B = state.threshold.shape[0]
    thr = jnp.broadcast_to(jnp.asarray(threshold, jnp.float32), (B,))
    rthr = (
        state.replan_threshold
        if replan_threshold is None
        else jnp.broadcast_to(jnp.asarray(replan_threshold, jnp.float32), (B,))
    )
    return dataclasses.replace(state, threshold=thr, replan_threshold=rthr)


# ----------------------------------------------------------------------------- shared helpers


def _prepare(pred: ChunkPrediction, query, K: int, D: int, need_conf=False):
    cont = jnp.asarray(pred.cont, jnp.float32)
    disc = jnp.asarray(pred.disc, jnp.float32)
    if cont.ndim != 3 or cont.shape != disc.shape or cont.shape[1:] != (K, D):
        raise ValueError(
            f"ChunkPrediction cont {cont.shape} / disc {disc.shape} must both be (B, {K}, {D}); "
            f"pass chunk_len/action_dim to get_ensembler if your model uses other sizes"
        )
    B = cont.shape[0]
    conf = None
    if need_conf:
        if pred.confidence is None or jnp.shape(pred.confidence) != cont.shape:
            raise ValueError(
                f"hybridvla needs ChunkPrediction.confidence of shape {cont.shape} (the discrete "
                f"head's per-token max softmax probability, PolicyOutput.disc_confidence); got "
                f"{None if pred.confidence is None else jnp.shape(pred.confidence)}"
            )
        conf = jnp.asarray(pred.confidence, jnp.float32)
    if query is None:
        query = jnp.ones((B,), bool)
    query = jnp.asarray(query, bool)
    if query.shape != (B,):
        raise ValueError(f"query mask must have shape ({B},) (one bool per env), got {query.shape}")
    return cont, disc, conf, query, ada.chunk_mad(cont, disc)


def _mask(mask, B):
    mask = jnp.asarray(mask, bool)
    if mask.shape != (B,):
        raise ValueError(f"reset mask must have shape ({B},) (one bool per env), got {mask.shape}")
    return mask


def _full(actions, query, mad, K):
    horizon = jnp.where(query, K, 0).astype(jnp.int32)
    return EnsembleOutput(actions=actions, horizon=horizon, mad=mad)


def _pick(mask, new, old):
    """Per-env select over a pytree whose leaves lead with the batch axis."""

    def sel(n, o):
        return jnp.where(mask.reshape(mask.shape + (1,) * (n.ndim - 1)), n, o)

    return jax.tree_util.tree_map(sel, new, old)


def _dot(a, b):
    """Sum over the last (action) axis, unrolled: XLA:CPU reduces a minor axis of 7 about 6x
    slower than it adds 7 slices."""
    return functools.reduce(jnp.add, [a[..., d] * b[..., d] for d in range(a.shape[-1])])


def _check_int(name, v, lo):
    if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < lo:
        raise ValueError(f"{name}={v!r} must be an integer >= {lo}")


# ----------------------------------------------------------------------------- the ensemblers


def _whole_chunk(name: str, chunk_len: int = 8, action_dim: int = 7) -> Ensembler:
    K, D = chunk_len, action_dim

    def step(state, pred, query=None):
        cont, disc, _, query, mad = _prepare(pred, query, K, D)
        return state, _full(cont if name == "cont" else disc, query, mad, K)

    return Ensembler(name, (), lambda batch: (), step, lambda s, m: s, lambda s, m: s)


def make_cont(chunk_len: int = 8, action_dim: int = 7) -> Ensembler:
    return _whole_chunk("cont", chunk_len, action_dim)


def make_ar(chunk_len: int = 8, action_dim: int = 7) -> Ensembler:
    return _whole_chunk("ar", chunk_len, action_dim)


def make_adahorizon(
    chunk_len: int = 8,
    action_dim: int = 7,
    threshold: float = 0.03,
    replan_threshold: float = 0.06,
    min_actions: int = 4,
    max_replan_count: int = 8,
    next_task_thresh: int = 2,
) -> Ensembler:
    K, D = chunk_len, action_dim
    config = ada.AdaHorizonConfig(
        float(threshold), float(replan_threshold), min_actions, max_replan_count, next_task_thresh
    )
    config.check(K)

    def init(batch):
        return AdaHorizonEnsState(
            counters=ada.AdaHorizonState.zeros((batch,)),
            threshold=jnp.full((batch,), config.threshold, jnp.float32),
            replan_threshold=jnp.full((batch,), config.replan_threshold, jnp.float32),
        )

    def one(c, d, ctr, thr, rthr):
        cfg = dataclasses.replace(config, threshold=thr, replan_threshold=rthr)
        return ada.adahorizon(c, d, ctr, cfg)

    def step(state, pred, query=None):
        cont, disc, _, query, _ = _prepare(pred, query, K, D)
        out, ctr = jax.vmap(one)(
            cont, disc, state.counters, state.threshold, state.replan_threshold
        )
        state = dataclasses.replace(state, counters=_pick(query, ctr, state.counters))
        horizon = jnp.where(query, out.horizon, 0).astype(jnp.int32)
        return state, EnsembleOutput(actions=out.actions, horizon=horizon, mad=out.mad)

    def reset(state, done):
        done = _mask(done, state.threshold.shape[0])
        ctr = _pick(done, ada.reset_episode(state.counters), state.counters)
        return dataclasses.replace(state, counters=ctr)

    def reset_task(state, mask):
        mask = _mask(mask, state.threshold.shape[0])
        ctr = _pick(mask, ada.reset_task(state.counters), state.counters)
        return dataclasses.replace(state, counters=ctr)

    return Ensembler("adahorizon", (), init, step, reset, reset_task)


def _history(name, K, D, source, logits_fn) -> Ensembler:
    """A per-step ensembler over the last K chunks. logits_fn(pred_j "B k D", ref "B k D", j) ->
    "B k" (or broadcastable) log-weight of the predictions by the chunk j calls old, ref the
    newest. The state is kept aligned to the current step, so a query is two slices."""
    if source not in ("cont", "disc"):
        raise ValueError(f"{name}: source={source!r} must be 'cont' or 'disc'")

    in_chunk = (np.arange(K)[:, None] + np.arange(K)[None, :]) < K  # [j, k]: j + k < K

    def init(batch):
        return HistoryState(
            jnp.zeros((batch, K, K, D), jnp.float32), jnp.zeros((batch,), jnp.int32)
        )

    def step(state, pred, query=None):
        cont, disc, _, query, mad = _prepare(pred, query, K, D)
        src = cont if source == "cont" else disc
        # Age every stored chunk by one call: chunk j-1's prediction of step t+k+1 becomes
        # chunk j's prediction of step t+k; the new chunk enters at age 0.
        older = jnp.pad(state.preds[:, :-1, 1:], ((0, 0), (0, 0), (0, 1), (0, 0)))
        shifted = HistoryState(
            preds=jnp.concatenate([src[:, None], older], axis=1),
            count=jnp.minimum(state.count + 1, K),
        )
        state = _pick(query, shifted, state)
        # Unrolled over the K ages j: on CPU this fuses into a few passes, where broadcast
        # products with reductions over the j and D axes cost two to four times as much.
        ref = state.preds[:, 0]  # "B k D" the newest prediction of each step
        valid = [(j < state.count)[:, None] & in_chunk[j][None] for j in range(K)]  # "B k" each
        logits = [
            jnp.broadcast_to(logits_fn(state.preds[:, j], ref, j), valid[j].shape) for j in range(K)
        ]
        masked = [jnp.where(v, lg, -jnp.inf) for v, lg in zip(valid, logits)]
        top = functools.reduce(jnp.maximum, masked)
        top = jnp.where(jnp.isfinite(top), top, 0.0)  # no stored prediction yet: all weights 0
        w = [jnp.where(v, jnp.exp(lg - top), 0.0) for v, lg in zip(valid, logits)]
        total = jnp.maximum(sum(w), 1e-30)
        actions = sum(w[j][..., None] * state.preds[:, j] for j in range(K)) / total[..., None]
        horizon = jnp.where(query, 1, 0).astype(jnp.int32)
        return state, EnsembleOutput(actions=actions, horizon=horizon, mad=mad)

    def reset(state, done):
        done = _mask(done, state.count.shape[0])
        return _pick(done, init(state.count.shape[0]), state)

    return Ensembler(name, (), init, step, reset, reset)


def make_act_temporal(
    chunk_len: int = 8, action_dim: int = 7, m: float = 0.01, source: str = "cont"
) -> Ensembler:
    m = float(m)
    # exp(-m * i), i = 0 the oldest stored, normalised == exp(m * age) normalised.
    return _history("act_temporal", chunk_len, action_dim, source, lambda p, ref, j: m * j)


def make_cogact(
    chunk_len: int = 8, action_dim: int = 7, alpha: float = 0.1, source: str = "cont"
) -> Ensembler:
    alpha = float(alpha)

    def logits(p, ref, j):  # cos over D of the chunk-j prediction with the newest one
        return alpha * _dot(p, ref) / (jnp.sqrt(_dot(p, p)) * jnp.sqrt(_dot(ref, ref)) + 1e-7)

    return _history("cogact", chunk_len, action_dim, source, logits)


def make_hybridvla(
    chunk_len: int = 8,
    action_dim: int = 7,
    theta: float = 0.8,
    gripper_threshold: float = 0.5,
    gripper_low: float = 0.0,
    gripper_high: float = 1.0,
) -> Ensembler:
    K, D = chunk_len, action_dim
    if D < 2:
        raise ValueError(f"hybridvla needs pose dims plus a gripper (action_dim >= 2), got {D}")
    if not 0.0 <= float(theta) <= 1.0:
        raise ValueError(f"hybridvla theta={theta!r} is a mean probability: use 0 <= theta <= 1")

    def step(state, pred, query=None):
        cont, disc, conf, query, mad = _prepare(pred, query, K, D, need_conf=True)
        confident = _dot(conf[..., : D - 1], jnp.ones_like(conf[..., : D - 1])) / (D - 1) > theta
        fused = 0.5 * (cont + disc)
        grip = jnp.where(fused[..., -1] > gripper_threshold, gripper_high, gripper_low)
        fused = fused.at[..., -1].set(grip)
        actions = jnp.where(confident[..., None], fused, cont)
        return state, _full(actions, query, mad, K)

    return Ensembler("hybridvla", (), lambda batch: (), step, lambda s, m: s, lambda s, m: s)
