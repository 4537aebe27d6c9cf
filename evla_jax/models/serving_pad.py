"""Pad the vision towers' MLP hidden width once, at load, so that XLA need not pad it every call.

    cfg_p, graphdef_p, state_p = pad_vit_mlp(cfg_i, state_i, multiple=128)   # any serving layout
    vla.predict(graphdef_p, state_p, obs) == vla.predict(graphdef_i, state_i, obs)   # same function

Why: the 7B profile (2026-12-25, H100) shows two `loop_pad_fusion` kernels run 26 times per chunk,
the SigLIP So400m tower's 26 used blocks, ~7 us each: about the time to copy a 1152 x 4304 bf16
weight. SigLIP's MLP width 4304 = 16 x 269 is the only vision or decoder GEMM dimension that is
not a multiple of 64 (DINOv2 4096, Llama 4096 / 11008), so the hypothesis is that XLA pads the fc1
/ fc2 weights to an aligned width inside the program, on every call. benchmarks/quant_gpu_pad.py
checks it on the GPU (the pads of the compiled HLO, before and after) and times both.
The padding is exact: fc1 gets zero output columns with zero bias, so its padded activations are
act(0) = 0 for GELU (erf or tanh) and ReLU-like activations; fc2 gets zero input rows, so those
zeros add exact zeros. An activation with act(0) != 0 is refused.
This file changes a layout only (config field ViTConfig.mlp_dim and the fc1 / fc2 arrays); the
layers themselves are in vit.py. It knows nothing of benchmarks.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import nnx

from evla_jax.models import layers

TOWERS = {"dino": "featurizer", "siglip": "fused_featurizer"}  # config field -> module name


def padded_width(n: int, multiple: int) -> int:
    if multiple < 1:
        raise ValueError(f"multiple={multiple} must be >= 1")
    return -(-n // multiple) * multiple


def padded_config(cfg, multiple: int):
    """cfg with every tower's mlp_dim rounded up to `multiple` (towers already aligned unchanged)."""
    kw = {}
    for field in TOWERS:
        tower = getattr(cfg, field)
        act0 = float(layers.activation(tower.mlp_act)(jnp.zeros((), jnp.float32)))
        width = padded_width(tower.mlp_dim, multiple)
        if width != tower.mlp_dim and act0 != 0.0:
            raise ValueError(f"{field} tower: activation {tower.mlp_act!r} has act(0) = {act0} != 0, so zero "
                             f"padding of its MLP would change the function; leave multiple=1")
        kw[field] = dataclasses.replace(tower, mlp_dim=width)
    return cfg.replace(**kw)


def pad_vit_mlp(cfg, state: nnx.State, multiple: int = 128):
    """(cfg, state) of any layout -> (cfg_p, graphdef_p, state_p) with the towers' MLP padded."""
    new_cfg = padded_config(cfg, multiple)
    flat = {p: v[...] for p, v in nnx.to_flat_state(state)}
    for field, name in TOWERS.items():
        old, new = getattr(cfg, field).mlp_dim, getattr(new_cfg, field).mlp_dim
        if old == new:
            continue
        extra = new - old
        for p in list(flat):
            if p[:2] != ("vision_backbone", name) or "mlp" not in p:
                continue
            leaf = p[-1]
            x = flat[p]
            if p[-2] == "fc1" and leaf in ("kernel", "bias"):  # kernel "in out", bias "out": pad out
                flat[p] = jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, extra)])
            elif p[-2] == "fc2" and leaf == "kernel":  # kernel "in out": pad in
                flat[p] = jnp.pad(x, [(0, 0)] * (x.ndim - 2) + [(0, extra), (0, 0)])
            elif p[-2] in ("fc1", "fc2") and leaf != "bias":
                raise ValueError(f"{'/'.join(map(str, p))}: cannot pad a {leaf!r} (merge LoRA first)")
    graphdef, abstract = nnx.split(nnx.eval_shape(lambda: new_cfg.create(jax.random.key(0))))
    filled = {}
    for p, var in nnx.to_flat_state(abstract):
        if p not in flat:
            raise ValueError(f"padded layout: {'/'.join(map(str, p))} is missing from the state")
        x = flat[p]
        if tuple(x.shape) != tuple(var.shape):
            raise ValueError(f"{'/'.join(map(str, p))}: shape {tuple(x.shape)}, padded layout wants {tuple(var.shape)}")
        filled[p] = var.replace(x.astype(var.dtype))
    return new_cfg, graphdef, nnx.from_flat_state(filled)
