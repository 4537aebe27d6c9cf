"""8-bit linear layers for inference (no adapters, no training): fp8 (w8a8) and int8 (weight-only).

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

Parameters: `qweight` "out in" (8-bit), `w_scale` "out" float32; stacked layers add leading axes.
`quantize_kernel(kernel "in out", mode)` -> (qweight, w_scale) converts a trained kernel.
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
MODES = ("fp8", "int8")


def _check_mode(mode: str):
    if mode not in MODES:
        raise ValueError(f"weight quantization mode {mode!r}; use one of {MODES}")


def quantize_kernel(kernel, mode: str):
    """kernel "... in out" (any float dtype) -> (qweight "... out in", w_scale "... out" float32).

    Symmetric, per output channel: w_scale = amax over `in` / (448 for fp8, 127 for int8); an
    all-zero channel gets scale 1 (its weights quantize to exact zeros)."""
    _check_mode(mode)
    w = jnp.swapaxes(kernel.astype(jnp.float32), -1, -2)  # "... out in"
    amax = jnp.max(jnp.abs(w), axis=-1)
    qmax = FP8_MAX if mode == "fp8" else INT8_MAX
    scale = jnp.where(amax > 0, amax / qmax, 1.0).astype(jnp.float32)
    x = w / scale[..., None]
    if mode == "fp8":
        q = jnp.clip(x, -FP8_MAX, FP8_MAX).astype(FP8)
    else:
        q = jnp.clip(jnp.round(x), -INT8_MAX, INT8_MAX).astype(jnp.int8)
    return q, scale


def dequantize_kernel(qweight, w_scale):
    """The inverse (for tests and error reports): "... out in" -> kernel "... in out" float32."""
    return jnp.swapaxes(qweight.astype(jnp.float32) * w_scale[..., None], -1, -2)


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
                 stack: tuple = ()):
        _check_mode(mode)
        self.mode = mode
        self.dtype = layers.as_dtype(dtype)
        qdt = FP8 if mode == "fp8" else jnp.int8
        self.qweight = nnx.Param(jnp.zeros(stack + (out_features, in_features), qdt))
        self.w_scale = nnx.Param(jnp.ones(stack + (out_features,), jnp.float32))

    def __call__(self, x):
        dims = (((x.ndim - 1,), (1,)), ((), ()))
        w = self.qweight[...]
        if self.mode == "fp8":
            xq, xs = quantize_rows_fp8(x)
            y = jax.lax.dot_general(xq, w, dims, preferred_element_type=jnp.float32)
            y = y * xs[..., None] * self.w_scale[...]
        else:
            y = jax.lax.dot_general(x.astype(self.dtype), w.astype(self.dtype), dims,
                                    preferred_element_type=jnp.float32)
            y = y * self.w_scale[...]
        return y.astype(self.dtype)
