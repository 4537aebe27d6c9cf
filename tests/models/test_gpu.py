"""GPU-only checks of the options the CPU suite cannot run: the cuDNN fused attention and the
serving layouts on the accelerator. Marked `gpu`: skipped unless EVLA_TEST_GPU=1 and JAX sees a
GPU (CI deselects them). On a GPU machine:

    EVLA_TEST_GPU=1 python -m pytest -m gpu tests/models/test_gpu.py -q

References are independent of the code under test: a float64 NumPy softmax attention (GQA heads
grouped as jax.nn.dot_product_attention groups them, right padding masked) — itself checked on the
CPU against XLA's attention by the one test here that CI runs — and the as-trained model's forward.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from evla_jax.models import inference, layers, quant, vla
from evla_jax.models.config import get_model_config

B, T, N, K, H = 2, 64, 8, 2, 64  # batch, tokens, query heads, kv heads (GQA 4:1), head dim


def _rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def np_attention(q, k, v, kv_lengths):
    """float64 softmax(q k^T / sqrt(H)) v; query head n reads kv head n // (N / K); keys at index
    >= kv_lengths[b] get no weight."""
    q, k, v = (np.asarray(x, np.float64) for x in (q, k, v))
    g = q.shape[2] // k.shape[2]
    k, v = np.repeat(k, g, axis=2), np.repeat(v, g, axis=2)
    logits = np.einsum("btnh,bsnh->bnts", q, k) / np.sqrt(q.shape[-1])
    valid = np.arange(k.shape[1])[None, :] < np.asarray(kv_lengths)[:, None]  # "B S"
    logits = np.where(valid[:, None, None, :], logits, -np.inf)
    w = np.exp(logits - logits.max(-1, keepdims=True))
    w /= w.sum(-1, keepdims=True)
    return np.einsum("bnts,bsnh->btnh", w, v)


def _qkv(dtype):
    rng = np.random.default_rng(0)
    q, k, v = (rng.normal(size=s).astype(np.float32) for s in ((B, T, N, H), (B, T, K, H), (B, T, K, H)))
    kv_len = np.array([T, 37], np.int32)  # one full row, one right-padded
    return [jnp.asarray(x, dtype) for x in (q, k, v)] + [jnp.asarray(kv_len)]


def test_numpy_attention_reference_matches_xla_on_cpu():
    """The reference the GPU tests use, against XLA's attention in float32 (runs everywhere)."""
    q, k, v, kv_len = _qkv(jnp.float32)
    out = layers.attention(q, k, v, implementation="xla", kv_lengths=kv_len)
    assert _rel(out, np_attention(q, k, v, kv_len)) < 1e-5


@pytest.mark.gpu
def test_cudnn_attention_matches_the_reference():
    q, k, v, kv_len = _qkv(jnp.bfloat16)
    f = jax.jit(lambda q, k, v, n: layers.attention(q, k, v, implementation="cudnn", kv_lengths=n))
    assert "cudnn" in f.lower(q, k, v, kv_len).compile().as_text().lower()  # the fused kernel really runs
    out = f(q, k, v, kv_len)
    ref = np_attention(q.astype(jnp.float32), k.astype(jnp.float32), v.astype(jnp.float32), kv_len)
    assert out.dtype == jnp.bfloat16 and _rel(out, ref) < 1e-2  # bf16 output: 8 mantissa bits
    xla = layers.attention(q, k, v, implementation="xla", kv_lengths=kv_len)
    assert _rel(out, xla) < 1e-2


@pytest.mark.gpu
def test_model_with_cudnn_attention_matches_xla_attention():
    """The debug model in bf16 with attention_impl="cudnn" vs "xla": same weights, same outputs."""
    cfgs = {impl: get_model_config("debug", lora_rank=0, dtype="bfloat16", attention_impl=impl)
            for impl in ("xla", "cudnn")}
    _, state = nnx.split(cfgs["xla"].create(jax.random.key(1)))
    obs = cfgs["xla"].fake_obs(2, rng=3)
    outs = {}
    for impl, cfg in cfgs.items():
        graphdef, _ = nnx.split(nnx.eval_shape(lambda: cfg.create(jax.random.key(0))))
        outs[impl] = jax.jit(vla.forward, static_argnums=0)(graphdef, state, obs)
    assert _rel(outs["cudnn"].logits, outs["xla"].logits) < 2e-2
    assert _rel(outs["cudnn"].cont_actions, outs["xla"].cont_actions) < 2e-2


@pytest.fixture(scope="module")
def trained_on_gpu():
    """The debug model with non-zero LoRA adapters (as after training), on the GPU."""
    cfg = get_model_config("debug")
    graphdef, state = nnx.split(cfg.create(jax.random.key(3)))
    rng = np.random.default_rng(0)
    flat = dict(nnx.to_flat_state(state))
    for p, v in flat.items():
        if p[-1] == "lora_b":
            flat[p] = v.replace(jnp.asarray(rng.normal(size=v.shape) * 0.05, v.dtype))
    state = jax.device_put(nnx.from_flat_state(flat), jax.devices("gpu")[0])
    obs = cfg.fake_obs(2, rng=5)
    with jax.default_matmul_precision("highest"):  # no TF32: the exact layouts must agree to float32
        ref = jax.jit(vla.forward, static_argnums=0)(graphdef, state, obs)
    return cfg, state, obs, ref


@pytest.mark.gpu
@pytest.mark.parametrize("unroll,fuse", [(True, False), (True, True), (False, True)])
def test_exact_serving_layouts_on_gpu(trained_on_gpu, unroll, fuse):
    cfg, state, obs, ref = trained_on_gpu
    cfg_i, graphdef_i, state_i = inference.prepare_inference(cfg, state, unroll=unroll, fuse=fuse)
    assert all(x.devices() == {jax.devices("gpu")[0]} for x in jax.tree_util.tree_leaves(state_i))
    with jax.default_matmul_precision("highest"):
        out = jax.jit(vla.forward, static_argnums=0)(graphdef_i, state_i, obs)
    assert _rel(out.logits, ref.logits) < 1e-4 and _rel(out.cont_actions, ref.cont_actions) < 1e-4


@pytest.mark.gpu
@pytest.mark.parametrize("mode", quant.MODES)
def test_quant_linear_on_gpu_matches_its_definition(mode):
    """The 8-bit GEMMs as the GPU runs them (fp8: the e4m3 tensor-core path) vs the float64
    transcription of their definition (tests/models/test_inference.py)."""
    from tests.models.test_inference import _np_quant_linear

    rng = np.random.default_rng(1)
    x = rng.normal(size=(3, 64, 128)).astype(np.float32)
    kernel = (rng.normal(size=(128, 96)) * rng.uniform(0.01, 1.0, size=(1, 96))).astype(np.float32)
    lin = quant.QuantLinear(128, 96, mode=mode, dtype="float32")
    q, s = quant.quantize_kernel(jnp.asarray(kernel), mode)
    lin.qweight[...] = q
    lin.w_scale[...] = s
    y = jax.device_put(x, jax.devices("gpu")[0])
    out = np.asarray(nnx.jit(lambda m, v: m(v))(lin, y))
    assert _rel(out, _np_quant_linear(x, kernel, mode)) < 5e-3  # GPU GEMMs accumulate in their own order


@pytest.mark.gpu
@pytest.mark.parametrize("mode", quant.MODES)
def test_quantized_model_on_gpu_stays_close(trained_on_gpu, mode):
    cfg, state, obs, ref = trained_on_gpu
    cfg_i, graphdef_i, state_i = inference.prepare_inference(cfg, state, quant_mode=mode)
    out = jax.jit(vla.forward, static_argnums=0)(graphdef_i, state_i, obs)
    assert _rel(out.cont_actions, ref.cont_actions) < {"fp8": 0.3, "int8": 0.05, "int4": 0.6}[mode]  # as on the CPU
    assert np.isfinite(np.asarray(out.logits)).all()
