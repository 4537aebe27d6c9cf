"""Convert a trained VLA state into the layout that serves it fastest (same function, fewer launches).

    cfg_i, graphdef_i, state_i = prepare_inference(cfg, state, unroll=True, fuse=True, quant_mode=None)
    out = vla.predict(graphdef_i, state_i, obs)        # same outputs as vla.predict(graphdef, state, obs)

Steps, each optional and each exact except quantization:
  * LoRA is merged into the kernels (lora.merge_lora; the result has lora_rank=0);
  * unroll: scanned (stacked "L ...") decoder layers become L separate layers (a Python loop in
    the trace instead of `lax.scan`: no per-layer dynamic slice of the stacked weights, which XLA
    copies before each GEMM);
  * fuse: q|k|v kernels are concatenated into one `qkv_proj`, gate|up into one `gate_up_proj`
    (one wider GEMM instead of three / two: fewer launches, fuller waves at M ~ 384 rows);
  * quant_mode="fp8" | "int8" | "int8g" | "int4": every decoder-layer kernel becomes a
    quant.QuantLinear (per output channel scales, int8g / int4 per group of `quant_group` inputs;
    fp8 also quantizes the activations per row). The vision towers, projector, embeddings, LM head and action head stay
    as trained.
The result is checked against the abstract state of the new config (paths, shapes, dtypes):
any mismatch is an error that names the parameter. Arrays stay on the device they are on.

Named serving layouts (what export.py, the evaluator and the benchmarks select by name):
    SERVING_LAYOUTS = as_trained | fused | int8 | int8g | int4 | fp8   (all but as_trained: unrolled + fused)
    cfg_i, graphdef_i, state_i = to_serving_layout(cfg, state, "int8")
    layout_weight_bytes(cfg, "int8")   # exact bytes of the layout's weights, from abstract shapes
This file changes layouts only; what the layers compute is in llama.py / quant.py.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from evla_jax.models import quant
from evla_jax.models.lora import merge_lora

_LAYER = ("language_model", "layers")
_FUSED = {("self_attn", "qkv_proj"): (("self_attn", "q_proj"), ("self_attn", "k_proj"), ("self_attn", "v_proj")),
          ("mlp", "gate_up_proj"): (("mlp", "gate_proj"), ("mlp", "up_proj"))}


def _abstract_state(cfg):
    return nnx.split(nnx.eval_shape(lambda: cfg.create(jax.random.key(0))))


def inference_config(cfg, *, unroll: bool = True, fuse: bool = True, quant_mode: str | None = None,
                     attention_impl="keep", quant_group: int = quant.INT4_GROUP):
    """The config of the layout prepare_inference builds (no weights touched)."""
    if cfg.weight_quant or cfg.fused_projections:
        raise ValueError(f"config {cfg.name!r} is already an inference layout "
                         f"(fused_projections={cfg.fused_projections}, weight_quant={cfg.weight_quant})")
    if quant_mode is not None and quant_mode not in quant.ALL_MODES:
        raise ValueError(f"quant_mode={quant_mode!r}; use None or one of {quant.ALL_MODES}")
    return cfg.replace(lora_rank=0, scan_layers=cfg.scan_layers and not unroll, remat=False,
                       fused_projections=fuse, weight_quant=quant_mode, quant_group_size=quant_group,
                       attention_impl=cfg.attention_impl if attention_impl == "keep" else attention_impl)


def prepare_inference(cfg, state: nnx.State, *, unroll: bool = True, fuse: bool = True,
                      quant_mode: str | None = None, attention_impl="keep",
                      quant_group: int = quant.INT4_GROUP):
    """(cfg, state) of any trained layout -> (cfg_i, graphdef_i, state_i) for serving.

    attention_impl: "keep" (the config's), None, "xla" or "cudnn". quant_group: int8g's / int4's
    group length along the input (quant.int4_group; 0 = per channel)."""
    new_cfg = inference_config(cfg, unroll=unroll, fuse=fuse, quant_mode=quant_mode,
                               attention_impl=attention_impl, quant_group=quant_group)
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
            q, s = quant.quantize_kernel(flat.pop(p), quant_mode, quant_group)
            flat[p[:-1] + ("qweight",)] = q
            flat[p[:-1] + ("w_scale",)] = s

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


# ---------------------------------------------------------------- named serving layouts
SERVING_LAYOUTS = {
    "as_trained": None,  # the training layout unchanged (LoRA adapters, scanned layers)
    "fused": dict(unroll=True, fuse=True),
    "int8": dict(unroll=True, fuse=True, quant_mode="int8"),
    "int8g": dict(unroll=True, fuse=True, quant_mode="int8g", quant_group=quant.INT8_GROUP),  # scales per 32 inputs
    "int4": dict(unroll=True, fuse=True, quant_mode="int4"),
    "fp8": dict(unroll=True, fuse=True, quant_mode="fp8"),
}


def _layout_kwargs(layout: str) -> dict | None:
    if layout not in SERVING_LAYOUTS:
        raise ValueError(f"serving layout {layout!r}; use one of {sorted(SERVING_LAYOUTS)}")
    return SERVING_LAYOUTS[layout]


def serving_config(cfg, layout: str):
    """The config a trained-layout `cfg` has in the named serving layout."""
    kw = _layout_kwargs(layout)
    return cfg if kw is None else inference_config(cfg, **kw)


def to_serving_layout(cfg, state: nnx.State, layout: str):
    """(cfg, state) of a trained layout -> (cfg_i, graphdef_i, state_i) in the named layout."""
    kw = _layout_kwargs(layout)
    if kw is None:
        return cfg, _abstract_state(cfg)[0], state
    return prepare_inference(cfg, state, **kw)


def _bits(dtype) -> int:
    dtype = jnp.dtype(dtype)
    if dtype == jnp.bool_:
        return 8
    if jnp.issubdtype(dtype, jnp.integer):
        return jnp.iinfo(dtype).bits
    return jnp.finfo(dtype).bits


def weight_bytes(tree) -> int:
    """Bytes of every array (or ShapeDtypeStruct / nnx.Variable) leaf in `tree`, as the device
    stores them: size * bits / 8, int4 at 4 bits (XLA packs S4 two per byte on the GPU; a NumPy /
    host int4 array's `nbytes` counts one byte per element). Equals sum(x.nbytes) otherwise."""
    total_bits = 0
    for x in jax.tree_util.tree_leaves(tree):
        total_bits += int(np.prod(x.shape)) * _bits(x.dtype)
    return (total_bits + 7) // 8


def layout_weight_bytes(cfg, layout: str) -> dict:
    """Exact weight bytes of a trained-layout `cfg` in the named serving layout, per part (vision,
    projector, llm_layers, llm_embed_head, action_head, other) and "total", computed from the
    layout's abstract state (nnx.eval_shape: nothing is allocated, a 7B model takes a second)."""
    _, abstract = _abstract_state(serving_config(cfg, layout))
    parts: dict = {}
    for p, v in nnx.to_flat_state(abstract):
        if p[0] == "language_model":
            key = "llm_layers" if p[1] == "layers" else "llm_embed_head"
        elif p[0] in ("vision_backbone", "projector", "action_head"):
            key = {"vision_backbone": "vision"}.get(p[0], p[0])
        else:
            key = "other"
        parts[key] = parts.get(key, 0) + weight_bytes(v.get_value())
    parts["total"] = sum(parts.values())
    return parts


def describe(cfg) -> str:
    """A short name of a config's serving layout, for benchmark tables."""
    parts = ["scan" if cfg.scan_layers else "unrolled"]
    if cfg.fused_projections:
        parts.append("fused")
    if cfg.weight_quant:
        grouped = cfg.weight_quant in quant.GROUPED
        parts.append(f"{cfg.weight_quant.rstrip('g')}g{cfg.quant_group_size}" if grouped else cfg.weight_quant)
    parts.append(cfg.attention_impl or "auto-attn")
    return "+".join(parts)
