"""Serving questions (a) int8 / int4 and (b) fp8 on the 7B: each layout's speed AND its parity
against PyTorch bf16 on the same weights, in one JAX process, without PyTorch in it.

  # after the reference stage of benchmarks/gpu_call_serving.sh wrote $OUT/torch_ref.npz:
  python benchmarks/quant_gpu_layouts.py --size=7b --variants=int8g,int8,int4 --ref=$OUT/torch_ref.npz \
      --profile=$OUT --profile-variants=int8g,int4 --out=$OUT/a_layouts.json
  python benchmarks/quant_gpu_layouts.py --size=7b --variants=fp8 --gemm --ref=$OUT/torch_ref.npz \
      --out=$OUT/b_fp8.json
  python benchmarks/quant_gpu_layouts.py --size=debug --variants=int8g,int4,fp8 --gemm   # CPU rehearsal

The weights are drawn as policy_latency.py draws them (benchmarks/common.random_state, same seed:
the same values on the same card and JAX), checked against the reference's fingerprint; each
layout is converted from them (models/inference.py), compiled once, timed (median / p90 /
dispatch over --iters calls, 3 observations rotated), run on the parity observation and compared
with every reference in --ref (torch_bf16, torch_fp32): KL over the 256 bins, cont rel, ids equal.
Each row carries `parity` {reference: metrics} and `meets_bar` (evla_jax/serving.py ACCURACY_BAR vs
torch_bf16); benchmarks/serving_table.py joins the rows into the serving table.
--gemm: one decoder GEMM of each 7B shape (qkv 4096x12288, gate|up 4096x22016, down 11008x4096) at
the prompt's M rows in bf16, int8, int8g (groups of 32), int4 (128) and fp8 (QuantLinear), timed alone: whether XLA
picks the fp8 cuBLASLt GEMM (`cublaslt_fp8` count) and how each layout's GEMM compares with the
weight-read floor (weights GB / 3.35 TB/s). The record is rewritten after every row.
"""

from __future__ import annotations

import argparse
import gc
import os
import time

import numpy as np


from benchmarks import quant_gpu_common as qc  # noqa: E402

GEMM_SHAPES = {"qkv": (4096, 12288), "gate_up": (4096, 22016), "down": (11008, 4096)}
GEMM_MODES = ("bf16", "int8", "int8g", "int4", "fp8")
HBM_TBPS = 3.35  # H100 SXM datasheet; the floor column is a lead, not a measurement


def gemm_rows(rec, cfg, m: int, iters: int, scale: int = 1):
    """One decoder GEMM per shape and mode, alone (x "m in" bf16 -> "m out")."""
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from benchmarks import policy_latency as pl
    from evla_jax.models import quant

    for name, (n_in, n_out) in GEMM_SHAPES.items():
        n_in, n_out = n_in // scale, n_out // scale
        k = jax.random.split(jax.random.key(0), 4)
        kernel = jax.random.normal(k[0], (n_in, n_out), jnp.float32) / np.sqrt(n_in)
        xs = [jax.random.normal(k[1 + i], (m, n_in), jnp.bfloat16) for i in range(3)]
        ref = None
        for mode in GEMM_MODES:
            try:
                if mode == "bf16":
                    w = kernel.astype(jnp.bfloat16)
                    fn = jax.jit(lambda x, w: jax.lax.dot(x, w, preferred_element_type=jnp.float32).astype(jnp.bfloat16))
                    params = (w,)
                    wbytes = w.size * 2
                else:
                    g = quant.INT8_GROUP if mode == "int8g" else quant.INT4_GROUP  # the serving layouts' groups
                    gd, ast = nnx.split(nnx.eval_shape(lambda: quant.QuantLinear(n_in, n_out, mode=mode, group_size=g)))
                    flat = list(nnx.to_flat_state(ast))
                    q, s = quant.quantize_kernel(kernel, mode, g)
                    params = (q, s)
                    wbytes = q.size * (0.5 if mode == "int4" else 1) + s.size * 4

                    def fn_(x, q, s, gd=gd, flat=flat):  # the real layer, its arrays as arguments
                        st = nnx.from_flat_state({p: v.replace(q if p[-1] == "qweight" else s) for p, v in flat})
                        return nnx.merge(gd, st)(x)

                    fn = jax.jit(fn_)
                t = time.perf_counter()
                compiled = fn.lower(xs[0], *params).compile()
                compile_s = time.perf_counter() - t
                text = compiled.as_text() or ""
                med, p90, _, n = pl.time_calls(compiled, [(x,) + params for x in xs], iters, 5)
                y = np.asarray(compiled(xs[0], *params), np.float32)
                if ref is None:
                    ref = y
                rel = float(np.linalg.norm(y - ref) / max(np.linalg.norm(ref), 1e-30))
                rec.add(dict(kind="gemm", shape=name, m=m, n_in=n_in, n_out=n_out, mode=mode, median_us=med * 1e6,
                             p90_us=p90 * 1e6, runs=n, compile_s=compile_s, weight_mb=wbytes / 1e6,
                             floor_us=wbytes / (HBM_TBPS * 1e12) * 1e6, rel_vs_bf16=rel,
                             hlo={kk: text.count(mm) for kk, mm in pl.HLO_MARKERS.items()}), qc.log)
            except Exception as e:  # a mode this backend lacks keeps the others
                rec.add(dict(kind="gemm", shape=name, mode=mode, error=f"{type(e).__name__}: {e}"[:400]), qc.log)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", default="debug")
    p.add_argument("--variants", default="int8g,int8,int4", help="policy_latency.py variant names")
    p.add_argument("--ref", default=None, help="torch reference outputs (.npz, latency_torch.save_refs)")
    p.add_argument("--iters", type=int, default=50)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--time-budget", type=float, default=1e9, help="s; later variants are skipped after it")
    p.add_argument("--gemm", action="store_true", help="also time single decoder GEMMs per layout (first)")
    p.add_argument("--gemm-m", type=int, default=0, help="rows of the GEMMs (0: the prompt's length)")
    p.add_argument("--profile", default=None, help="folder: trace --profile-variants")
    p.add_argument("--profile-variants", default="")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    from benchmarks import policy_latency as pl

    bad = [v for v in a.variants.split(",") if v and v not in pl.VARIANTS]
    if bad:
        p.error(f"unknown variants {bad}; use {sorted(pl.VARIANTS)}")
    import jax

    from benchmarks.common import random_state
    from evla_jax import serving
    from evla_jax.models.config import get_model_config
    from evla_jax.models.inference import describe, weight_bytes

    deadline = time.perf_counter() + a.time_budget
    out = a.out or os.path.join(qc.ROOT, "benchmarks", "results", f"quant_gpu_layouts_{a.size}.json")
    refs, ref_obs, ref_fp = qc.load_refs(a.ref)
    rec = qc.Record(out, "quant_gpu_layouts", argv, size=a.size, references=sorted(refs))
    base_cfg = get_model_config(a.size, lora_rank=0, remat=False)
    obs = qc.obs_sets(base_cfg)
    if a.gemm:
        m = a.gemm_m or int(obs[0].tokens.shape[1] + base_cfg.patches_per_image)
        gemm_rows(rec, base_cfg, m, a.iters, scale=1 if a.size == "7b" else 32)
    t = time.perf_counter()
    _, base_state = random_state(base_cfg, a.seed)
    jax.block_until_ready(jax.tree_util.tree_leaves(base_state))
    fp = pl.fingerprint(base_state)
    same_w = None if ref_fp is None else bool(ref_fp.shape == fp.shape and np.array_equal(ref_fp, fp))
    same_o = qc.same_obs(obs[0], ref_obs) if refs else None
    rec.set(draw_s=time.perf_counter() - t, same_weights_as_ref=same_w, same_obs_as_ref=same_o)
    qc.log(f"random {a.size} weights in {time.perf_counter() - t:.1f} s; same as the reference's: {same_w}, "
           f"same observation: {same_o}")
    if refs and not (same_w and same_o):
        qc.log("WARNING: the references were computed on other weights or inputs: parity is not comparable")
        refs = {}
    profile_set = set(filter(None, a.profile_variants.split(",")))
    for name in filter(None, a.variants.split(",")):
        if time.perf_counter() > deadline:
            rec.add(dict(impl=f"jax:{name}", variant=name, error="skipped: --time-budget spent"), qc.log)
            continue
        spec = pl.VARIANTS[name]
        try:
            t = time.perf_counter()
            cfg, graphdef, state = pl.make_variant(name, base_cfg, base_state, a.seed)
            leaves, treedef = jax.tree_util.tree_flatten(state)
            jax.block_until_ready(leaves)
            del state
            prep_s = time.perf_counter() - t
            compiled, row, args, _ = qc.compile_and_time(graphdef, cfg, leaves, treedef, obs, iters=a.iters,
                                                         warmup=a.warmup, options=spec.get("options"),
                                                         base_cfg=base_cfg)
            mine = qc.outputs(compiled, args[0])
            par = qc.parity(mine, refs)
            row = dict(impl=f"jax:{name}", variant=name, layout=spec["layout"], command_buffers="options" not in spec,
                       direct=False, describe=describe(cfg), batch=1, **row, prepare_s=prep_s,
                       weights_gib=weight_bytes(leaves) / 2**30, parity=par,
                       meets_bar=serving.meets_bar(par["torch_bf16"]) if "torch_bf16" in par else None)
            if a.profile and name in profile_set:
                from benchmarks import profile_summary

                try:
                    s = profile_summary.profile(compiled, args[0], iterations=5,
                                                out_dir=os.path.join(a.profile, f"profile_{name}"))
                    qc.log("\n" + profile_summary.format_summary(s))
                    row["profile"] = dict(busy_ms=s["busy_us"] / 1e3, idle_ms=s["idle_us"] / 1e3,
                                          kernels=s["kernels_per_iter"],
                                          categories_ms={c: v["us"] / 1e3 for c, v in s["categories"].items()})
                except Exception as e:  # e.g. no device kernels in a CPU trace
                    qc.log(f"profile failed: {type(e).__name__}: {e}"[:300])
            rec.add(row, qc.log)
            del compiled, args
        except Exception as e:  # one failing layout keeps the rest
            rec.add(dict(impl=f"jax:{name}", variant=name, error=f"{type(e).__name__}: {e}"[:600]), qc.log)
        finally:
            leaves = None
            gc.collect()
    print_table(rec.rec["rows"])
    return rec.rec


def print_table(rows):
    print(f"\n{'impl':18s} {'median ms':>9s} {'p90':>7s} {'disp':>6s} {'compile s':>9s} {'GiB':>6s} "
          f"{'KL max':>8s} {'cont rel':>9s} {'ids':>5s} bar")
    for r in rows:
        if r.get("kind") == "gemm":
            if "error" in r:
                print(f"gemm {r['shape']:8s} {r['mode']:6s} ERROR {r['error'][:80]}")
            else:
                print(f"gemm {r['shape']:8s} {r['mode']:6s} M={r['m']} {r['median_us']:8.1f} us (floor "
                      f"{r['floor_us']:.1f}) rel vs bf16 {r['rel_vs_bf16']:.1e} fp8 GEMMs {r['hlo'].get('cublaslt_fp8')}")
        elif "error" in r:
            print(f"{r['impl']:18s} ERROR {r['error'][:90]}")
        else:
            pb = r["parity"].get("torch_bf16") or next(iter(r["parity"].values()), {})
            f = lambda k, spec: format(pb[k], spec) if k in pb else "-"  # noqa: E731
            print(f"{r['impl']:18s} {r['median_ms']:9.2f} {r['p90_ms']:7.2f} {r['dispatch_ms']:6.2f} "
                  f"{r['compile_s']:9.1f} {r['weights_gib']:6.2f} {f('kl_bins_max', '8.1e')} "
                  f"{f('cont_rel', '9.2e')} {f('ids_equal', '5.3f')} {r['meets_bar']}")


if __name__ == "__main__":
    main()
