"""Small building blocks shared by every model file: initial values, norms, activations, dtypes.

Numerics policy (one place, so every part of the model follows it):
  * norms are computed in float32 and cast back to the compute dtype;
  * activations (GELU, SiLU) are evaluated in float32 and cast back (XLA fuses the casts);
  * every epsilon is passed explicitly by the caller (no Flax defaults).

Parameter names follow Flax (`scale`, `bias`); the PyTorch names are `weight`, `bias`.
This file must not know about any particular model (ViT, Llama, heads).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}


def as_dtype(name) -> jnp.dtype:
    """'bfloat16' / 'float32' / 'float16' (or a dtype) -> jnp dtype, with a clear error."""
    if not isinstance(name, str):
        return jnp.dtype(name)
    if name not in _DTYPES:
        raise ValueError(f"unknown dtype {name!r}; use one of {sorted(_DTYPES)}")
    return jnp.dtype(_DTYPES[name])


# ---------------------------------------------------------------- initial values
class ParamInit:
    """Draws initial parameter values. Replaces nnx.Rngs in this package.

    Eager construction (`cfg.create(key)` outside any trace) draws on the host with NumPy, seeded
    from the key's data: XLA:CPU compiles every random kernel separately (seconds each on a
    loaded 2-core machine), which would make the debug model take a minute to build. Inside a
    trace (`jax.jit`, `nnx.eval_shape(lambda: cfg.create(key))`: abstract or sharded 7B init)
    it uses jax.random, so nothing is materialised on the host. Both are deterministic per key
    but give DIFFERENT values for the same key.

    Distributions: normal(std) (timm's trunc_normal_(std=.02) truncates at +-2 absolute, i.e. at
    100 std, so it is a plain normal), uniform(+-bound) (PyTorch nn.Linear default uses
    bound = 1/sqrt(fan_in)), constants. `stack` leading axes (scanned layers) are part of `shape`.
    """

    def __init__(self, rng):
        self.count = 0
        # Under jit / eval_shape every jnp op is staged (omnistaging), even on constants.
        if isinstance(rng, jax.core.Tracer) or isinstance(jnp.zeros(()), jax.core.Tracer):
            self.key = jax.random.key(rng) if isinstance(rng, (int, np.integer)) else rng
            self.np_rng = None
            return
        if isinstance(rng, (int, np.integer)):
            seed = [int(rng)]
        else:
            data = jax.random.key_data(rng) if jnp.issubdtype(rng.dtype, jax.dtypes.prng_key) else rng
            seed = [int(v) for v in np.asarray(data).ravel()]
        self.key, self.np_rng = None, np.random.default_rng(seed)

    def _next_key(self):
        self.count += 1
        return jax.random.fold_in(self.key, self.count)

    def normal(self, shape, std: float, dtype):
        if self.np_rng is not None:
            return jnp.asarray(self.np_rng.standard_normal(shape, dtype=np.float32) * np.float32(std), dtype)
        return (jax.random.normal(self._next_key(), shape, jnp.float32) * std).astype(dtype)

    def uniform(self, shape, bound: float, dtype):
        if self.np_rng is not None:
            x = self.np_rng.uniform(-bound, bound, size=shape).astype(np.float32)
            return jnp.asarray(x, dtype)
        return jax.random.uniform(self._next_key(), shape, jnp.float32, -bound, bound).astype(dtype)

    def torch_linear(self, shape, dtype):
        """PyTorch nn.Linear default for a kernel "... in out": U(+-1/sqrt(in))."""
        return self.uniform(shape, 1.0 / float(np.sqrt(shape[-2])), dtype)

    def full(self, shape, value, dtype):
        if self.np_rng is not None:  # host constant: no XLA kernel per shape
            return jnp.asarray(np.full(shape, value, np.float32), dtype)
        return jnp.full(shape, value, dtype)

    def zeros(self, shape, dtype):
        return self.full(shape, 0.0, dtype)

    def ones(self, shape, dtype):
        return self.full(shape, 1.0, dtype)


# ---------------------------------------------------------------- activations
def gelu_exact(x):
    """GELU with erf (PyTorch nn.GELU() default)."""
    return jax.nn.gelu(x.astype(jnp.float32), approximate=False).astype(x.dtype)


def gelu_tanh(x):
    """GELU with the tanh approximation (PyTorch GELU(approximate='tanh'))."""
    return jax.nn.gelu(x.astype(jnp.float32), approximate=True).astype(x.dtype)


def silu(x):
    return jax.nn.silu(x.astype(jnp.float32)).astype(x.dtype)


def relu(x):
    return jax.nn.relu(x)


ACTIVATIONS: dict[str, Callable] = {"gelu": gelu_exact, "gelu_tanh": gelu_tanh, "silu": silu, "relu": relu}


def activation(name: str) -> Callable:
    if name not in ACTIVATIONS:
        raise ValueError(f"unknown activation {name!r}; use one of {sorted(ACTIVATIONS)}")
    return ACTIVATIONS[name]


# ---------------------------------------------------------------- norms
class LayerNorm(nnx.Module):
    """LayerNorm over the last axis, computed in float32. Params: scale (=weight), bias."""

    def __init__(self, dim: int, *, init: ParamInit, eps: float, dtype, param_dtype, stack: tuple = ()):
        self.eps = float(eps)
        self.dtype = as_dtype(dtype)
        self.scale = nnx.Param(init.ones(stack + (dim,), as_dtype(param_dtype)))
        self.bias = nnx.Param(init.zeros(stack + (dim,), as_dtype(param_dtype)))

    def __call__(self, x):
        x32 = x.astype(jnp.float32)
        mean = jnp.mean(x32, axis=-1, keepdims=True)
        var = jnp.mean(jnp.square(x32 - mean), axis=-1, keepdims=True)
        y = (x32 - mean) * jax.lax.rsqrt(var + self.eps)
        y = y * self.scale[...].astype(jnp.float32) + self.bias[...].astype(jnp.float32)
        return y.astype(self.dtype)


class RMSNorm(nnx.Module):
    """Llama RMSNorm, computed in float32. Param: scale (=weight)."""

    def __init__(self, dim: int, *, init: ParamInit, eps: float, dtype, param_dtype, stack: tuple = ()):
        self.eps = float(eps)
        self.dtype = as_dtype(dtype)
        self.scale = nnx.Param(init.ones(stack + (dim,), as_dtype(param_dtype)))

    def __call__(self, x):
        x32 = x.astype(jnp.float32)
        y = x32 * jax.lax.rsqrt(jnp.mean(jnp.square(x32), axis=-1, keepdims=True) + self.eps)
        return (y * self.scale[...].astype(jnp.float32)).astype(self.dtype)


def attention(q, k, v, *, implementation=None, kv_lengths=None):
    """Bidirectional scaled dot-product attention through `jax.nn.dot_product_attention`.

    q "B T N H", k/v "B S K H" (K divides N: GQA), kv_lengths "B" int32 (keys at index >=
    kv_lengths[b] are masked: right padding) or None. Logits and softmax are float32 in the
    XLA path (jax promotes them); `implementation="cudnn"` selects the fused GPU kernel
    (bf16/fp16 only); "matmul" the same math as two explicit batched matmuls (faster on CPUs).
    """
    if kv_lengths is not None:
        kv_lengths = kv_lengths.astype(jnp.int32)
    if implementation == "matmul":
        return _matmul_attention(q, k, v, kv_lengths)
    return jax.nn.dot_product_attention(
        q, k, v, key_value_seq_lengths=kv_lengths, implementation=implementation
    )


def _matmul_attention(q, k, v, kv_lengths):
    """The same function as the XLA path, written as two batched matmuls over "B K G T H" with the
    heads moved ahead of the tokens, an additive mask and a float32 softmax. On a CPU it runs the
    attention of the CPU default's decoder about twice as fast as `jax.nn.dot_product_attention`
    (whose "B T N H" contractions XLA:CPU lowers to slow batched dots); on GPUs use None or cudnn."""
    b, t, n, h = q.shape
    s_len, kh = k.shape[1], k.shape[2]
    g = n // kh
    qg = q.reshape(b, t, kh, g, h).transpose(0, 2, 3, 1, 4)  # "B K G T H"
    kt = k.transpose(0, 2, 3, 1)[:, :, None]  # "B K 1 H S"
    vt = v.transpose(0, 2, 1, 3)[:, :, None]  # "B K 1 S H"
    logits = jnp.matmul(qg, kt, preferred_element_type=jnp.float32) * (1.0 / float(h) ** 0.5)
    if kv_lengths is not None:
        keep = jnp.arange(s_len)[None, :] < kv_lengths[:, None]  # "B S"
        logits = logits + jnp.where(keep, 0.0, -1e30).astype(jnp.float32)[:, None, None, None, :]
    p = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    out = jnp.matmul(p, vt)  # "B K G T H"
    return out.transpose(0, 3, 1, 2, 4).reshape(b, t, n, h)
