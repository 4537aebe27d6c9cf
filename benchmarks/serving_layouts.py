"""Serving layouts on the CPU: the exact weight bytes of every layout (any size, from abstract shapes:
a 7B model is never allocated) and each layout's accuracy against the float32 model on random
weights of sane scale (debug / small), with the metrics of the GPU parity: KL over the 256 action
bins (max over the K*D slots, nats), discrete id agreement, continuous relative error.

  python benchmarks/serving_layouts.py --bytes-sizes=7b,small --size=small --layouts=fused,int8,int4,fp8

The layouts run the 7B's numerics (bf16 compute, bf16 weights; the quantized ones quantized from
the float32 weights, as prepare_inference does from a checkpoint); the reference is the trained
layout in float32. The bar the export rule uses (evla_jax/serving.py) is checked against PyTorch
bf16 on the GPU, not here: these CPU figures say how the layouts rank, on a smaller model.
Results: a table, and JSON with host, command and date (benchmarks/results/serving_layouts_cpu.json).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

GIB = 2**30


def bytes_rows(size: str, layouts=("as_trained", "fused", "int8", "int4", "fp8")) -> list[dict]:
    """Exact weight bytes per layout and part, from abstract shapes (models/inference.py)."""
    from evla_jax.models.config import get_model_config
    from evla_jax.models.inference import layout_weight_bytes

    cfg = get_model_config(size)
    rows = []
    for L in layouts:
        parts = layout_weight_bytes(cfg, L)
        rows.append(dict(size=size, layout=L, **parts, total_gib=parts["total"] / GIB))
    return rows


def metrics(ref, out) -> dict:
    """The parity metrics of one layout's PolicyOutput against the reference's (NumPy, float64)."""
    from benchmarks.common import kl, rel

    k = kl(np.asarray(ref.disc_logits, np.float32), np.asarray(out.disc_logits, np.float32))
    return dict(kl_bins_mean=k[0], kl_bins_max=k[1],
                ids_equal=float((np.asarray(out.disc_ids) == np.asarray(ref.disc_ids)).mean()),
                cont_rel=rel(np.asarray(out.cont_actions, np.float32), np.asarray(ref.cont_actions, np.float32)))


def reference(size: str, seed: int = 0, batch: int = 2):
    """(base cfg float32, state, obs, reference PolicyOutput) on random weights of sane scale."""
    import jax

    from benchmarks.common import random_state
    from evla_jax.models import vla
    from evla_jax.models.config import get_model_config

    base = get_model_config(size, lora_rank=0, remat=False, dtype="float32", param_dtype="float32")
    graphdef, state = random_state(base, seed)
    obs = base.fake_obs(batch, rng=seed + 1)
    return base, state, obs, jax.jit(vla.predict, static_argnums=0)(graphdef, state, obs)


def accuracy_rows(size: str, layouts, seed: int = 0, batch: int = 2, dtype: str = "bfloat16", ref=None,
                  log=lambda *x: None) -> list[dict]:
    import jax

    from evla_jax.models import vla
    from evla_jax.models.inference import to_serving_layout, weight_bytes

    base, state, obs, ref_out = ref or reference(size, seed, batch)
    rows = []
    for L in layouts:
        if L == "as_trained":
            raise ValueError("as_trained runs the reference's own float32 layout: compare fused, int8, int4, fp8")
        t = time.perf_counter()
        cfg_i, g_i, st_i = to_serving_layout(base.replace(dtype=dtype, param_dtype=dtype), state, L)
        out = jax.jit(vla.predict, static_argnums=0)(g_i, st_i, obs)
        rows.append(dict(size=size, layout=L, dtype=dtype, batch=batch, seed=seed, weight_bytes=weight_bytes(st_i),
                         seconds=time.perf_counter() - t, **metrics(ref_out, out)))
        log(rows[-1])
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bytes-sizes", default="7b", help="sizes whose weight bytes are tabled (abstract)")
    p.add_argument("--size", default="debug", help="the model whose accuracy is measured ('' for none)")
    p.add_argument("--layouts", default="fused,int8,int4,fp8")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "serving_layouts_cpu.json"))
    a = p.parse_args(argv)
    import jax

    log = lambda *x: print(*x, flush=True)  # noqa: E731
    b_rows = [r for s in a.bytes_sizes.split(",") if s for r in bytes_rows(s)]
    print(f"\n{'size':6s} {'layout':10s} {'total GB':>9s} {'GiB':>7s} {'llm layers GB':>13s} {'vision GB':>9s} "
          f"{'embed+head GB':>13s} {'action head GB':>14s}")
    for r in b_rows:
        print(f"{r['size']:6s} {r['layout']:10s} {r['total'] / 1e9:9.3f} {r['total_gib']:7.2f} {r['llm_layers'] / 1e9:13.3f} "
              f"{r['vision'] / 1e9:9.3f} {r['llm_embed_head'] / 1e9:13.3f} {r['action_head'] / 1e9:14.3f}")
    acc = accuracy_rows(a.size, a.layouts.split(","), a.seed, a.batch, log=log) if a.size else []
    if acc:
        print(f"\n{a.size}: each layout (bf16) against the float32 model, batch {a.batch}, random weights")
        print(f"{'layout':8s} {'KL bins mean':>12s} {'KL bins max':>11s} {'ids equal':>9s} {'cont rel':>9s} {'weight bytes':>12s}")
        for r in acc:
            print(f"{r['layout']:8s} {r['kl_bins_mean']:12.2e} {r['kl_bins_max']:11.2e} {r['ids_equal']:9.3f} "
                  f"{r['cont_rel']:9.2e} {r['weight_bytes']:12d}")
    rec = dict(benchmark="serving_layouts", host=platform.node(), device=jax.devices()[0].platform, jax=jax.__version__,
               date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
               command="python benchmarks/serving_layouts.py " + " ".join(sys.argv[1:] if argv is None else argv),
               bytes=b_rows, accuracy=acc)
    os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
    with open(a.out + ".tmp", "w") as f:
        json.dump(rec, f, indent=1)
    os.replace(a.out + ".tmp", a.out)
    return rec


if __name__ == "__main__":
    main()
