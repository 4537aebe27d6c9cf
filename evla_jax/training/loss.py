"""The joint objective of EverydayVLA: cross-entropy on the discrete action tokens (+ the stop
token) plus lambda times the L1 error of the continuous head, both on NORMALIZED actions.

  L = CE(logits[:, :K*D+1], [action ids..., </s>]) + lambda * mean |cont - a|
      (+ waypoint_weight * mean |waypoint - target|: an optional auxiliary term, off by default)
      (+ object_weight * mean |object head - object_pos|: the manipulated object's position from the
       image tokens, issue 39; off by default, and then the loss and gradients are today's)

OpenVLA-OFT trains L1 alone; the joint objective is the paper's point (lambda = 1).
Pure function of model outputs and targets; knows nothing of optimizers or data loading.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from evla_jax.actions import bins


@dataclasses.dataclass(frozen=True)
class LossConfig:
    l1_weight: float = 1.0  # lambda of the paper
    ce_weight: float = 1.0  # 0 gives OpenVLA-OFT's L1-only objective
    include_stop_token: bool = True
    mask_padded_actions: bool = False  # OFT trains on the clamped past-the-end steps; Octo masks them
    waypoint_weight: float = 0.0  # > 0: + weight * mean |waypoint - target| (model.waypoint_head)
    object_weight: float = 0.0  # > 0: + weight * mean |object head - target| (model.object_head; train.aux_object_weight)


def action_loss(logits, cont_actions, action_ids, actions, pad_mask, eos_id: int, vocab_size: int,
                config: LossConfig = LossConfig(), waypoint=None, waypoint_target=None,
                object_pos=None, object_target=None):
    """Loss and metrics of one batch.

    logits:       "B K*D+1 V" float32, shifted (position i predicts action token i; the last predicts </s>)
    cont_actions: "B K D" continuous head output (normalized units)
    action_ids:   "B K D" int32 target ids (bins.encode of the normalized actions)
    actions:      "B K D" float32 normalized target actions
    pad_mask:     "B K" bool, True for real future steps, False past the episode end (clamped copies)
    waypoint, waypoint_target: "B 3" the auxiliary head's output and its target (normalized proprio
                  units, transforms.PolicyTransform); both needed when config.waypoint_weight > 0
    object_pos, object_target: "B 3|6" the object head's output and the recorded object position
                  (dataset-normalized, transforms.PolicyTransform); both needed when config.object_weight > 0
    """
    b, k, d = actions.shape
    if logits.shape[1] != k * d + 1:
        raise ValueError(f"expected {k * d + 1} shifted logits per example, got {logits.shape[1]}")
    logits = logits.astype(jnp.float32)
    targets = jnp.concatenate(
        [action_ids.reshape(b, k * d), jnp.full((b, 1), eos_id, action_ids.dtype)], axis=1)
    step_w = pad_mask.astype(jnp.float32) if config.mask_padded_actions else jnp.ones((b, k))
    tok_w = jnp.repeat(step_w, d, axis=1)  # "B K*D"
    stop_w = jnp.full((b, 1), 1.0 if config.include_stop_token else 0.0)
    w = jnp.concatenate([tok_w, stop_w], axis=1)

    logp = jax.nn.log_softmax(logits, axis=-1)
    nll = -jnp.take_along_axis(logp, targets[..., None], axis=-1)[..., 0]  # "B K*D+1"
    ce = jnp.sum(nll * w) / jnp.maximum(jnp.sum(w), 1.0)

    err = jnp.abs(cont_actions.astype(jnp.float32) - actions.astype(jnp.float32))  # "B K D"
    ew = step_w[..., None]
    l1 = jnp.sum(err * ew) / jnp.maximum(jnp.sum(ew) * d, 1.0)
    l1_per_dim = jnp.sum(err * ew, axis=(0, 1)) / jnp.maximum(jnp.sum(ew), 1.0)

    loss = config.ce_weight * ce + config.l1_weight * l1
    extra = {}
    if config.waypoint_weight > 0:
        if waypoint is None or waypoint_target is None:
            raise ValueError("loss.waypoint_weight > 0 needs the model's waypoint head (model.waypoint_head=True) "
                             "and the batch's waypoint target (data/trajectory.py waypoint_targets)")
        wl1 = jnp.mean(jnp.abs(waypoint.astype(jnp.float32) - waypoint_target.astype(jnp.float32)))
        loss = loss + config.waypoint_weight * wl1
        extra["waypoint_l1"] = wl1
    if config.object_weight > 0:
        if object_pos is None or object_target is None:
            raise ValueError("loss.object_weight > 0 (train.aux_object_weight) needs the model's object head "
                             "(model.overrides.object_head=3 or 6) and the batch's object_pos, which only datasets "
                             "collected with collect.record_object=True hold: collect them again with it")
        if object_pos.shape != object_target.shape:
            raise ValueError(f"object head gives {object_pos.shape}, the target is {object_target.shape}")
        ol1 = jnp.mean(jnp.abs(object_pos.astype(jnp.float32) - object_target.astype(jnp.float32)))
        loss = loss + config.object_weight * ol1
        extra["object_l1"] = ol1

    pred = jnp.argmax(logits[:, : k * d], axis=-1)
    tgt = targets[:, : k * d]
    token_acc = jnp.sum((pred == tgt) * tok_w) / jnp.maximum(jnp.sum(tok_w), 1.0)
    # L1 of the decoded discrete actions, comparable with the continuous head's.
    disc = bins.decode(jnp.clip(pred, vocab_size - bins.N_BINS, vocab_size - 1), vocab_size)
    disc_l1 = jnp.sum(jnp.abs(disc.reshape(b, k, d) - actions) * ew) / jnp.maximum(jnp.sum(ew) * d, 1.0)
    metrics = {
        "loss": loss,
        "ce": ce,
        "l1": l1,
        "token_accuracy": token_acc,
        "disc_l1": disc_l1,
        **{f"l1_dim{i}": l1_per_dim[i] for i in range(d)},
        **extra,
    }
    return loss, metrics
