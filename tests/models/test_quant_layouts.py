"""The serving layouts of issue 43: every quantized linear against an independent NumPy float64
dequantize-then-matmul, int8g's group scales (the layout chosen by benchmarks/quant_error.py),
its exact weight bytes, the vision-MLP padding (serving_pad.py: the same function), and the HLO
pad parser of benchmarks/quant_gpu_pad.py."""

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest
from flax import nnx

from evla_jax.models import inference, quant, serving_pad
from evla_jax.models.config import get_model_config


# ---------------------------------------------------------------- NumPy float64 references
def np_dequant(kernel, mode, group):
    """kernel "in out" float64 -> the layout's dequantized kernel "in out" (float64)."""
    w = np.asarray(kernel, np.float64).T  # "out in"
    n_out, n_in = w.shape
    if mode == "fp8":
        s = np.abs(w).max(1, keepdims=True) / 448.0
        s = np.where(s > 0, s, 1.0).astype(np.float32).astype(np.float64)
        q = (w / s).astype(np.float32).astype(ml_dtypes.float8_e4m3fn).astype(np.float64)
        return (q * s).T
    qmax = 7.0 if mode == "int4" else 127.0
    g = n_in if mode == "int8" else group
    wg = w.reshape(n_out, n_in // g, g)
    s = np.abs(wg).max(-1, keepdims=True) / qmax
    s = np.where(s > 0, s, 1.0).astype(np.float32).astype(np.float64)
    return (np.clip(np.round(wg / s), -qmax, qmax) * s).reshape(n_out, n_in).T


def np_fp8_rows(x):
    x = np.asarray(x, np.float64)
    s = np.abs(x).max(-1, keepdims=True) / 448.0
    s = np.where(s > 0, s, 1.0).astype(np.float32).astype(np.float64)
    return (x / s).astype(np.float32).astype(ml_dtypes.float8_e4m3fn).astype(np.float64) * s


def _layer_out(kernel, x, mode, group, dtype):
    lin = nnx.eval_shape(lambda: quant.QuantLinear(kernel.shape[0], kernel.shape[1], mode=mode, dtype=dtype,
                                                   group_size=group))
    q, s = quant.quantize_kernel(jnp.asarray(kernel), mode, group)
    lin.qweight.set_value(q)
    lin.w_scale.set_value(s)
    return np.asarray(lin(jnp.asarray(x)).astype(jnp.float32), np.float64)


def _rel(a, b):
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def _draw(n_in=256, n_out=48, m=8, seed=0):
    rng = np.random.default_rng(seed)
    col = np.exp(0.5 * rng.standard_normal(n_in))  # uneven input channels, as trained weights have
    col[rng.choice(n_in, 3, replace=False)] *= 10.0
    kernel = (rng.standard_t(5, (n_in, n_out)) * col[:, None] / np.sqrt(n_in)).astype(np.float32)
    kernel[:, 7] = 0.0  # an all-zero channel: scale 1, exact zeros
    x = rng.standard_normal((m, n_in)).astype(ml_dtypes.bfloat16).astype(np.float32)  # bf16-exact inputs
    return kernel, x


@pytest.mark.parametrize("mode,group", [("int8", 0), ("int8g", 64), ("int8g", 32), ("int4", 64), ("fp8", 0)])
def test_each_layout_matches_numpy_dequantize_then_matmul(mode, group):
    kernel, x = _draw()
    xr = np_fp8_rows(x) if mode == "fp8" else x.astype(np.float64)
    ref = xr @ np_dequant(kernel, mode, group)
    # float32 compute: only the float32 accumulation differs from float64
    assert _rel(_layer_out(kernel, x, mode, group, "float32"), ref) < 2e-6
    # bf16 compute (the 7B's): within bf16 rounding of the dequantized weight and the output
    assert _rel(_layer_out(kernel, x, mode, group, "bfloat16"), ref) < 8e-3
    if mode in quant.GROUPED:  # the same codes read with another group length: far off
        wrong = xr @ np_dequant(kernel, mode, group * 2)
        assert _rel(_layer_out(kernel, x, mode, group, "float32"), wrong) > 1e-3


def test_int8g_round_trip_and_group_rule():
    kernel, _ = _draw(n_in=96, n_out=12)
    q, s = quant.quantize_kernel(jnp.asarray(kernel), "int8g", 128)  # 128 > 96: one group, = int8 per channel
    q1, s1 = quant.quantize_kernel(jnp.asarray(kernel), "int8", 0)
    assert q.dtype == jnp.int8 and s.shape == (12, 1)
    np.testing.assert_array_equal(np.asarray(q), np.asarray(q1))
    q, s = quant.quantize_kernel(jnp.asarray(kernel), "int8g", 40)  # largest divisor of 96 <= 40: 32
    assert s.shape == (12, 3) and quant.scale_shape("int8g", 96, 12, 40) == (12, 3)
    np.testing.assert_allclose(np.asarray(quant.dequantize_kernel(q, s)), np_dequant(kernel, "int8g", 32), rtol=1e-6)
    assert np.all(np.asarray(q)[7] == 0) and np.all(np.asarray(s)[7] == 1.0)


def test_group_scales_cut_the_error_of_uneven_channels():
    """Why int8g: with outlier input channels a per-channel int8 scale is set by the outliers; per
    group of 32 only their groups pay (measured at 7B shapes in benchmarks/quant_error.py)."""
    kernel, x = _draw(n_in=512, n_out=64, m=16, seed=3)
    ref = x.astype(np.float64) @ kernel.astype(np.float64)
    e8 = _rel(x.astype(np.float64) @ np_dequant(kernel, "int8", 0), ref)
    e8g = _rel(x.astype(np.float64) @ np_dequant(kernel, "int8g", 32), ref)
    e4 = _rel(x.astype(np.float64) @ np_dequant(kernel, "int4", 32), ref)
    assert e8g < 0.7 * e8 and e8 < e4


def test_int8g_config_and_7b_weight_bytes():
    cfg = get_model_config("7b")
    c = inference.serving_config(cfg, "int8g")
    assert c.weight_quant == "int8g" and c.quant_group_size == 32 and inference.describe(c).endswith("int8g32+auto-attn")
    d, f, n = 4096, 11008, 32
    outs = 3 * d + d + 2 * f + d
    groups = (3 * d + d + 2 * f) * (d // 32) + d * (f // 32)
    b8 = inference.layout_weight_bytes(cfg, "int8")
    b8g = inference.layout_weight_bytes(cfg, "int8g")
    assert b8g["llm_layers"] - b8["llm_layers"] == n * 4 * (groups - outs)  # float32 group scales
    assert b8g["total"] + 4 * 2**30 < 24e9  # still a 24 GB card's layout
    with pytest.raises(ValueError, match="weight_quant"):
        cfg.replace(weight_quant="int8x")


# ---------------------------------------------------------------- padding the vision MLP once
def test_padded_vision_mlp_is_the_same_function():
    from benchmarks.common import random_state
    from evla_jax.models import vla

    cfg = get_model_config("debug", lora_rank=0)
    cfg_i = inference.serving_config(cfg, "fused")
    _, state = random_state(cfg, 0)
    _, g_i, st_i = inference.to_serving_layout(cfg, state, "fused")
    cfg_p, g_p, st_p = serving_pad.pad_vit_mlp(cfg_i, st_i, multiple=64)
    assert (cfg_p.dino.mlp_dim, cfg_p.siglip.mlp_dim) == (serving_pad.padded_width(cfg.dino.mlp_dim, 64),
                                                          serving_pad.padded_width(cfg.siglip.mlp_dim, 64))
    assert cfg_p.siglip.mlp_dim > cfg.siglip.mlp_dim  # the debug SigLIP width (96) does get padded
    flat = dict(nnx.to_flat_state(st_p))
    fc1 = flat[("vision_backbone", "fused_featurizer", "blocks", 0, "mlp", "fc1", "kernel")][...]
    assert fc1.shape[-1] == cfg_p.siglip.mlp_dim and not np.any(np.asarray(fc1[:, cfg.siglip.mlp_dim:]))
    obs = cfg.fake_obs(1, rng=5)
    vis = lambda g, s: nnx.merge(g, s).vision_backbone([obs.image])  # noqa: E731
    a, b = jax.jit(vis, static_argnums=0)(g_i, st_i), jax.jit(vis, static_argnums=0)(g_p, st_p)
    np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="multiple"):
        serving_pad.padded_width(10, 0)


def test_hlo_pad_parser_and_the_suggested_multiple():
    from benchmarks.quant_gpu_pad import hlo_pads, suggested_multiple

    text = jax.jit(lambda x: jnp.pad(x, ((0, 0), (0, 12))) * 2).lower(jnp.ones((3, 20))).compile().as_text()
    pads = hlo_pads(text)
    assert any(p["operand"] == [3, 20] and p["result"] == [3, 32] for p in pads), text[:2000]
    line = "%pad.3 = bf16[1152,4352]{1,0} pad(bf16[1152,4304]{1,0} %p.1, bf16[] %c), padding=0_0x0_48"
    pads = hlo_pads(line)
    assert pads == [dict(dtype="bf16", operand=[1152, 4304], result=[1152, 4352], count=1)]
    assert suggested_multiple(pads, {4304, 4096}) == 64  # 4304 -> 4352 = 68 x 64
    assert suggested_multiple(pads, {4096}) is None
