"""Which int8 / int4 weight layout meets the accuracy bar: quantization error measured on the CPU.

    python benchmarks/quant_error.py --matmul                 # single 7B-shape GEMMs, ~2 min
    python benchmarks/quant_error.py --size=small             # end to end, random weights, ~6 min
    python benchmarks/quant_error.py --size=7b-d2             # 7B width (4096 / 11008), 2 decoder layers

1. --matmul: one decoder GEMM at the 7B's shapes (gate|up "4096 x 11008", down "11008 x 4096"),
   M = 64 tokens, two weight statistics: "gauss" (what the GPU parity draws: N(0, 1/fan_in) in
   bf16) and "llama" (a stand-in for trained Llama weights: Student-t(5) entries, log-normal
   per-input-channel scales and 0.5% outlier input channels x8, activations with outlier channels
   x20; no real checkpoint is read). Reference: float64 X @ W with W the bf16 weights the fused
   layout serves. Columns: `quant` = the layout's error in float64 (NumPy dequantize-then-matmul:
   the quantization alone), `layer` = models/quant.QuantLinear's bf16 output (what serves), and
   `bf16` = the fused layout's own bf16 GEMM error on the same inputs (the noise floor).
2. --size: the whole policy (forward + both heads) on random weights in each layout, against the
   float32 model and against our fused bf16 layout. The quantization's own share is
   q = sqrt(cont_rel(layout vs f32)^2 - cont_rel(fused vs f32)^2) (bf16 noise and quantization
   error independent); `pred_7b` scales q by the 7B's bf16 noise over this model's (GPU,
   2026-12-25: fused vs torch fp32 cont rel 2.09e-2) and adds it in quadrature to the fused
   layout's 2.73e-2 vs torch bf16: an estimate of the 7B's cont rel vs torch bf16, which
   benchmarks/gpu_call_serving.sh a measures.
Layout specs: fused, int8 (per channel), int8g:G, int4:G (groups of G inputs; 0 = per channel), fp8.
Results: a table, and JSON (date, command, machine) at --out (benchmarks/results/quant_error_cpu.json).
This file measures; it changes no layout and no table that serving reads.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

GPU_7B = dict(fused_vs_torch_bf16=2.734e-2, torch_bf16_vs_fp32=2.100e-2, fused_vs_torch_fp32=2.094e-2)
MATMUL_SPECS = ("int8", "int8g:128", "int8g:64", "int8g:32", "int4:0", "int4:128", "int4:64", "int4:32", "fp8w", "fp8")


def parse_spec(spec: str) -> tuple[str | None, int]:
    """'int8g:64' -> ('int8g', 64); 'fused' -> (None, 0); 'int8' -> ('int8', 0)."""
    mode, _, g = spec.partition(":")
    if mode == "fused":
        return None, 0
    if mode not in ("int8", "int8g", "int4", "fp8", "fp8w"):
        raise ValueError(f"layout spec {spec!r}; use fused, int8, int8g:G, int4:G, fp8")
    return mode, int(g or (128 if mode in ("int8g", "int4") else 0))


# ---------------------------------------------------------------- NumPy float64 reference quantizers
def np_quantize(w_out_in: np.ndarray, mode: str, group: int):
    """float64 dequantized weight "out in" of one layout (independent of models/quant.py)."""
    w = np.asarray(w_out_in, np.float64)
    if mode in ("fp8", "fp8w"):
        import ml_dtypes

        s = np.abs(w).max(1, keepdims=True) / 448.0
        s = np.where(s > 0, s, 1.0)
        return (w / s).astype(np.float32).astype(ml_dtypes.float8_e4m3fn).astype(np.float64) * s
    qmax = 127.0 if mode.startswith("int8") else 7.0
    n_out, n_in = w.shape
    g = n_in if (mode == "int8" or group == 0) else group
    if n_in % g:
        raise ValueError(f"group {g} does not divide {n_in}")
    wg = w.reshape(n_out, n_in // g, g)
    s = np.abs(wg).max(-1, keepdims=True) / qmax
    s = np.where(s > 0, s, 1.0).astype(np.float32).astype(np.float64)  # scales are stored in float32
    return (np.clip(np.round(wg / s), -qmax, qmax) * s).reshape(n_out, n_in)


def draw_matmul(kind: str, n_in: int, n_out: int, m: int, rng):
    """(x "m in", w "out in") in float32, bf16-representable (the served weights are bf16)."""
    import ml_dtypes

    if kind == "gauss":
        w = rng.standard_normal((n_out, n_in)) / np.sqrt(n_in)
        x = rng.standard_normal((m, n_in))
    elif kind == "llama":
        col = np.exp(0.3 * rng.standard_normal(n_in))
        col[rng.choice(n_in, max(1, n_in // 200), replace=False)] *= 8.0
        w = rng.standard_t(5, (n_out, n_in)) * col / np.sqrt(n_in) * 0.6
        x = rng.standard_normal((m, n_in))
        x[:, rng.choice(n_in, 6, replace=False)] *= 20.0
    else:
        raise ValueError(f"weight statistics {kind!r}; use gauss or llama")
    bf = lambda a: a.astype(np.float32).astype(ml_dtypes.bfloat16).astype(np.float32)  # noqa: E731
    return bf(x), bf(w)


def matmul_rows(kinds=("gauss", "llama"), shapes=((4096, 11008), (11008, 4096)), m=64, specs=MATMUL_SPECS,
                seed=0, log=print) -> list[dict]:
    import jax
    import jax.numpy as jnp

    from benchmarks.common import rel
    from evla_jax.models import quant

    rows = []
    for kind in kinds:
        for n_in, n_out in shapes:
            rng = np.random.default_rng(seed)
            x, w = draw_matmul(kind, n_in, n_out, m, rng)
            ref = x.astype(np.float64) @ w.astype(np.float64).T
            xb = jnp.asarray(x, jnp.bfloat16)
            wk = jnp.asarray(w.T, jnp.bfloat16)  # kernel "in out"
            bf16 = np.asarray(jax.lax.dot(xb, wk, preferred_element_type=jnp.float32).astype(jnp.bfloat16), np.float64)
            base = dict(weights=kind, n_in=n_in, n_out=n_out, m=m, bf16=rel(bf16, ref))
            for spec in specs:
                mode, g = parse_spec(spec)
                t = time.perf_counter()
                wq = np_quantize(w, mode, g)
                q_err = rel(x.astype(np.float64) @ wq.T, ref)
                layer_err = None
                if mode != "fp8w":  # fp8w: weights only, a NumPy-only row (no layer computes it)
                    lin = quant.QuantLinear(n_in, n_out, mode=mode, group_size=g)
                    qw, s = quant.quantize_kernel(jnp.asarray(w.T), mode, g)
                    lin.qweight.set_value(qw)
                    lin.w_scale.set_value(s)
                    y = np.asarray(jax.jit(lambda a: lin(a))(xb).astype(jnp.float32), np.float64)
                    layer_err = rel(y, ref)
                    if mode != "fp8":  # weight-only: the layer must match NumPy's dequantized weight
                        base_q = rel(y, x.astype(np.float64) @ wq.T)
                    else:
                        base_q = None
                else:
                    base_q = None
                rows.append(dict(base, layout=spec, quant=q_err, layer=layer_err, layer_vs_numpy=base_q,
                                 bits_per_weight=bits_per_weight(mode, g, n_in), seconds=time.perf_counter() - t))
                log({k: (f"{v:.3e}" if isinstance(v, float) else v) for k, v in rows[-1].items()})
    return rows


def bits_per_weight(mode, g, n_in) -> float:
    """Stored bits per weight including the float32 scales."""
    if mode is None:
        return 16.0
    bits = 4 if mode == "int4" else 8
    group = n_in if (mode in ("int8", "fp8", "fp8w") or g == 0) else g
    return bits + 32.0 / group


# ---------------------------------------------------------------- end to end
def e2e_config(size: str):
    """`small`, `debug`, or `7b-dN`: the 7B decoder width (4096 / 11008, 32 heads) with N layers,
    the small config's vision towers and a 1024-wide action head (fits a CPU)."""
    from evla_jax.models.config import get_model_config

    base = dict(lora_rank=0, remat=False, dtype="float32", param_dtype="float32")
    if size.startswith("7b-d"):
        small = get_model_config("small")
        return get_model_config("7b", llm_depth=int(size[4:]), dino=small.dino, siglip=small.siglip,
                                head_hidden_dim=1024, **base).replace(name=size)
    return get_model_config(size, **base)


def e2e_rows(size: str, specs, seed=0, batch=1, log=print) -> list[dict]:
    import jax

    from benchmarks.common import random_state
    from benchmarks.serving_layouts import metrics
    from evla_jax.models import inference, vla

    base = e2e_config(size)
    t = time.perf_counter()
    graphdef, state = random_state(base, seed)
    obs = base.fake_obs(batch, rng=seed + 1)
    predict = jax.jit(vla.predict, static_argnums=0)
    ref = predict(graphdef, state, obs)
    log(f"{size}: float32 reference in {time.perf_counter() - t:.1f} s")
    bf = base.replace(dtype="bfloat16", param_dtype="bfloat16")
    fused = None
    rows = []
    for spec in ("fused",) + tuple(s for s in specs if s != "fused"):
        mode, g = parse_spec(spec)
        t = time.perf_counter()
        cfg_i, g_i, st_i = inference.prepare_inference(bf, state, quant_mode=mode, quant_group=g or quant_group_default())
        out = predict(g_i, st_i, obs)
        del st_i
        if fused is None:
            fused = out
        row = dict(size=size, layout=spec, batch=batch, seed=seed, **metrics(ref, out))
        vs = metrics(fused, out)
        row.update(vs_fused_cont_rel=vs["cont_rel"], vs_fused_kl_bins_max=vs["kl_bins_max"],
                   vs_fused_ids_equal=vs["ids_equal"], seconds=time.perf_counter() - t)
        rows.append(row)
        log({k: (f"{v:.3e}" if isinstance(v, float) else v) for k, v in row.items()})
    n_fused = rows[0]["cont_rel"]  # this model's bf16 noise (fused vs float32)
    amp = GPU_7B["fused_vs_torch_fp32"] / max(n_fused, 1e-12)  # the 7B's bf16 noise / this model's
    for r in rows:
        # the quantization's own error: what the layout adds to bf16's noise, independent of it
        share = float(np.sqrt(max(r["cont_rel"] ** 2 - n_fused ** 2, 0.0)))
        r["quant_share_cont_rel"] = share
        r["pred_7b_cont_rel_vs_torch_bf16"] = float(np.hypot(GPU_7B["fused_vs_torch_bf16"], amp * share))
        r["pred_7b_meets_cont_bar"] = r["pred_7b_cont_rel_vs_torch_bf16"] <= 3e-2
    return rows


def quant_group_default() -> int:
    from evla_jax.models import quant

    return quant.INT4_GROUP


def print_tables(mm, e2e):
    if mm:
        print("\nsingle GEMMs, M=64, rel error vs float64 (quant: float64 dequantize-then-matmul; layer: "
              "QuantLinear bf16; bf16: the fused layout)")
        print(f"{'weights':7s} {'in x out':>12s} {'layout':10s} {'bits/w':>6s} {'quant':>9s} {'layer':>9s} {'bf16':>9s}")
        for r in mm:
            lay = "" if r["layer"] is None else f"{r['layer']:.2e}"
            print(f"{r['weights']:7s} {r['n_in']:>5d}x{r['n_out']:<6d} {r['layout']:10s} {r['bits_per_weight']:6.2f} "
                  f"{r['quant']:9.2e} {lay:>9s} {r['bf16']:9.2e}")
    if e2e:
        print("\nend to end (random weights): vs the float32 model, and the quantization's share vs our fused bf16")
        print(f"{'size':6s} {'layout':10s} {'KL max':>8s} {'ids':>5s} {'cont rel':>9s} {'vs fused':>9s} "
              f"{'pred 7B vs torch bf16':>22s}")
        for r in e2e:
            print(f"{r['size']:6s} {r['layout']:10s} {r['kl_bins_max']:8.1e} {r['ids_equal']:5.3f} {r['cont_rel']:9.2e} "
                  f"{r['vs_fused_cont_rel']:9.2e} {r['pred_7b_cont_rel_vs_torch_bf16']:15.2e} "
                  f"{'pass' if r['pred_7b_meets_cont_bar'] else 'FAIL'}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--matmul", action="store_true", help="the single-GEMM table")
    p.add_argument("--matmul-m", type=int, default=64)
    p.add_argument("--matmul-shapes", default="4096x11008,11008x4096")
    p.add_argument("--size", default="", help="end to end: small | debug | 7b-dN ('' for none)")
    p.add_argument("--layouts", default="fused,int8,int8g:128,int8g:64,int8g:32,int4:128,int4:32,fp8")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "quant_error_cpu.json"))
    a = p.parse_args(argv)
    from benchmarks.common import record_header, write_record

    log = lambda *x: print(*x, flush=True)  # noqa: E731
    shapes = tuple(tuple(int(v) for v in s.split("x")) for s in a.matmul_shapes.split(",") if s)
    rec = dict(benchmark="quant_error", **record_header("quant_error.py", argv), gpu_7b_reference=GPU_7B,
               matmul=[], e2e=[])
    if os.path.isfile(a.out):  # keep the other part of an earlier run (a run writes only its own part)
        import json

        old = json.load(open(a.out))
        rec["matmul"], rec["e2e"] = old.get("matmul", []), old.get("e2e", [])
        rec["commands"] = old.get("commands", [old.get("command")]) + [rec["command"]]
    if a.matmul:
        rec["matmul"] = matmul_rows(shapes=shapes, m=a.matmul_m, seed=a.seed, log=log)
        write_record(a.out, rec)
    if a.size:
        rows = e2e_rows(a.size, a.layouts.split(","), a.seed, a.batch, log=log)
        rec["e2e"] = [r for r in rec["e2e"] if r.get("size") != a.size] + rows
        write_record(a.out, rec)
    print_tables(rec["matmul"] if a.matmul else [], [r for r in rec["e2e"] if r["size"] == a.size])
    return rec


if __name__ == "__main__":
    main()
