"""Serving question (c): why the same layout drawn directly under a 20 GiB cap ran 47% slower
(23.88 ms) than converted in a process with room (16.29 ms) on 2026-12-25.

  # one process per cell (XLA's memory fraction is per process); gpu_call_serving.sh c runs three:
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.2511 python benchmarks/quant_gpu_direct.py --build=direct --out=$OUT/c_direct_cap.json
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.9    python benchmarks/quant_gpu_direct.py --build=direct --out=$OUT/c_direct_room.json
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.9    python benchmarks/quant_gpu_direct.py --build=converted --out=$OUT/c_conv_room.json
  python benchmarks/quant_gpu_direct.py --size=debug --build=direct      # CPU rehearsal

What the records already say: median - dispatch is 12.58 ms converted and 12.81 ms direct, so the
device work is about the same and the gap (7.4 ms) is HOST time before the call returns (dispatch
3.71 -> 11.07 ms, with command buffers; without them the host needs 13.4 ms to launch ~1,200
kernels). Hypotheses, each tested by one row of this script or by comparing the three cells:
  H1 the cap: near the pool's limit, the allocator places the per-call temp / output buffers at
     other addresses on each call, so XLA must update every command of its CUDA graphs (as costly
     as launching them) instead of the few whose arguments moved. Test: cap vs room with the same
     draw (cells 1, 2); `fixed` (the same arguments every call) vs `rotated`; the output buffer
     addresses over 8 calls (`out_addresses`); `nocb` (no command buffers): if the gap is graph
     updates, direct nocb ~ converted nocb.
  H2 the arrays: drawn arrays reach the call in a form that misses the C++ fast path (e.g. a
     sharding, commitment or weak type that differs from what the executable expects), so every
     call runs Python argument handling for ~1,000 leaves. Test: `leaf_facts` (types, committed,
     weak types, shardings); the Python calls per dispatch under cProfile (`cprofile`); the same
     timing after copying every leaf into a fresh device buffer one at a time (`recopied`).
  H3 autotuning / workspace: under the cap XLA's GEMM autotuner or cuBLAS gets less scratch memory
     and picks other kernels or padding. Test: the sha256 of the optimized HLO (which holds each
     GEMM's chosen backend config) in every cell, and the HLO counts; if the HLO is identical and
     median - dispatch is equal, the kernels are not the cause.
Each row is written as it is measured (--out); the HLO text goes to --hlo-out (gzip).
"""

from __future__ import annotations

import argparse
import cProfile
import gc
import gzip
import hashlib
import os
import pstats
import time


from benchmarks import quant_gpu_common as qc  # noqa: E402


def leaf_facts(leaves) -> dict:
    import jax

    types, shardings, committed, weak, ptr_mod = {}, set(), 0, 0, {}
    for x in leaves:
        types[type(x).__name__] = types.get(type(x).__name__, 0) + 1
        if isinstance(x, jax.Array):
            shardings.add(str(x.sharding))
            committed += bool(getattr(x, "_committed", False))
            weak += bool(getattr(x, "weak_type", False))
            try:
                m = x.unsafe_buffer_pointer() % 4096
                ptr_mod["4k_aligned" if m == 0 else "256_aligned" if m % 256 == 0 else "other"] = \
                    ptr_mod.get("4k_aligned" if m == 0 else "256_aligned" if m % 256 == 0 else "other", 0) + 1
            except Exception:  # not every backend exposes buffer pointers
                pass
    return dict(n=len(leaves), types=types, shardings=sorted(shardings)[:4], n_shardings=len(shardings),
                committed=committed, weak_type=weak, alignment=ptr_mod)


def mem_stats() -> dict:
    import jax

    try:
        s = jax.devices()[0].memory_stats() or {}
    except Exception:
        s = {}
    keys = ("bytes_in_use", "peak_bytes_in_use", "bytes_limit", "largest_free_block_bytes", "num_allocs",
            "bytes_reserved", "largest_alloc_size")
    return {k: s[k] for k in keys if k in s}


def out_addresses(compiled, args, n=8) -> list:
    """The first output's buffer address on n successive calls (rotated inputs)."""
    import jax

    addrs, keep = [], []
    for i in range(n):
        out = compiled(*args[i % len(args)])
        jax.block_until_ready(out)
        try:
            addrs.append(hex(out[3].unsafe_buffer_pointer()))
        except Exception:
            addrs.append(None)
        keep = [out]  # as time_calls does: the previous outputs die when the next call returns
    del keep
    return addrs


def python_calls_per_dispatch(compiled, args, n=5) -> dict:
    import jax

    jax.block_until_ready(compiled(*args[0]))
    prof = cProfile.Profile()
    prof.enable()
    for i in range(n):
        jax.block_until_ready(compiled(*args[i % len(args)]))
    prof.disable()
    st = pstats.Stats(prof)
    top = sorted(st.stats.items(), key=lambda kv: -kv[1][3])[:8]
    return dict(calls_per_dispatch=st.total_calls / n,
                top=[dict(fn=f"{k[0].split('/')[-1]}:{k[1]}:{k[2]}", ncalls=v[1], cum_ms=v[3] * 1e3 / n) for k, v in top])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", default="debug")
    p.add_argument("--variant", default="fused", help="a policy_latency.py variant without -nocb")
    p.add_argument("--build", choices=("direct", "converted"), default="direct")
    p.add_argument("--iters", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", default="rotated,fixed,cprofile,addresses,recopied,nocb",
                   help="which measurements, in order (rotated always runs first)")
    p.add_argument("--out", default=None)
    p.add_argument("--hlo-out", default=None, help="gzip of the optimized HLO text")
    a = p.parse_args(argv)
    import jax
    import jax.numpy as jnp

    from benchmarks import policy_latency as pl
    from benchmarks.common import random_state
    from evla_jax.models.config import get_model_config

    out = a.out or os.path.join(qc.ROOT, "benchmarks", "results", f"quant_gpu_direct_{a.size}_{a.build}.json")
    rec = qc.Record(out, "quant_gpu_direct", argv, size=a.size, build=a.build, variant=a.variant)
    base_cfg = get_model_config(a.size, lora_rank=0, remat=False)
    obs = qc.obs_sets(base_cfg)
    t = time.perf_counter()
    if a.build == "direct":
        cfg, graphdef, state = pl.make_variant(a.variant, base_cfg, None, a.seed)
    else:
        _, base_state = random_state(base_cfg, a.seed)
        cfg, graphdef, state = pl.make_variant(a.variant, base_cfg, base_state, a.seed)
        del base_state
    leaves, treedef = jax.tree_util.tree_flatten(state)
    jax.block_until_ready(leaves)
    del state
    gc.collect()
    rec.set(build_s=time.perf_counter() - t, leaf_facts=leaf_facts(leaves), mem_after_build=mem_stats())
    qc.log(f"built ({a.build}) in {rec.rec['build_s']:.1f} s: {rec.rec['leaf_facts']}")

    compiled, row, args, text = qc.compile_and_time(graphdef, cfg, leaves, treedef, obs, iters=a.iters,
                                                    base_cfg=base_cfg)
    rec.set(hlo_sha256=hashlib.sha256(text.encode()).hexdigest(), hlo_chars=len(text), mem_after_compile=mem_stats())
    if a.hlo_out:
        with gzip.open(a.hlo_out, "wt") as f:
            f.write(text)
    rec.add(dict(step="rotated", **row, device_ms=row["median_ms"] - row["dispatch_ms"]), qc.log)
    for step in [s for s in a.steps.split(",") if s and s != "rotated"]:
        try:
            if step == "fixed":
                med, p90, disp, n = pl.time_calls(compiled, [args[0]], a.iters, 5)
                rec.add(dict(step=step, median_ms=med * 1e3, p90_ms=p90 * 1e3, dispatch_ms=disp * 1e3, runs=n,
                             device_ms=(med - disp) * 1e3), qc.log)
            elif step == "cprofile":
                rec.add(dict(step=step, **python_calls_per_dispatch(compiled, args)), qc.log)
            elif step == "addresses":
                rec.add(dict(step=step, out_addresses=out_addresses(compiled, args), mem=mem_stats()), qc.log)
            elif step == "recopied":
                for i in range(len(leaves)):  # one at a time: fits under the cap
                    x = leaves[i]
                    leaves[i] = jnp.array(x, copy=True)
                    x.delete()
                    del x
                jax.block_until_ready(leaves)
                args = [(leaves, o, aa) for (_, o, aa) in args]
                med, p90, disp, n = pl.time_calls(compiled, args, a.iters, 5)
                rec.add(dict(step=step, median_ms=med * 1e3, p90_ms=p90 * 1e3, dispatch_ms=disp * 1e3, runs=n,
                             device_ms=(med - disp) * 1e3, leaf_facts=leaf_facts(leaves), mem=mem_stats()), qc.log)
            elif step == "nocb":
                del compiled
                gc.collect()
                compiled, r2, args, _ = qc.compile_and_time(graphdef, cfg, leaves, treedef, obs, iters=a.iters,
                                                            options=pl.NO_COMMAND_BUFFERS, base_cfg=base_cfg)
                rec.add(dict(step=step, **r2, device_ms=r2["median_ms"] - r2["dispatch_ms"]), qc.log)
            else:
                rec.add(dict(step=step, error="unknown step"), qc.log)
        except Exception as e:  # one failing diagnostic keeps the others
            rec.add(dict(step=step, error=f"{type(e).__name__}: {e}"[:500]), qc.log)
    print(f"\n{a.build} (fraction {os.environ.get('XLA_PYTHON_CLIENT_MEM_FRACTION')}) hlo {rec.rec['hlo_sha256'][:12]}")
    for r in rec.rec["rows"]:
        if "median_ms" in r:
            print(f"  {r['step']:9s} median {r['median_ms']:7.2f} ms  dispatch {r['dispatch_ms']:6.2f}  "
                  f"device {r['device_ms']:6.2f}")
        elif r["step"] == "cprofile":
            print(f"  cprofile  {r['calls_per_dispatch']:.0f} Python calls per dispatch")
        elif r["step"] == "addresses":
            print(f"  addresses {len(set(r['out_addresses']))} distinct of {len(r['out_addresses'])}")
        else:
            print(f"  {r['step']:9s} {r.get('error', '')[:100]}")
    return rec.rec


if __name__ == "__main__":
    main()
