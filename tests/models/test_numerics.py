"""Model parts against independent NumPy (float64) references written from the papers' formulas.

RoPE is checked against the complex-number form (z * e^{i pos theta_k}, pairs (k, k + H/2));
attention against an explicit softmax with GQA head grouping and key padding; the ViT attention
against timm's qkv layout; norms, GELU, projector and the L1 head against their formulas.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evla_jax.models import heads, layers, llama, projector, vit
from evla_jax.models.layers import ParamInit
from evla_jax.models.lora import Linear


def np_rope(x, pos, theta):
    """x "B S N H" float64; rotation of the complex pairs (x_k, x_{k+H/2}) by pos * theta^(-2k/H)."""
    h = x.shape[-1]
    half = h // 2
    freq = theta ** (-2.0 * np.arange(half) / h)
    ang = pos[:, None] * freq[None, :]
    z = (x[..., :half] + 1j * x[..., half:]) * np.exp(1j * ang)[None, :, None, :]
    return np.concatenate([z.real, z.imag], axis=-1)


def np_softmax(x, axis=-1):
    x = x - x.max(axis=axis, keepdims=True)
    e = np.exp(x)
    return e / e.sum(axis=axis, keepdims=True)


def np_layernorm(x, scale, bias, eps):
    m = x.mean(-1, keepdims=True)
    v = ((x - m) ** 2).mean(-1, keepdims=True)
    return (x - m) / np.sqrt(v + eps) * scale + bias


def w(p):
    return np.asarray(p[...], np.float64)


def test_rope_matches_complex_rotation():
    g = np.random.default_rng(0)
    x = g.normal(size=(2, 11, 3, 16)).astype(np.float32)
    pos = np.arange(11)
    cos, sin = llama.rope_cos_sin(jnp.asarray(pos), 16, 10000.0)
    got = np.asarray(llama.apply_rope(jnp.asarray(x), cos, sin))
    np.testing.assert_allclose(got, np_rope(x.astype(np.float64), pos.astype(np.float64), 10000.0),
                               rtol=1e-5, atol=1e-5)
    # relative-position property: <rope(q, m), rope(k, n)> depends on m - n only
    q, k = g.normal(size=(1, 1, 1, 16)), g.normal(size=(1, 1, 1, 16))
    dots = []
    for m in (3, 7):
        cm, sm = llama.rope_cos_sin(jnp.asarray([m, m - 2]), 16, 10000.0)
        qm = np.asarray(llama.apply_rope(jnp.asarray(np.repeat(q, 2, 1), jnp.float32), cm, sm))
        km = np.asarray(llama.apply_rope(jnp.asarray(np.repeat(k, 2, 1), jnp.float32), cm, sm))
        dots.append(float((qm[0, 0, 0] * km[0, 1, 0]).sum()))
    assert abs(dots[0] - dots[1]) < 1e-4


@pytest.mark.parametrize("impl", [None, "matmul"])
def test_llama_attention_matches_numpy(cfg, impl):
    """One attention layer: projections, RoPE, GQA (4 query heads on 2 kv heads), key padding;
    through jax.nn.dot_product_attention (None) and the explicit matmuls (the CPU default's)."""
    cfg = dataclasses.replace(cfg, attention_impl=impl)
    init = ParamInit(1)

    def lin(i, o):
        return Linear(i, o, init=init, use_bias=False, kernel_init="normal")

    attn = llama.LlamaAttention(cfg, lin=lin)
    n, kv, hd = cfg.llm_heads, cfg.llm_kv_heads, cfg.llm_width // cfg.llm_heads
    assert kv < n  # the debug size exercises GQA
    g = np.random.default_rng(1)
    B, S, D = 2, 9, cfg.llm_width
    x = g.normal(size=(B, S, D)).astype(np.float32)
    lengths = np.array([9, 6], np.int32)
    cos, sin = llama.rope_cos_sin(jnp.arange(S), hd, cfg.rope_theta)
    got = np.asarray(jax.jit(attn)(jnp.asarray(x), cos, sin, jnp.asarray(lengths)))

    x64, pos = x.astype(np.float64), np.arange(S, dtype=np.float64)
    q = np_rope((x64 @ w(attn.q_proj.kernel)).reshape(B, S, n, hd), pos, cfg.rope_theta)
    k = np_rope((x64 @ w(attn.k_proj.kernel)).reshape(B, S, kv, hd), pos, cfg.rope_theta)
    v = (x64 @ w(attn.v_proj.kernel)).reshape(B, S, kv, hd)
    group = n // kv
    out = np.zeros((B, S, n, hd))
    for b in range(B):
        for h in range(n):
            logits = q[b, :, h] @ k[b, :, h // group].T / math.sqrt(hd)  # "T S", no causal mask
            logits[:, lengths[b]:] = -np.inf
            out[b, :, h] = np_softmax(logits) @ v[b, :, h // group]
    ref = out.reshape(B, S, n * hd) @ w(attn.o_proj.kernel)
    np.testing.assert_allclose(got, ref, rtol=2e-4, atol=2e-5)


def test_vit_attention_matches_timm_layout(cfg):
    """qkv output features are ordered (3, heads, head_dim), as timm reshapes them."""
    init = ParamInit(2)
    tower = cfg.siglip
    attn = vit.Attention(tower, impl=None, lin=lambda i, o: Linear(i, o, init=init, kernel_init="torch"))
    g = np.random.default_rng(2)
    B, T, C, N = 2, 7, tower.width, tower.num_heads
    x = g.normal(size=(B, T, C)).astype(np.float32)
    got = np.asarray(jax.jit(attn)(jnp.asarray(x)))
    qkv = x.astype(np.float64) @ w(attn.qkv.kernel) + w(attn.qkv.bias)
    qkv = qkv.reshape(B, T, 3, N, C // N).transpose(2, 0, 3, 1, 4)  # 3 B N T H
    q, k, v = qkv
    a = np_softmax(q @ k.transpose(0, 1, 3, 2) * (C // N) ** -0.5)
    y = (a @ v).transpose(0, 2, 1, 3).reshape(B, T, C)
    np.testing.assert_allclose(got, y @ w(attn.proj.kernel) + w(attn.proj.bias), rtol=2e-4, atol=2e-5)


def test_norms_and_gelu_match_formulas():
    g = np.random.default_rng(3)
    x = (g.normal(size=(4, 24)) * 3 + 1).astype(np.float32)
    init = ParamInit(3)
    ln = layers.LayerNorm(24, init=init, eps=1e-6, dtype="float32", param_dtype="float32")
    ln.scale[...] = jnp.asarray(g.normal(size=24), jnp.float32)
    ln.bias[...] = jnp.asarray(g.normal(size=24), jnp.float32)
    np.testing.assert_allclose(np.asarray(ln(jnp.asarray(x))),
                               np_layernorm(x.astype(np.float64), w(ln.scale), w(ln.bias), 1e-6), atol=1e-5)
    rms = layers.RMSNorm(24, init=init, eps=1e-5, dtype="float32", param_dtype="float32")
    rms.scale[...] = jnp.asarray(g.normal(size=24), jnp.float32)
    x64 = x.astype(np.float64)
    ref = x64 / np.sqrt((x64**2).mean(-1, keepdims=True) + 1e-5) * w(rms.scale)
    np.testing.assert_allclose(np.asarray(rms(jnp.asarray(x))), ref, rtol=1e-5, atol=1e-5)
    erf_gelu = np.vectorize(lambda t: 0.5 * t * (1 + math.erf(t / math.sqrt(2))))
    np.testing.assert_allclose(np.asarray(layers.gelu_exact(jnp.asarray(x))), erf_gelu(x64), rtol=1e-5, atol=1e-6)
    # bf16 compute: the norm runs in float32 and only the output is rounded
    y16 = layers.RMSNorm(24, init=init, eps=1e-5, dtype="bfloat16", param_dtype="bfloat16")(jnp.asarray(x))
    assert y16.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(y16, np.float64), x64 / np.sqrt((x64**2).mean(-1, keepdims=True) + 1e-5),
                               rtol=1e-2, atol=1e-2)


def test_projector_and_l1_head_match_numpy(cfg):
    init = ParamInit(4)
    proj = projector.FusedMLPProjector(cfg.replace(lora_rank=0), init=init)
    g = np.random.default_rng(4)
    x = g.normal(size=(2, 5, cfg.vision_dim)).astype(np.float32)
    gelu = np.vectorize(lambda t: 0.5 * t * (1 + math.erf(t / math.sqrt(2))))

    def lin(m, a):
        return a @ w(m.kernel) + w(m.bias)

    ref = lin(proj.fc3, gelu(lin(proj.fc2, gelu(lin(proj.fc1, x.astype(np.float64))))))
    np.testing.assert_allclose(np.asarray(jax.jit(proj)(jnp.asarray(x))), ref, rtol=1e-4, atol=1e-5)
    assert proj.fc1.kernel.shape == (cfg.vision_dim, 4 * cfg.vision_dim)

    head = heads.L1RegressionActionHead(cfg, init=init)
    K, D, d = cfg.chunk_len, cfg.action_dim, cfg.llm_width
    h = g.normal(size=(2, K * D, d)).astype(np.float32)
    got = np.asarray(jax.jit(head)(jnp.asarray(h)))
    # slot order is step-major: slots k*D .. k*D+D-1 are the D dims of chunk step k
    z = h.astype(np.float64).reshape(2, K, D * d)
    z = np.maximum(lin(head.fc1, np_layernorm(z, w(head.layer_norm1.scale), w(head.layer_norm1.bias), 1e-5)), 0)
    for blk in head.mlp_resnet_blocks:
        z = z + np.maximum(lin(blk.fc, np_layernorm(z, w(blk.norm.scale), w(blk.norm.bias), 1e-5)), 0)
    ref = lin(head.fc2, np_layernorm(z, w(head.layer_norm2.scale), w(head.layer_norm2.bias), 1e-5))
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-5)
    assert got.shape == (2, K, D) and got.dtype == np.float32


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_lm_logits_are_float32(cfg, dtype):
    lm = llama.LlamaModel(cfg.replace(dtype=dtype, param_dtype=dtype, llm_depth=1), init=ParamInit(5))
    h = jnp.ones((1, 3, cfg.llm_width), dtype)
    assert lm.logits(h).dtype == jnp.float32
