"""Latency of ONE policy call (both heads, a chunk of K=8 x D=7) per model size.

    python benchmarks/policy_forward.py                      # debug, small (CPU is fine)
    python benchmarks/policy_forward.py --sizes=7b --attention=cudnn   # GPU only
    python benchmarks/policy_forward.py --sizes=7b --max-tokens=77     # 333-token sequence (SPEC 8)

Times the jitted `models.vla.predict` (vision towers, projector, Llama over the whole OFT sequence,
LM head on the K*D+1 rows, L1 head, bin decoding) on device-resident inputs, random weights
(the debug/small sizes are built on the host, 7b is initialised on the device under jit), with
LoRA merged into the kernels as deployed (--lora keeps the adapters).
Prints a table and appends one record per size (card, command, date, versions) to
benchmarks/results/policy_forward_<platform>.json, written atomically.
Must not be imported by the package; it measures, it does not assert.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import tempfile
import time

import jax
import numpy as np
from flax import nnx


from evla_jax.models import vla
from evla_jax.models.config import get_model_config

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def build(cfg, seed: int):
    """(graphdef, state) on the default device; 7B-sized models are never built on the host."""
    key = jax.random.key(seed)
    abstract = nnx.eval_shape(lambda: cfg.create(key))
    graphdef = nnx.graphdef(abstract)
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(nnx.state(abstract, nnx.Param)))
    if n_params < 200e6:
        state = nnx.state(cfg.create(key))
    else:
        state = jax.jit(lambda k: nnx.state(cfg.create(k)))(key)
    return graphdef, state, n_params


def time_size(size: str, args) -> dict:
    # Deployment runs merged weights (lora.merge_lora): no adapter matmuls unless --lora.
    overrides = dict(attention_impl=args.attention, scan_layers=not args.unroll)
    if not args.lora:
        overrides["lora_rank"] = 0
    if args.max_tokens:
        overrides["max_tokens"] = args.max_tokens
    if args.dtype:
        overrides.update(dtype=args.dtype, param_dtype=args.dtype)
    cfg = get_model_config(size, **overrides)
    graphdef, state, n_params = build(cfg, args.seed)
    obs = jax.device_put(cfg.fake_obs(args.batch, rng=args.seed, prompt_len=args.prompt_len))
    fn = jax.jit(vla.predict, static_argnums=0)

    t0 = time.perf_counter()
    compiled = fn.lower(graphdef, state, obs).compile()
    compile_s = time.perf_counter() - t0
    for _ in range(args.warmup):
        jax.block_until_ready(compiled(state, obs))
    times = []
    for _ in range(args.iters):
        t = time.perf_counter()
        jax.block_until_ready(compiled(state, obs))
        times.append(time.perf_counter() - t)
    ms = np.asarray(times) * 1e3
    dev = jax.devices()[0]
    return dict(
        size=size, batch=args.batch, params=n_params, seq_len=cfg.seq_len(), prompt_len=args.prompt_len,
        dtype=cfg.dtype, param_dtype=cfg.param_dtype, attention_impl=cfg.attention_impl, lora_rank=cfg.lora_rank,
        scan_layers=cfg.scan_layers, compile_s=round(compile_s, 2), iters=args.iters,
        median_ms=round(float(np.median(ms)), 3), p10_ms=round(float(np.percentile(ms, 10)), 3),
        p90_ms=round(float(np.percentile(ms, 90)), 3), mean_ms=round(float(ms.mean()), 3),
        hz=round(1e3 / float(np.median(ms)), 2), platform=dev.platform, device=dev.device_kind,
    )


def append_results(records: list, platform_name: str) -> str:
    os.makedirs(RESULTS, exist_ok=True)
    path = os.path.join(RESULTS, f"policy_forward_{platform_name}.json")
    old = []
    if os.path.exists(path):
        with open(path) as f:
            old = json.load(f)
    fd, tmp = tempfile.mkstemp(dir=RESULTS, prefix=".policy_forward_", suffix=".json")
    with os.fdopen(fd, "w") as f:
        json.dump(old + records, f, indent=1)
        f.write("\n")
    os.replace(tmp, path)
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="debug,small", help="comma list of debug, small, 7b")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--prompt-len", type=int, default=20, help="prompt tokens after BOS (OpenVLA: ~20)")
    p.add_argument("--max-tokens", type=int, default=0, help="token length L (0: the config's)")
    p.add_argument("--attention", default=None, choices=[None, "xla", "cudnn"])
    p.add_argument("--dtype", default=None, choices=[None, "float32", "bfloat16"])
    p.add_argument("--unroll", action="store_true", help="scan_layers=False (layers unrolled)")
    p.add_argument("--lora", action="store_true", help="keep the config's LoRA adapters (default: merged)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-save", action="store_true")
    args = p.parse_args(argv)
    sizes = [s for s in args.sizes.split(",") if s]
    if "7b" in sizes and jax.default_backend() == "cpu":
        p.error("--sizes=7b needs an accelerator (it is ~7.7B parameters); run it on the GPU machine")

    stamp = dict(date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                 command=" ".join([os.path.basename(sys.argv[0])] + (argv if argv is not None else sys.argv[1:])),
                 host=platform.node(), jax=jax.__version__, flax=__import__("flax").__version__)
    records = []
    print(f"{'size':>6} {'batch':>5} {'params':>12} {'seq':>5} {'compile s':>9} {'median ms':>10} "
          f"{'p10':>8} {'p90':>8} {'Hz':>8}  device")
    for size in sizes:
        r = dict(stamp, **time_size(size, args))
        records.append(r)
        print(f"{r['size']:>6} {r['batch']:>5} {r['params']:>12,} {r['seq_len']:>5} {r['compile_s']:>9.1f} "
              f"{r['median_ms']:>10.2f} {r['p10_ms']:>8.2f} {r['p90_ms']:>8.2f} {r['hz']:>8.1f}  {r['device']}",
              flush=True)
    if not args.no_save:
        print("wrote", append_results(records, jax.default_backend()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
