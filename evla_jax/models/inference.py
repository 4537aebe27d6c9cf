"""Convert a trained VLA state into the layout that serves it fastest (same function, fewer launches).

    cfg_i, graphdef_i, state_i = prepare_inference(cfg, state, unroll=True, fuse=True, quant=None)
    out = vla.predict(graphdef_i, state_i, obs)        # same outputs as vla.predict(graphdef, state, obs)

Steps, each optional and each exact except quantization:
  * LoRA is merged into the kernels (lora.merge_lora; the result has lora_rank=0);
  * unroll: scanned (stacked "L ...") decoder layers become L separate layers (a Python loop in
    the trace instead of `lax.scan`: no per-layer dynamic slice of the stacked weights, which XLA
    copies before each GEMM);
  * fuse: q|k|v kernels are concatenated into one `qkv_proj`, gate|up into one `gate_up_proj`
    (one wider GEMM instead of three / two: fewer launches, fuller waves at M ~ 384 rows);
  * quant="fp8" | "int8": every decoder-layer kernel becomes a quant.QuantLinear (per output
    channel scales; fp8 also quantizes the activations per row). The vision towers, projector,
    embeddings, LM head and action head stay in the compute dtype.
The result is checked against the abstract state of the new config (paths, shapes, dtypes):
any mismatch is an error that names the parameter. Arrays stay on the device they are on.
This file changes layouts only; what the layers compute is in llama.py / quant.py.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from evla_jax.models import quant
from evla_jax.models.lora import merge_lora

_LAYER = ("language_model", "layers")
_FUSED = {("self_attn", "qkv_proj"): (("self_attn", "q_proj"), ("self_attn", "k_proj"), ("self_attn", "v_proj")),
          ("mlp", "gate_up_proj"): (("mlp", "gate_proj"), ("mlp", "up_proj"))}


def _abstract_state(cfg):
    return nnx.split(nnx.eval_shape(lambda: cfg.create(jax.random.key(0))))


def prepare_inference(cfg, state: nnx.State, *, unroll: bool = True, fuse: bool = True,
                      quant_mode: str | None = None, attention_impl="keep"):
    """(cfg, state) of any trained layout -> (cfg_i, graphdef_i, state_i) for serving.

    attention_impl: "keep" (the config's), None, "xla" or "cudnn"."""
    if cfg.weight_quant or cfg.fused_projections:
        raise ValueError(f"config {cfg.name!r} is already an inference layout "
                         f"(fused_projections={cfg.fused_projections}, weight_quant={cfg.weight_quant})")
    if quant_mode is not None and quant_mode not in quant.MODES:
        raise ValueError(f"quant_mode={quant_mode!r}; use None or one of {quant.MODES}")
    if cfg.lora_rank:
        state = merge_lora(state, cfg.lora_scale)
    flat = {p: v[...] for p, v in nnx.to_flat_state(state)}
    depth = cfg.llm_depth

    # 1. unroll: "L ..." arrays under language_model/layers -> one entry per layer index
    stacked = cfg.scan_layers
    if unroll and stacked:
        out = {}
        for p, x in flat.items():
            if p[:2] == _LAYER and not isinstance(p[2], int):
                if x.shape[0] != depth:
                    raise ValueError(f"{'/'.join(map(str, p))}: leading axis {x.shape[0]} != llm_depth {depth}")
                for i in range(depth):
                    out[_LAYER + (i,) + p[2:]] = x[i]
            else:
                out[p] = x
        flat, stacked = out, False

    # 2. fuse projections (axis -1 is "out" for stacked and unstacked kernels alike)
    if fuse:
        prefixes = [(i,) for i in range(depth)] if not stacked else [()]
        for pre in prefixes:
            base = _LAYER + pre
            for new, parts in _FUSED.items():
                keys = [base + part + ("kernel",) for part in parts]
                missing = [k for k in keys if k not in flat]
                if missing:
                    raise ValueError(f"cannot fuse {'/'.join(map(str, base + new))}: missing {missing}")
                flat[base + new + ("kernel",)] = jnp.concatenate([flat.pop(k) for k in keys], axis=-1)

    # 3. quantize every decoder-layer kernel
    if quant_mode:
        for p in [p for p in flat if p[:2] == _LAYER and p[-1] == "kernel"]:
            q, s = quant.quantize_kernel(flat.pop(p), quant_mode)
            flat[p[:-1] + ("qweight",)] = q
            flat[p[:-1] + ("w_scale",)] = s

    new_cfg = cfg.replace(lora_rank=0, scan_layers=stacked, remat=False, fused_projections=fuse,
                          weight_quant=quant_mode,
                          attention_impl=cfg.attention_impl if attention_impl == "keep" else attention_impl)
    graphdef, abstract = _abstract_state(new_cfg)
    want = dict(nnx.to_flat_state(abstract))
    extra, missing = sorted(set(flat) - set(want), key=str), sorted(set(want) - set(flat), key=str)
    if extra or missing:
        raise ValueError(f"inference layout mismatch: unexpected {extra[:5]}, unfilled {missing[:5]}")
    filled = {}
    for p, var in want.items():
        x = flat[p]
        if tuple(x.shape) != tuple(var.shape):
            raise ValueError(f"{'/'.join(map(str, p))}: shape {tuple(x.shape)}, layout wants {tuple(var.shape)}")
        filled[p] = var.replace(x.astype(var.dtype))
    return new_cfg, graphdef, nnx.from_flat_state(filled)


def describe(cfg) -> str:
    """A short name of a config's serving layout, for benchmark tables."""
    parts = ["scan" if cfg.scan_layers else "unrolled"]
    if cfg.fused_projections:
        parts.append("fused")
    if cfg.weight_quant:
        parts.append(cfg.weight_quant)
    parts.append(cfg.attention_impl or "auto-attn")
    return "+".join(parts)
