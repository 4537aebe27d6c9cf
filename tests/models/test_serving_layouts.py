"""The named serving layouts (models/inference.py) and their quantizers (models/quant.py):
int8 / int4 quantize -> dequantize against NumPy transcriptions, the weight-bytes function
against hand-counted bytes (debug config, and the 7B from abstract shapes: int8 fits a 24 GB
card), and each layout's accuracy on the debug model against the float32 model, with thresholds
a broken layout fails (a corrupted scale is caught by the same check)."""

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest
from flax import nnx

from evla_jax.models import inference, quant
from evla_jax.models.config import get_model_config


# ---------------------------------------------------------------- quantize -> dequantize vs NumPy
def _np_int8(kernel):
    w = np.asarray(kernel, np.float32).T
    amax = np.abs(w).max(axis=1)
    s = np.where(amax > 0, amax / np.float32(127), np.float32(1)).astype(np.float32)
    return np.clip(np.round(w / s[:, None]), -127, 127).astype(np.int8), s


def _np_int4(kernel, group):
    w = np.asarray(kernel, np.float32).T
    out, n = w.shape
    wg = w.reshape(out, n // group, group)
    amax = np.abs(wg).max(axis=-1)
    s = np.where(amax > 0, amax / np.float32(7), np.float32(1)).astype(np.float32)
    q = np.clip(np.round(wg / s[..., None]), -7, 7).astype(np.int8).reshape(out, n)
    return q, s


def test_int8_quantize_dequantize_matches_numpy():
    rng = np.random.default_rng(0)
    kernel = rng.normal(size=(96, 24)).astype(np.float32)
    kernel[:, 3] = 0.0
    q, s = quant.quantize_kernel(jnp.asarray(kernel), "int8")
    nq, ns = _np_int8(kernel)
    assert q.dtype == jnp.int8
    np.testing.assert_array_equal(np.asarray(q), nq)
    np.testing.assert_allclose(np.asarray(s), ns, rtol=3e-7)  # XLA may divide by a reciprocal: 1 ulp
    back = np.asarray(quant.dequantize_kernel(q, s))
    np.testing.assert_allclose(back, (nq.astype(np.float32) * ns[:, None]).T, rtol=1e-6)
    assert np.all(back[:, 3] == 0) and s[3] == 1.0


@pytest.mark.parametrize("n_in,group,want_g", [(96, 32, 32), (96, 128, 96), (100, 32, 25), (64, 0, 64)])
def test_int4_quantize_dequantize_matches_numpy(n_in, group, want_g):
    assert quant.int4_group(n_in, group) == want_g
    rng = np.random.default_rng(1)
    kernel = (rng.normal(size=(n_in, 12)) * rng.uniform(0.1, 3.0, size=(n_in, 1))).astype(np.float32)
    kernel[:want_g, 5] = 0.0  # one all-zero group: scale 1, exact zeros
    q, s = quant.quantize_kernel(jnp.asarray(kernel), "int4", group)
    nq, ns = _np_int4(kernel, want_g)
    assert q.dtype == jnp.int4 and q.shape == (12, n_in) and s.shape == (12, n_in // want_g)
    np.testing.assert_array_equal(np.asarray(q.astype(jnp.int8)), nq)
    np.testing.assert_allclose(np.asarray(s), ns, rtol=3e-7)  # XLA may divide by a reciprocal: 1 ulp
    assert nq.min() >= -7 and nq.max() <= 7 and {-7, 7} <= set(np.unique(nq))  # +-amax are both used
    assert s[5, 0] == 1.0 and np.all(nq[5, :want_g] == 0)
    back = np.asarray(quant.dequantize_kernel(q, s))  # "in out"
    ref = (nq.astype(np.float32).reshape(12, -1, want_g) * ns[..., None]).reshape(12, n_in).T
    np.testing.assert_allclose(back, ref, rtol=1e-6)
    step = np.repeat(ns, want_g, axis=1).T
    assert np.all(np.abs(back - kernel) <= 0.5 * step * (1 + 1e-6))


def test_int4_group_rule_and_errors():
    assert [quant.int4_group(n) for n in (4096, 11008, 64, 1376)] == [128, 128, 64, 86]
    with pytest.raises(ValueError, match="group_size"):
        quant.int4_group(64, -1)
    with pytest.raises(ValueError, match="quantization mode"):
        quant.QuantLinear(8, 8, mode="int3")


# ---------------------------------------------------------------- weight bytes
def test_weight_bytes_counts_bits_per_dtype():
    tree = {"a": jnp.zeros((3, 5), jnp.int4), "b": jnp.zeros((2, 3), jnp.bfloat16),
            "c": jnp.zeros((4,), jnp.float32), "d": jax.ShapeDtypeStruct((7,), jnp.int8)}
    assert inference.weight_bytes(tree) == 8 + 12 + 16 + 7  # int4: 15 nibbles -> 8 bytes
    plain = {k: v for k, v in tree.items() if k in ("b", "c")}
    assert inference.weight_bytes(plain) == sum(x.nbytes for x in plain.values())


def _debug_llm_bytes(layout: str, group: int = 128) -> int:
    """Hand count of the debug decoder's bytes: D 64, 4 heads of 16 (2 kv), F 128, 2 layers, f32."""
    D, H, K, hd, F, L = 64, 4, 2, 16, 128, 2
    linears = {"qkv": (D, (H + 2 * K) * hd), "o": (H * hd, D), "gate_up": (D, 2 * F), "down": (F, D)}
    norms = 2 * D * 4
    per_layer = norms
    for n_in, n_out in linears.values():
        if layout == "fused":
            per_layer += n_in * n_out * 4
        elif layout == "int8":
            per_layer += n_in * n_out + n_out * 4
        else:  # int4: half a byte a weight, one float32 scale per group
            per_layer += n_in * n_out // 2 + n_out * (n_in // quant.int4_group(n_in, group)) * 4
    return L * per_layer


@pytest.mark.parametrize("layout,group", [("fused", 128), ("int8", 128), ("int4", 128), ("int4", 32)])
def test_layout_weight_bytes_match_a_hand_count(layout, group):
    cfg = get_model_config("debug")
    kw = dict(inference.SERVING_LAYOUTS[layout], quant_group=group)
    _, abstract = nnx.split(nnx.eval_shape(lambda: inference.inference_config(cfg, **kw).create(jax.random.key(0))))
    llm = {p: v for p, v in nnx.to_flat_state(abstract) if p[:2] == ("language_model", "layers")}
    assert inference.weight_bytes([v.get_value() for v in llm.values()]) == _debug_llm_bytes(layout, group)
    if group == 128:
        assert inference.layout_weight_bytes(cfg, layout)["llm_layers"] == _debug_llm_bytes(layout)
        # and everything else is untouched by the layout
        rest = {k: v for k, v in inference.layout_weight_bytes(cfg, layout).items() if k not in ("llm_layers", "total")}
        assert rest == {k: v for k, v in inference.layout_weight_bytes(cfg, "fused").items()
                        if k not in ("llm_layers", "total")}


def test_7b_weight_bytes_and_the_24gb_card():
    """From abstract shapes only (nothing allocated): Llama-2-7B's decoder by hand, per layout."""
    cfg = get_model_config("7b")
    d, f, n = 4096, 11008, 32
    weights = d * 3 * d + d * d + d * 2 * f + f * d  # q|k|v, o, gate|up, down per layer
    outs = 3 * d + d + 2 * f + d
    norms = 2 * d * 2  # bf16
    b = {L: inference.layout_weight_bytes(cfg, L) for L in ("fused", "int8", "int4")}
    assert b["fused"]["llm_layers"] == n * (2 * weights + norms)
    assert b["int8"]["llm_layers"] == n * (weights + 4 * outs + norms)
    groups = (3 * d) * (d // 128) + d * (d // 128) + 2 * f * (d // 128) + d * (f // 128)
    assert b["int4"]["llm_layers"] == n * (weights // 2 + 4 * groups + norms)
    assert 15.5e9 < b["fused"]["total"] < 15.8e9  # bf16: ~13 GB decoder + vision, projector, heads
    assert b["int8"]["total"] < 9.3e9 and b["int4"]["total"] < 6.2e9
    assert b["int8"]["total"] + 4 * 2**30 < 24e9  # a 24 GB card keeps > 4 GiB for activations and XLA


# ---------------------------------------------------------------- accuracy on the debug model
# Against the float32 model, each layout in bf16 (the 7B's numerics), random weights of sane scale.
# Thresholds: about 3x what the layouts reach here (benchmarks/results/serving_layouts_cpu.json).
BOUNDS = {"fused": dict(kl_bins_max=1e-3, ids_equal=1.0, cont_rel=0.06),
          "int8": dict(kl_bins_max=2e-3, ids_equal=0.95, cont_rel=0.1),
          "fp8": dict(kl_bins_max=2e-2, ids_equal=0.7, cont_rel=0.45),
          "int4": dict(kl_bins_max=0.4, ids_equal=0.0, cont_rel=0.9)}


def _within(m, bound):
    return (m["kl_bins_max"] <= bound["kl_bins_max"] and m["ids_equal"] >= bound["ids_equal"]
            and m["cont_rel"] <= bound["cont_rel"])


@pytest.fixture(scope="module")
def accuracy():
    from benchmarks.serving_layouts import accuracy_rows, reference

    ref = reference("debug", seed=0, batch=2)
    rows = {r["layout"]: r for r in accuracy_rows("debug", ["fused", "int8", "int4", "fp8"], ref=ref)}
    return ref, rows


def test_layouts_stay_close_to_the_float32_model(accuracy):
    _, rows = accuracy
    for layout, bound in BOUNDS.items():
        assert _within(rows[layout], bound), (layout, rows[layout])
    # fewer bits, larger error: the metrics rank the layouts as their precision does
    kl = {k: rows[k]["kl_bins_max"] for k in rows}
    assert kl["fused"] < kl["int8"] < kl["int4"] and kl["int8"] < kl["fp8"]
    assert rows["fused"]["cont_rel"] < rows["int8"]["cont_rel"] < rows["int4"]["cont_rel"]
    assert rows["int4"]["weight_bytes"] < rows["int8"]["weight_bytes"] < rows["fused"]["weight_bytes"]


def test_a_corrupted_layout_fails_the_same_check(accuracy):
    """int8 with one layer's down_proj scales off by 30%: the int8 bound must catch it."""
    from benchmarks.serving_layouts import metrics
    from evla_jax.models import vla

    (base, state, obs, ref_out), _ = accuracy
    cfg_i, g_i, st_i = inference.to_serving_layout(base.replace(dtype="bfloat16", param_dtype="bfloat16"),
                                                   state, "int8")
    flat = dict(nnx.to_flat_state(st_i))
    p = ("language_model", "layers", 1, "mlp", "down_proj", "w_scale")
    flat[p] = flat[p].replace(flat[p][...] * 1.3)
    out = jax.jit(vla.predict, static_argnums=0)(g_i, nnx.from_flat_state(flat), obs)
    assert not _within(metrics(ref_out, out), BOUNDS["int8"])


def test_named_layouts_are_clear_errors():
    cfg = get_model_config("debug")
    with pytest.raises(ValueError, match="serving layout"):
        inference.serving_config(cfg, "int2")
    assert inference.serving_config(cfg, "as_trained") is cfg
    c = inference.serving_config(cfg, "int4")
    assert c.weight_quant == "int4" and c.fused_projections and not c.scan_layers and c.lora_rank == 0
    assert np.dtype(ml_dtypes.int4).itemsize == 1  # why weight_bytes does not use nbytes for int4
