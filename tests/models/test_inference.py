"""Serving layouts (models/inference.py, models/quant.py): unrolled / fused layouts compute the same
function as the trained model; fp8 / int8 / int4 layers match a NumPy float64 transcription of their
definition."""

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest
from flax import nnx

from evla_jax.models import inference, quant, vla


def _rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@pytest.fixture(scope="module")
def trained(cfg):
    """The debug model with LoRA adapters that are NOT zero (as after training)."""
    graphdef, state = nnx.split(cfg.create(jax.random.key(3)))
    rng = np.random.default_rng(0)
    flat = dict(nnx.to_flat_state(state))
    for p, v in flat.items():
        if p[-1] == "lora_b":
            flat[p] = v.replace(jnp.asarray(rng.normal(size=v.shape) * 0.05, v.dtype))
    state = nnx.from_flat_state(flat)
    obs = cfg.fake_obs(2, rng=5)
    return graphdef, state, obs, vla.forward(graphdef, state, obs)


fwd = jax.jit(vla.forward, static_argnums=0)


@pytest.mark.parametrize("unroll,fuse", [(True, False), (True, True), (False, True)])
def test_exact_layouts_compute_the_same_function(cfg, trained, unroll, fuse):
    _, state, obs, ref = trained
    cfg_i, graphdef_i, state_i = inference.prepare_inference(cfg, state, unroll=unroll, fuse=fuse)
    assert cfg_i.lora_rank == 0 and cfg_i.scan_layers == (not unroll) and cfg_i.fused_projections == fuse
    paths = {p for p, _ in nnx.to_flat_state(state_i)}
    if fuse:
        assert not any("q_proj" in p or "gate_proj" in p for p in paths)
    out = fwd(graphdef_i, state_i, obs)
    assert _rel(out.logits, ref.logits) < 1e-5
    assert _rel(out.cont_actions, ref.cont_actions) < 1e-5
    np.testing.assert_array_equal(vla.policy_from_forward(out, cfg_i).disc_ids,
                                  vla.policy_from_forward(ref, cfg).disc_ids)


def test_fused_kernel_is_the_concatenation(cfg, trained):
    _, state, _, _ = trained
    merged = dict(nnx.to_flat_state(inference.prepare_inference(cfg, state, fuse=False)[2]))
    fused = dict(nnx.to_flat_state(inference.prepare_inference(cfg, state, fuse=True)[2]))
    L = ("language_model", "layers", 1)
    qkv = np.asarray(fused[L + ("self_attn", "qkv_proj", "kernel")][...])
    parts = [np.asarray(merged[L + ("self_attn", n, "kernel")][...]) for n in ("q_proj", "k_proj", "v_proj")]
    np.testing.assert_array_equal(qkv, np.concatenate(parts, axis=1))
    assert qkv.shape[1] == (cfg.llm_heads + 2 * cfg.llm_kv_heads) * cfg.llm_width // cfg.llm_heads


def _np_int4_weight(w, group):
    """w "out in" float64 -> the dequantized int4 weight: per group of `group` inputs, scale =
    amax / 7, q = round-half-even(w / scale) in [-7, 7]; all-zero groups get scale 1."""
    out, n = w.shape
    wg = w.reshape(out, n // group, group)
    amax = np.abs(wg).max(axis=-1)
    s = np.where(amax > 0, amax / 7.0, 1.0).astype(np.float32).astype(np.float64)  # scales stored float32
    q = np.clip(np.round(wg / s[..., None]), -7, 7)
    return (q * s[..., None]).reshape(out, n)


def _np_quant_linear(x, kernel, mode, group=128):
    """float64 transcription of quant.QuantLinear's definition (ml_dtypes for the fp8 rounding)."""
    x, w = np.asarray(x, np.float64), np.asarray(kernel, np.float64).T  # w "out in"
    if mode == "int4":
        g = max(d for d in range(1, min(group, w.shape[1]) + 1) if w.shape[1] % d == 0)
        return x @ _np_int4_weight(w, g).T
    qmax = 448.0 if mode == "fp8" else 127.0
    amax = np.abs(w).max(axis=1)
    ws = np.where(amax > 0, amax / qmax, 1.0)
    if mode == "fp8":
        wq = np.clip(w / ws[:, None], -448, 448).astype(np.float32).astype(ml_dtypes.float8_e4m3fn).astype(np.float64)
        xa = np.abs(x).max(axis=-1)
        xs = np.where(xa > 0, xa / 448.0, 1.0)
        xq = np.clip(x / xs[..., None], -448, 448).astype(np.float32).astype(ml_dtypes.float8_e4m3fn).astype(np.float64)
        return (xq @ wq.T) * xs[..., None] * ws[None, :]
    wq = np.clip(np.round(w / ws[:, None]), -127, 127)
    return (x @ wq.T) * ws[None, :]


@pytest.mark.parametrize("mode,group", [("fp8", 128), ("int8", 128), ("int4", 128), ("int4", 16)])
def test_quant_linear_matches_its_definition(mode, group):
    rng = np.random.default_rng(1)
    x = rng.normal(size=(3, 5, 48)).astype(np.float32)
    kernel = (rng.normal(size=(48, 40)) * rng.uniform(0.01, 1.0, size=(1, 40))).astype(np.float32)
    kernel[:, 7] = 0.0  # an all-zero channel: scale 1, exact zeros
    lin = quant.QuantLinear(48, 40, mode=mode, dtype="float32", group_size=group)
    q, s = quant.quantize_kernel(jnp.asarray(kernel), mode, group)
    assert s.shape == ((40, 48 // min(group, 48)) if mode == "int4" else (40,))
    lin.qweight[...] = q
    lin.w_scale[...] = s
    y = np.asarray(lin(jnp.asarray(x)))
    ref = _np_quant_linear(x, kernel, mode, group)
    assert _rel(y, ref) < 1e-5  # same rounding: only the float32 accumulation differs
    assert np.all(y[..., 7] == 0)
    # and the quantized layer approximates the float layer to the format's precision
    exact = x.astype(np.float64) @ kernel.astype(np.float64)
    assert _rel(y, exact) < {"fp8": 0.08, "int8": 0.01, "int4": 0.2}[mode]
    if mode == "int4" and group < 48:  # smaller groups, smaller error than one scale per channel
        coarse = np.asarray(quant.dequantize_kernel(*quant.quantize_kernel(jnp.asarray(kernel), "int4", 0)))
        assert _rel(y, exact) < _rel(x.astype(np.float64) @ coarse, exact)


@pytest.mark.parametrize("mode", quant.MODES)
def test_quantize_kernel_error_bound(mode):
    rng = np.random.default_rng(2)
    kernel = jnp.asarray(rng.normal(size=(64, 32)).astype(np.float32))
    q, s = quant.quantize_kernel(kernel, mode, 16)
    assert q.shape == (32, 64) and s.shape == ((32, 4) if mode == "int4" else (32,))
    back = np.asarray(quant.dequantize_kernel(q, s))
    err = np.abs(back - np.asarray(kernel))
    if mode == "int8":  # rounding to the nearest step: at most half a step
        assert np.all(err <= 0.5 * np.asarray(s)[None, :] + 1e-7)
    elif mode == "int4":  # half a step of each input's own group (group g of in = i // 16)
        step = np.repeat(np.asarray(s), 16, axis=1).T  # "in out"
        assert np.all(err <= 0.5 * step + 1e-6)
        assert np.asarray(q.astype(jnp.int8)).min() >= -7 and np.asarray(q.astype(jnp.int8)).max() <= 7
    else:  # e4m3: 3 mantissa bits -> relative error <= 2^-4 for normal values
        assert np.all(err <= np.abs(np.asarray(kernel)) * 2.0**-4 + 2.0**-9 * np.asarray(s)[None, :])


@pytest.mark.parametrize("mode", quant.MODES)
def test_quantized_model_stays_close(cfg, trained, mode):
    _, state, obs, ref = trained
    cfg_i, graphdef_i, state_i = inference.prepare_inference(cfg, state, quant_mode=mode)
    assert cfg_i.weight_quant == mode
    out = fwd(graphdef_i, state_i, obs)
    # debug widths (64) average little rounding away; the 7B figures are in benchmarks/RESULTS.md
    assert _rel(out.cont_actions, ref.cont_actions) < {"fp8": 0.3, "int8": 0.05, "int4": 0.6}[mode]
    assert np.isfinite(np.asarray(out.logits)).all()


def test_bad_requests_are_clear_errors(cfg, trained):
    _, state, _, _ = trained
    with pytest.raises(ValueError, match="quant_mode"):
        inference.prepare_inference(cfg, state, quant_mode="int3")
    cfg_i, _, state_i = inference.prepare_inference(cfg, state)
    with pytest.raises(ValueError, match="already an inference layout"):
        inference.prepare_inference(cfg_i, state_i)
    with pytest.raises(ValueError, match="lora_rank=0"):
        cfg.replace(fused_projections=True)  # adapters and the fused layout do not mix
    with pytest.raises(ValueError, match="weight_quant"):
        cfg.replace(lora_rank=0, weight_quant="fp4")
