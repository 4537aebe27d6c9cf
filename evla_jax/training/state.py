"""The train state as a plain pytree and the pure, jitted train step.

The NNX model is split once at the boundary into (graphdef, trainable, frozen); the step re-merges
it inside `jax.jit`, so everything that crosses the jit boundary is an array pytree. The state is
donated; the step's rng is `fold_in(rng, step)`, so a resumed run draws the same numbers as an
uninterrupted one.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from evla_jax.training.loss import LossConfig, action_loss


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TrainState:
    step: jax.Array  # micro-batch count (int32 scalar)
    trainable: Any  # nnx.State of the trainable parameters (float32)
    frozen: Any  # nnx.State of everything else (bf16 base weights, buffers)
    opt_state: Any
    rng: jax.Array


def split_model(model: nnx.Module, trainable_filter) -> tuple[nnx.GraphDef, Any, Any]:
    """(graphdef, trainable, frozen) with every remaining variable in `frozen`."""
    graphdef, trainable, frozen = nnx.split(model, trainable_filter, ...)
    return graphdef, trainable, frozen


def init_train_state(model: nnx.Module, trainable_filter, tx: optax.GradientTransformation,
                     rng: jax.Array) -> tuple[nnx.GraphDef, TrainState]:
    graphdef, trainable, frozen = split_model(model, trainable_filter)
    state = TrainState(step=jnp.zeros((), jnp.int32), trainable=trainable, frozen=frozen,
                       opt_state=tx.init(trainable), rng=rng)
    return graphdef, state


def make_train_step(graphdef: nnx.GraphDef, tx: optax.GradientTransformation, *, eos_id: int,
                    vocab_size: int, loss_config: LossConfig = LossConfig(),
                    preprocess: Callable | None = None) -> Callable:
    """Returns step(state, obs, targets) -> (state, metrics), unjitted: the caller jits it with its
    own shardings and donation.

    `preprocess(obs, rng) -> obs` runs inside the step (on-device augmentation).
    targets: dict(actions "B K D" normalized, action_ids "B K D", pad_mask "B K"; waypoint "B 3"
    for the auxiliary term).
    """

    def loss_fn(trainable, frozen, obs, targets):
        model = nnx.merge(graphdef, trainable, frozen)
        out = model(obs)
        return action_loss(out.logits, out.cont_actions, targets["action_ids"], targets["actions"],
                           targets["pad_mask"], eos_id=eos_id, vocab_size=vocab_size,
                           config=loss_config, waypoint=out.waypoint, waypoint_target=targets.get("waypoint"),
                           object_pos=out.object_pos, object_target=targets.get("object_pos"))

    def step(state: TrainState, obs, targets):
        rng = jax.random.fold_in(state.rng, state.step)
        if preprocess is not None:
            obs = preprocess(obs, rng)
        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.trainable, state.frozen, obs, targets)
        updates, opt_state = tx.update(grads, state.opt_state, state.trainable)
        trainable = optax.apply_updates(state.trainable, updates)
        metrics = dict(metrics, grad_norm=optax.global_norm(grads))
        new = dataclasses.replace(state, step=state.step + 1, trainable=trainable, opt_state=opt_state)
        return new, metrics

    return step


def make_eval_step(graphdef: nnx.GraphDef, *, eos_id: int, vocab_size: int,
                   loss_config: LossConfig = LossConfig()) -> Callable:
    def step(state: TrainState, obs, targets):
        model = nnx.merge(graphdef, state.trainable, state.frozen)
        out = model(obs)
        _, metrics = action_loss(out.logits, out.cont_actions, targets["action_ids"],
                                 targets["actions"], targets["pad_mask"], eos_id=eos_id,
                                 vocab_size=vocab_size, config=loss_config, waypoint=out.waypoint,
                                 waypoint_target=targets.get("waypoint"), object_pos=out.object_pos,
                                 object_target=targets.get("object_pos"))
        return metrics

    return step
