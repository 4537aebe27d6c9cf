"""Held-out validation while training: is the policy learning the task, or only the mean action?

Token accuracy hides a policy that predicts the mean: most action tokens fall in the few bins
around zero. So validation measures, on expert episodes that were never trained on:

  val_l1        mean |cont - a| of the continuous chunk (normalized units, every step of the chunk)
  val_l1_first  the same for the first action of the chunk (the one executed first)
  val_disc_l1   mean |bin centre of the argmax token - a| of the discrete chunk
  val_token_acc argmax token == target token (the number train.py used to report alone)
  val_l1_const  the best constant predictor of the same targets (per-dimension median): a policy
                that ignores its observation cannot do better than this
  val_l1_ratio  val_l1 / val_l1_const: 1.0 = has learned nothing beyond the mean, 0 = perfect
  val_corr      mean over dimensions of corr(predicted first action, target first action)
  val_waypoint_l1 / val_waypoint_const / val_waypoint_ratio   with model.waypoint_head: the
                auxiliary head's mean |error| against its target (normalized proprio units), the best
                constant's (per-dimension median) and their ratio: does the head find the object?
  val_object_l1 / val_object_const / val_object_ratio   with model.object_head (train.aux_object_weight):
                the same for the object head against the recorded object_pos (dataset-normalized)

Images go through the shared transform's INFERENCE path (the eval centre crop, no augmentation),
exactly what a restored policy sees. Closed-loop success is not computed here (that needs the
simulator); the training pipeline passes it in as another hook.

    v = OpenLoopValidator(graphdef, model_config, transform, batches)   # loader-layout batches
    metrics = v(state.trainable, state.frozen)                         # floats, "val_*" keys
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from evla_jax.actions import bins


class OpenLoopValidator:
    """Open-loop errors of both heads on fixed held-out batches (loader layout: image, proprio,
    actions, pad_mask, instruction, dataset_index). The batches are prepared once."""

    def __init__(self, graphdef, model_config, transform, batches: Sequence[dict]):
        if not batches:
            raise ValueError("OpenLoopValidator needs at least one held-out batch")
        self.cfg = model_config
        self.prepared = [transform.eval_batch(b) for b in batches]
        vocab = model_config.vocab_size
        n_act = model_config.num_action_tokens
        lo = bins.first_bin_id(vocab)

        def run(trainable, frozen, obs):
            out = nnx.merge(graphdef, trainable, frozen)(obs)
            ids = jnp.argmax(out.logits[:, :n_act, lo:vocab], axis=-1) + lo
            b, k, d = out.cont_actions.shape
            wp = out.waypoint if out.waypoint is not None else jnp.zeros((b, 3), jnp.float32)
            if out.object_pos is not None:  # the aux head rides in the waypoint slot's tuple
                wp = (wp, out.object_pos)
            return out.cont_actions.astype(jnp.float32), ids.reshape(b, k, d).astype(jnp.int32), wp

        self._run = jax.jit(run)
        self.objects = None
        if all("object_pos" in tg for _, tg in self.prepared):
            self.objects = np.concatenate([np.asarray(tg["object_pos"]) for _, tg in self.prepared])
        self.waypoints = None
        if all("waypoint" in tg for _, tg in self.prepared):  # the transform's waypoint (model.waypoint_head)
            self.waypoints = np.concatenate([np.asarray(tg["waypoint"]) for _, tg in self.prepared])
        t = np.concatenate([np.asarray(tg["actions"]) for _, tg in self.prepared])  # "N K D"
        self.targets = t
        self.target_ids = np.concatenate([np.asarray(tg["action_ids"]) for _, tg in self.prepared])
        self.const = np.median(t.reshape(-1, t.shape[-1]), axis=0)  # best constant under L1
        self.vocab = vocab

    @property
    def num_examples(self) -> int:
        return int(self.targets.shape[0])

    def predict(self, trainable, frozen, waypoints: bool = False):
        """(cont "N K D", ids "N K D"), plus the waypoint head's "N 3" with waypoints=True."""
        cont, ids, wps = [], [], []
        for obs, _ in self.prepared:
            c, i, w = self._run(trainable, frozen, obs)
            cont.append(np.asarray(c))
            ids.append(np.asarray(i))
            wps.append(w)
        out = (np.concatenate(cont), np.concatenate(ids))
        if not waypoints:
            return out
        if isinstance(wps[0], tuple):  # (waypoint, object head)
            self._object_pred = np.concatenate([np.asarray(o) for _, o in wps])
            return out + (np.concatenate([np.asarray(w) for w, _ in wps]),)
        return out + (np.concatenate([np.asarray(w) for w in wps]),)

    def __call__(self, trainable, frozen) -> dict[str, float]:
        cont, ids, wp = self.predict(trainable, frozen, waypoints=True)
        m = open_loop_metrics(cont, ids, self.targets, self.target_ids, self.const, self.vocab)
        if self.waypoints is not None:
            t = np.asarray(self.waypoints, np.float64)
            err = float(np.abs(wp - t).mean())
            const = float(np.abs(np.median(t, axis=0) - t).mean())
            m.update(val_waypoint_l1=err, val_waypoint_const=const, val_waypoint_ratio=err / max(const, 1e-12))
        if self.objects is not None and getattr(self, "_object_pred", None) is not None:
            t = np.asarray(self.objects, np.float64)
            err = float(np.abs(self._object_pred - t).mean())
            const = float(np.abs(np.median(t, axis=0) - t).mean())
            m.update(val_object_l1=err, val_object_const=const, val_object_ratio=err / max(const, 1e-12))
        return m


def open_loop_metrics(cont: np.ndarray, ids: np.ndarray, targets: np.ndarray, target_ids: np.ndarray,
                      const: np.ndarray, vocab_size: int) -> dict[str, float]:
    """The val_* metrics of the module docstring from predictions and targets ("N K D")."""
    cont, targets = np.asarray(cont, np.float64), np.asarray(targets, np.float64)
    disc = np.asarray(bins.decode(np.asarray(ids), vocab_size), np.float64)
    l1 = float(np.abs(cont - targets).mean())
    l1_const = float(np.abs(np.asarray(const, np.float64) - targets).mean())
    first_p, first_t = cont[:, 0], targets[:, 0]
    corrs = []
    for j in range(first_t.shape[-1]):
        sp, st = first_p[:, j].std(), first_t[:, j].std()
        if sp > 0 and st > 0:
            corrs.append(float(np.corrcoef(first_p[:, j], first_t[:, j])[0, 1]))
        else:
            corrs.append(0.0)  # a constant prediction (or target) carries no information
    return {
        "val_l1": l1,
        "val_l1_first": float(np.abs(first_p - first_t).mean()),
        "val_disc_l1": float(np.abs(disc - targets).mean()),
        "val_token_acc": float((np.asarray(ids) == np.asarray(target_ids)).mean()),
        "val_l1_const": l1_const,
        "val_l1_ratio": l1 / max(l1_const, 1e-12),
        "val_corr": float(np.mean(corrs)),
    }


def held_out_batches(make_iterator: Any, num_batches: int) -> list[dict]:
    """The first `num_batches` batches of a held-out loader (a fresh, seeded iterator)."""
    it = make_iterator()
    try:
        return [next(it) for _ in range(num_batches)]
    finally:
        close = getattr(it, "close", None)
        if close:
            close()
