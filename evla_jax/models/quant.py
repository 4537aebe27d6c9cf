"""Quantized linear layers for inference (no adapters, no training): fp8 (w8a8), int8, int8g and
int4 (weight-only).

    fp8:  y = (q8(x) @ W8^T) * x_scale[..., None] * w_scale[None, :]
          q8(x) = x / x_scale cast to float8_e4m3fn, x_scale = amax|x| / 448 per token (row);
          W8 "out in" float8_e4m3fn, w_scale "out" float32 (amax per output channel / 448).
          The product runs on fp8 tensor cores (XLA: a cuBLASLt fp8 GEMM; both operands are
          K-contiguous, the "TN" layout that kernel needs), float32 accumulation. Both scales are
          applied after the product: a per-row scale of x and a per-column scale of W commute
          with it, so they fuse into the epilogue instead of a pass over either operand.
    int8: y = (x @ W8^T) * w_scale[None, :]   (x in the compute dtype; W8 "out in" int8, amax / 127)
          Weight-only: the weight bytes halve, the arithmetic stays bf16 (XLA fuses the int8 -> bf16
          conversion into the matmul's operand load).
    int8g: int8 weights with int4's group scales (w_scale "out G", amax / 127 per group of g inputs,
          applied to the weight before the product like int4); the serving layout "int8g" uses
          g = INT8_GROUP = 32. Chosen by measurement (benchmarks/quant_error.py, CPU): per GEMM at
          the 7B's shapes, groups of 32 cut int8's error 1.6x on Gaussian weights and 5x with
          uneven (Llama-like) input channels; end to end it is the closest int8 layout to bf16.
    int4: y = x @ (W4 * w_scale[:, group])^T  (W4 "out in" jnp.int4 in [-7, 7]; w_scale "out G"
          float32, amax / 7 over each group of g = in / G consecutive inputs). The group scale
          varies along the contraction, so it is applied to the weight before the product (in the
          compute dtype), not in the epilogue. XLA stores S4 arrays two per byte on the GPU and
          its Triton GEMM reads packed S4 operands (it unpacks them in the kernel); whether the
          group multiply fuses there too is what benchmarks/policy_latency.py measures.
          g = int4_group(in, group_size): the largest divisor of `in` <= group_size (128 by
          default: 4096 and 11008 both take 128), group_size 0 = one group per channel.

Parameters: `qweight` "out in", `w_scale` "out" (int4: "out G"); stacked layers add leading axes.
`quantize_kernel(kernel "in out", mode, group_size)` -> (qweight, w_scale) converts a trained
kernel; `dequantize_kernel` is its inverse (for tests and error reports).
This file knows nothing of the model's layout (inference.py decides which kernels to quantize).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from evla_jax.models import layers

FP8 = jnp.float8_e4m3fn
FP8_MAX = 448.0
INT8_MAX = 127.0
INT4_MAX = 7.0  # symmetric: -8 is never used, so that +-amax are both exact
INT4_GROUP = 128
INT8_GROUP = 32  # int8g's group: the smallest error of 128 / 64 / 32 at 9 bits a weight (quant_error.py)
MODES = ("fp8", "int8", "int4")  # the first three (tests/models/test_inference.py parametrizes over these)
ALL_MODES = MODES + ("int8g",)  # every mode a QuantLinear / config accepts
GROUPED = ("int8g", "int4")  # modes with scales per group of inputs ("out G")
_QDTYPE = {"fp8": FP8, "int8": jnp.int8, "int8g": jnp.int8, "int4": jnp.int4}
_QMAX = {"fp8": FP8_MAX, "int8": INT8_MAX, "int8g": INT8_MAX, "int4": INT4_MAX}


def _check_mode(mode: str):
    if mode not in ALL_MODES:
        raise ValueError(f"weight quantization mode {mode!r}; use one of {ALL_MODES}")


def int4_group(in_features: int, group_size: int = INT4_GROUP) -> int:
    """The int4 group length along `in`: the largest divisor of in_features <= group_size
    (group_size 0: the whole row, i.e. per-channel scales)."""
    if group_size < 0:
        raise ValueError(f"group_size={group_size} must be >= 0 (0: one scale per output channel)")
    if group_size == 0 or group_size >= in_features:
        return in_features
    return max(d for d in range(1, group_size + 1) if in_features % d == 0)


def scale_shape(mode: str, in_features: int, out_features: int, group_size: int = INT4_GROUP) -> tuple:
    """The w_scale shape (without stack axes) of one layer."""
    if mode in GROUPED:
        return (out_features, in_features // int4_group(in_features, group_size))
    return (out_features,)


def quantize_kernel(kernel, mode: str, group_size: int = INT4_GROUP):
    """kernel "... in out" (any float dtype) -> (qweight "... out in", w_scale float32).

    Symmetric: w_scale = amax / (448 fp8, 127 int8 / int8g, 7 int4) over `in` (int8g, int4: over
    each group of `in`), w_scale "... out" (grouped: "... out G"); an all-zero channel or group gets
    scale 1 (its weights quantize to exact zeros). group_size is used by the grouped modes only."""
    _check_mode(mode)
    w = jnp.swapaxes(kernel.astype(jnp.float32), -1, -2)  # "... out in"
    if mode in GROUPED:
        n_in, qmax = w.shape[-1], _QMAX[mode]
        g = int4_group(n_in, group_size)
        wg = w.reshape(w.shape[:-1] + (n_in // g, g))
        amax = jnp.max(jnp.abs(wg), axis=-1)
        scale = jnp.where(amax > 0, amax / qmax, 1.0).astype(jnp.float32)
        q = jnp.clip(jnp.round(wg / scale[..., None]), -qmax, qmax).astype(jnp.int8)
        return q.astype(_QDTYPE[mode]).reshape(w.shape), scale
    amax = jnp.max(jnp.abs(w), axis=-1)
    qmax = FP8_MAX if mode == "fp8" else INT8_MAX
    scale = jnp.where(amax > 0, amax / qmax, 1.0).astype(jnp.float32)
    x = w / scale[..., None]
    if mode == "fp8":
        q = jnp.clip(x, -FP8_MAX, FP8_MAX).astype(FP8)
    else:
        q = jnp.clip(jnp.round(x), -INT8_MAX, INT8_MAX).astype(jnp.int8)
    return q, scale


def _grouped_weight(qweight, w_scale, dtype):
    """int8g / int4: qweight "... out in" * w_scale "... out G" per group -> "... out in" in `dtype`."""
    n_in, n_groups = qweight.shape[-1], w_scale.shape[-1]
    qg = qweight.astype(dtype).reshape(qweight.shape[:-1] + (n_groups, n_in // n_groups))
    return (qg * w_scale.astype(dtype)[..., None]).reshape(qweight.shape)


def dequantize_kernel(qweight, w_scale):
    """The inverse (for tests and error reports): "... out in" -> kernel "... in out" float32."""
    if w_scale.ndim == qweight.ndim:  # grouped scales "... out G" (int8g, int4)
        w = _grouped_weight(qweight, w_scale, jnp.float32)
    else:
        w = qweight.astype(jnp.float32) * w_scale[..., None]
    return jnp.swapaxes(w, -1, -2)


def quantize_rows_fp8(x):
    """x "... in" -> (q8 "... in" float8_e4m3fn, scale "..." float32): per-row amax / 448."""
    x32 = x.astype(jnp.float32)
    amax = jnp.max(jnp.abs(x32), axis=-1)
    scale = jnp.where(amax > 0, amax / FP8_MAX, 1.0)
    q = jnp.clip(x32 / scale[..., None], -FP8_MAX, FP8_MAX).astype(FP8)
    return q, scale


class QuantLinear(nnx.Module):
    """Drop-in for lora.Linear (no bias, no adapters) at inference. Values are placeholders until a
    state from `inference.prepare_inference` is merged in (zeros, unit scales)."""

    def __init__(self, in_features: int, out_features: int, *, mode: str, dtype="bfloat16",
                 stack: tuple = (), group_size: int = INT4_GROUP):
        _check_mode(mode)
        self.mode = mode
        self.grouped = mode in GROUPED
        self.dtype = layers.as_dtype(dtype)
        self.qweight = nnx.Param(jnp.zeros(stack + (out_features, in_features), _QDTYPE[mode]))
        self.w_scale = nnx.Param(jnp.ones(stack + scale_shape(mode, in_features, out_features, group_size),
                                          jnp.float32))

    def __call__(self, x):
        dims = (((x.ndim - 1,), (1,)), ((), ()))
        w = self.qweight[...]
        if self.mode == "fp8":
            xq, xs = quantize_rows_fp8(x)
            y = jax.lax.dot_general(xq, w, dims, preferred_element_type=jnp.float32)
            y = y * xs[..., None] * self.w_scale[...]
        elif not self.grouped:  # int8, per-channel: the scale in the epilogue
            y = jax.lax.dot_general(x.astype(self.dtype), w.astype(self.dtype), dims,
                                    preferred_element_type=jnp.float32)
            y = y * self.w_scale[...]
        else:  # int8g, int4: group scales vary along the contraction, applied to the weight
            wd = _grouped_weight(w, self.w_scale[...], self.dtype)
            y = jax.lax.dot_general(x.astype(self.dtype), wd, dims, preferred_element_type=jnp.float32)
        return y.astype(self.dtype)
