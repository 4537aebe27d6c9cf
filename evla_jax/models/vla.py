"""The VLA: fused vision -> projector -> bidirectional Llama over the OFT sequence -> both heads.

Sequence (P = patches of all images + proprio token; L = token length):
    embeddings = [emb(tokens[:, :1]) ; projected patches (; proprio) ; emb(tokens[:, 1:])]
    with the K*D action-slot embeddings set to ZERO (training and inference alike; OFT's layout), or,
    with cfg.slot_embeddings, to the learned "K*D d" `action_slot_embeddings` (slot s gets row s).
    Token index j >= 1 sits at sequence index j + P; BOS at 0. RoPE positions = 0..L+P-1.
    Attention is fully bidirectional; only right-padding keys are masked (patches always valid).
Shifted readout: slot s in 0..K*D-1 reads the state of token index action_start - 1 + s (the
last prompt token predicts slot 0). `logits` adds one more row, token index action_start + K*D - 1
(the last slot predicts </s>): K*D + 1 rows of the full padded vocabulary, float32.
The continuous L1 head reads the same K*D states.

    out = model(obs)                 # ForwardOutput(logits "B K*D+1 V", cont_actions "B K D", hidden)
    pol = model.predict(obs)         # PolicyOutput (types.py): argmax over the 256 bins only
    forward(graphdef, state, obs) / predict(graphdef, state, obs): pure versions for jax.jit.

Top-level attribute names follow OpenVLA / OFT: vision_backbone, projector, language_model,
action_head, proprio_projector (and, off by default, the training-only waypoint_head and object_head). This file must not know about losses, optimizers or data.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from evla_jax.actions import bins
from evla_jax.models.heads import L1RegressionActionHead, ObjectPositionHead, WaypointHead
from evla_jax.models.layers import ParamInit
from evla_jax.models.llama import LlamaModel
from evla_jax.models.projector import FusedMLPProjector, ProprioProjector
from evla_jax.models.vision import FusedVisionBackbone
from evla_jax.types import Observation, PolicyOutput


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ForwardOutput:
    """logits "B K*D+1 V" float32 (shifted rows, full padded vocab); cont_actions "B K D" float32;
    hidden: None, or (return_hidden=True) a dict of intermediates:
      vision_features "B N Dv", projected "B P d", llm_inputs "B S d", llm_layers "depth B S d"
      (each decoder layer's output), llm_final "B S d" (after the final norm), readout "B K*D+1 d",
      readout_index "B K*D+1" (sequence indices read), plus per-tower features/blocks.
    waypoint: the auxiliary head's "B 3" (cfg.waypoint_head) in normalized proprio units, else None."""

    logits: Any
    cont_actions: Any
    hidden: dict | None = None
    waypoint: Any = None  # "B 3" float32 with cfg.waypoint_head, else None
    object_pos: Any = None  # "B 3|6" float32 with cfg.object_head (training only), else None


def _concrete(x) -> bool:
    return x is not None and not isinstance(x, jax.core.Tracer)


class VLA(nnx.Module):
    def __init__(self, cfg, rng):
        # rng: a key, or a ParamInit (the trainer's per-leaf sharded init records the draws).
        init = rng if isinstance(rng, ParamInit) else ParamInit(rng)
        self.cfg = cfg
        self.vision_backbone = FusedVisionBackbone(cfg, init=init)
        self.projector = FusedMLPProjector(cfg, init=init)
        self.proprio_projector = ProprioProjector(cfg, init=init) if cfg.use_proprio else None
        self.language_model = LlamaModel(cfg, init=init)
        self.action_head = L1RegressionActionHead(cfg, init=init)
        if cfg.waypoint_head:
            self.waypoint_head = WaypointHead(cfg, init=init)
        if cfg.slot_embeddings:  # the text embeddings' init (std 0.02)
            self.action_slot_embeddings = nnx.Param(
                init.normal((cfg.num_action_tokens, cfg.llm_width), 0.02, jnp.dtype(cfg.param_dtype)))
        if cfg.object_head:  # last: the other parameters draw the same numbers with or without it
            self.object_head = ObjectPositionHead(cfg, init=init)

    # ------------------------------------------------------------------ checks
    def _check(self, obs: Observation):
        cfg, n = self.cfg, self.cfg.num_action_tokens
        t = obs.tokens
        if t.ndim != 2 or not jnp.issubdtype(t.dtype, jnp.integer):
            raise ValueError(f"obs.tokens must be 'B L' integer ids, got shape {t.shape} dtype {t.dtype}")
        if t.shape[1] < n + 3:
            raise ValueError(f"obs.tokens length {t.shape[1]} < {n + 3} (BOS + prompt + {n} slots + EOS)")
        if obs.token_mask.shape != t.shape or obs.action_start.shape != t.shape[:1]:
            raise ValueError(f"token_mask {obs.token_mask.shape} / action_start {obs.action_start.shape} "
                             f"do not match tokens {t.shape}")
        if cfg.use_proprio and obs.proprio is None:
            raise ValueError("config.use_proprio=True but obs.proprio is None: pass 'B proprio_dim' floats")
        if cfg.use_proprio and obs.proprio.shape[-1] != cfg.proprio_dim:
            raise ValueError(f"obs.proprio has {obs.proprio.shape[-1]} dims, config.proprio_dim={cfg.proprio_dim}")
        if cfg.use_wrist and obs.wrist_image is None:
            raise ValueError("config.use_wrist=True but obs.wrist_image is None")
        if _concrete(obs.token_mask) and _concrete(obs.action_start):
            m = np.asarray(obs.token_mask).astype(bool)
            length = m.sum(-1)
            if not (m == (np.arange(m.shape[1])[None] < length[:, None])).all():
                raise ValueError("obs.token_mask must be right padding (True then False in every row)")
            s = np.asarray(obs.action_start)
            if ((s < 1) | (s + n + 1 > length)).any():
                raise ValueError(f"action_start {s.tolist()} must leave {n} slots + EOS inside each "
                                 f"row's valid length {length.tolist()}")

    # ------------------------------------------------------------------ forward
    def __call__(self, obs: Observation, return_hidden: bool = False) -> ForwardOutput:
        self._check(obs)
        cfg, lm = self.cfg, self.language_model
        n_act, P = cfg.num_action_tokens, cfg.num_inserted
        tokens, mask = obs.tokens.astype(jnp.int32), obs.token_mask.astype(bool)
        start = obs.action_start.astype(jnp.int32)[:, None]

        emb = lm.embed(tokens)  # "B L d"
        j = jnp.arange(tokens.shape[1])[None, :]
        slot = (j >= start) & (j < start + n_act)
        fill = jnp.zeros((), emb.dtype)
        if cfg.slot_embeddings:  # row s at slot s
            row = jnp.clip(j - start, 0, n_act - 1)
            fill = jnp.take(self.action_slot_embeddings[...], row, axis=0).astype(emb.dtype)
        emb = jnp.where(slot[..., None], fill, emb)

        lang = None
        if cfg.use_film:  # mean embedding of the valid non-action tokens (BOS, prompt, EOS)
            w = (mask & ~slot).astype(jnp.float32)[..., None]
            lang = (jnp.sum(emb.astype(jnp.float32) * w, 1) / jnp.maximum(jnp.sum(w, 1), 1.0)).astype(emb.dtype)

        images = [obs.image] + ([obs.wrist_image] if cfg.use_wrist else [])
        vis = self.vision_backbone(images, lang, return_all=return_hidden)
        vis, vis_extra = vis if return_hidden else (vis, {})
        patches = self.projector(vis)
        object_pos = self.object_head(patches) if cfg.object_head else None  # image tokens only
        if cfg.use_proprio:
            patches = jnp.concatenate([patches, self.proprio_projector(obs.proprio)[:, None, :]], axis=1)
        patches = patches.astype(emb.dtype)

        seq = jnp.concatenate([emb[:, :1], patches, emb[:, 1:]], axis=1)  # "B S d"
        kv_lengths = P + jnp.sum(mask, axis=1).astype(jnp.int32)
        h, per_layer = lm.decode(seq, kv_lengths, return_layers=return_hidden)

        t = start - 1 + jnp.arange(n_act + 1)[None, :]  # token indices read, "B K*D+1"
        idx = jnp.where(t == 0, 0, t + P)
        g = jnp.take_along_axis(h, idx[..., None], axis=1)  # "B K*D+1 d"
        logits = lm.logits(g)
        cont = self.action_head(g[:, :n_act])
        waypoint = self.waypoint_head(g[:, :n_act]) if cfg.waypoint_head else None

        hidden = None
        if return_hidden:
            hidden = dict(vision_features=vis, projected=patches, llm_inputs=seq, llm_layers=per_layer,
                          llm_final=h, readout=g, readout_index=idx, **vis_extra)
        return ForwardOutput(logits=logits, cont_actions=cont, hidden=hidden, waypoint=waypoint,
                             object_pos=object_pos)

    def predict(self, obs: Observation) -> PolicyOutput:
        return policy_from_forward(self(obs), self.cfg)


def policy_from_forward(out: ForwardOutput, cfg) -> PolicyOutput:
    """Decode the discrete head over the 256 bin ids only; pass the continuous head through."""
    n_act, lo = cfg.num_action_tokens, cfg.first_bin_id
    bl = out.logits[:, :n_act, lo: cfg.vocab_size]  # "B K*D 256"
    b = bl.shape[0]
    ids = (jnp.argmax(bl, axis=-1) + lo).astype(jnp.int32).reshape(b, cfg.chunk_len, cfg.action_dim)
    conf = jnp.max(jax.nn.softmax(bl, axis=-1), axis=-1).reshape(b, cfg.chunk_len, cfg.action_dim)
    return PolicyOutput(
        disc_logits=bl,
        disc_ids=ids,
        disc_actions=bins.decode(ids, cfg.vocab_size),
        disc_confidence=conf,
        cont_actions=out.cont_actions,
    )


def forward(graphdef: nnx.GraphDef, state: nnx.State, obs: Observation, return_hidden: bool = False):
    """Pure forward for jax.jit (graphdef static): re-merges the model inside the trace."""
    return nnx.merge(graphdef, state)(obs, return_hidden=return_hidden)


def predict(graphdef: nnx.GraphDef, state: nnx.State, obs: Observation) -> PolicyOutput:
    return nnx.merge(graphdef, state).predict(obs)
