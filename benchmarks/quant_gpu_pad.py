"""Serving question (d): the `loop_pad_fusion` kernels (2 x 26 calls per 7B chunk) removed by
padding the vision MLP once at load (evla_jax/models/serving_pad.py).

  python benchmarks/quant_gpu_pad.py --size=7b --out=$OUT/d_pad.json
  python benchmarks/quant_gpu_pad.py --size=debug --multiple=64     # CPU rehearsal (no pads there)

1. the fused layout compiled; every `pad` instruction of its optimized HLO listed (operand and
   result shapes, count), which tests the hypothesis that the pads are SigLIP's fc1 / fc2 weights
   (1152 x 4304 -> 4304 padded to an aligned width);
2. --multiple (default: the padded width the HLO shows for 4304, else 128): the towers' MLP padded
   once (serving_pad.pad_vit_mlp), compiled; its pads listed again;
3. both timed in this process (median / p90 / dispatch, rotated observations), and the padded
   layout's outputs compared with the unpadded (the same function: KL, cont rel, ids).
The record is rewritten after every row.
"""

from __future__ import annotations

import argparse
import gc
import os
import re
import time


from benchmarks import quant_gpu_common as qc  # noqa: E402

_PAD = re.compile(r"=\s*(\w+)\[([\d,]*)\]\S*\s+pad\([^)]*\),\s*padding=([\d_x-]+)")


def hlo_pads(text: str) -> list[dict]:
    """[{dtype, operand, result, count}] of the pad instructions in an HLO text (the operand shape
    from the result and `padding=lo_hi[_interior]x...`, as HLO text need not print operand shapes)."""
    seen: dict = {}
    for m in _PAD.finditer(text):
        result = [int(v) for v in m.group(2).split(",") if v]
        cfgs = [[int(v) for v in d.split("_")] for d in m.group(3).split("x")]
        if len(cfgs) != len(result):
            continue
        operand = []
        for r, c in zip(result, cfgs):
            lo, hi, interior = (c + [0, 0, 0])[:3]
            n = r - lo - hi
            operand.append((n + interior) // (interior + 1))
        key = (m.group(1), ",".join(map(str, operand)), m.group(2))
        seen[key] = seen.get(key, 0) + 1
    return [dict(dtype=k[0], operand=[int(v) for v in k[1].split(",") if v],
                 result=[int(v) for v in k[2].split(",") if v], count=n) for k, n in sorted(seen.items())]


def suggested_multiple(pads, mlp_dims) -> int | None:
    """The smallest multiple that covers every pad of an MLP width (e.g. 4304 -> 4352: 128)."""
    for pd in pads:
        for i, (o, r) in enumerate(zip(pd["operand"], pd["result"])):
            if o in mlp_dims and r > o:
                for mult in (8, 16, 32, 64, 128, 256):
                    if -(-o // mult) * mult == r:
                        return mult
    return None


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", default="debug")
    p.add_argument("--variant", default="fused")
    p.add_argument("--multiple", type=int, default=0, help="0: from the HLO's pads, else 128")
    p.add_argument("--iters", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    import jax

    from benchmarks import policy_latency as pl
    from benchmarks.common import random_state
    from benchmarks.quant_gpu_common import outputs, parity
    from evla_jax.models import serving_pad
    from evla_jax.models.config import get_model_config

    out = a.out or os.path.join(qc.ROOT, "benchmarks", "results", f"quant_gpu_pad_{a.size}.json")
    rec = qc.Record(out, "quant_gpu_pad", argv, size=a.size, variant=a.variant)
    base_cfg = get_model_config(a.size, lora_rank=0, remat=False)
    obs = qc.obs_sets(base_cfg)
    _, base_state = random_state(base_cfg, a.seed)
    cfg, graphdef, state = pl.make_variant(a.variant, base_cfg, base_state, a.seed)
    del base_state
    gc.collect()
    mlp_dims = {cfg.dino.mlp_dim, cfg.siglip.mlp_dim}
    results = {}
    for name in ("unpadded", "padded"):
        try:
            if name == "padded":
                mult = a.multiple or suggested_multiple(rec.rec["rows"][0]["hlo_pads"], mlp_dims) or 128
                t = time.perf_counter()
                cfg, graphdef, state = serving_pad.pad_vit_mlp(cfg, state, mult)
                jax.block_until_ready(jax.tree_util.tree_leaves(state))
                pad_s = time.perf_counter() - t
            leaves, treedef = jax.tree_util.tree_flatten(state)
            compiled, row, args, text = qc.compile_and_time(graphdef, cfg, leaves, treedef, obs, iters=a.iters,
                                                            base_cfg=base_cfg)
            results[name] = outputs(compiled, args[0])
            pads = hlo_pads(text)
            row = dict(layout=name, **row, mlp_dims=[cfg.dino.mlp_dim, cfg.siglip.mlp_dim], hlo_pads=pads,
                       n_pad_instructions=sum(x["count"] for x in pads),
                       loop_pad_fusions=text.count("loop_pad_fusion"))
            if name == "padded":
                row.update(multiple=mult, pad_s=pad_s, parity_vs_unpadded=parity(results[name], {"unpadded": results["unpadded"]})["unpadded"])
            rec.add(row, qc.log)
            qc.log(f"{name}: pads {pads}")
            del compiled, args
            gc.collect()
        except Exception as e:  # keep the unpadded row if padding fails
            rec.add(dict(layout=name, error=f"{type(e).__name__}: {e}"[:600]), qc.log)
    print(f"\n{'layout':9s} {'mlp dims':>12s} {'median ms':>9s} {'p90':>7s} {'disp':>6s} {'pads':>5s} {'loop_pad':>8s}")
    for r in rec.rec["rows"]:
        if "error" in r:
            print(f"{r['layout']:9s} ERROR {r['error'][:90]}")
        else:
            print(f"{r['layout']:9s} {str(r['mlp_dims']):>12s} {r['median_ms']:9.2f} {r['p90_ms']:7.2f} "
                  f"{r['dispatch_ms']:6.2f} {r['n_pad_instructions']:5d} {r['loop_pad_fusions']:8d}"
                  + (f"  vs unpadded: cont rel {r['parity_vs_unpadded']['cont_rel']:.1e}" if "parity_vs_unpadded" in r else ""))
    return rec.rec


if __name__ == "__main__":
    main()
