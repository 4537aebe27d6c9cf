"""One-chunk policy latency: our jitted forward + both heads + unnormalize + AdaHorizon in several
serving layouts, against the PyTorch reference of the same architecture on the same random weights.

  # one H100, several processes in one device call (experiments/serving_layouts/gpu_call_latency2.sh):
  python benchmarks/policy_latency.py --size=7b --variants=fused,fused-nocb,int8,int8-nocb,int4 \
      --batches=1 --export-hf=/dev/shm/hf7b --parity-out=/dev/shm/p.npz --profile=$OUT
  python benchmarks/policy_latency.py --size=7b --torch-from=/dev/shm/hf7b --batches=1 \
      --parity-in=/dev/shm/p.npz
  python benchmarks/policy_latency.py --size=7b --direct --variants=int8   # under a memory cap
  python benchmarks/policy_latency.py --size=debug --variants=scan,fused,int8,int4  # CPU smoke run

Variants (models/inference.py builds each from the same trained-layout weights):
  scan            the layout we train: stacked layers under lax.scan, attention as configured
  scan-cudnn      the same with cuDNN fused attention
  unrolled-cudnn  layers unrolled (no per-layer slice of the stacked weights)
  fused[-cudnn|-xla]  unrolled + q|k|v and gate|up fused into one GEMM each (serving layout "fused")
  fp8[-cudnn]     fused + fp8 (e4m3) weights and per-token activations in every decoder GEMM
  int8[-cudnn]    fused + int8 weight-only decoder GEMMs (per-channel scales)
  int8g[-cudnn]   fused + int8 weight-only decoder GEMMs (scales per group of 32 inputs)
  int4[-cudnn]    fused + int4 weight-only decoder GEMMs (scales per group of 128 inputs)
  <any>-nocb      the same compiled without XLA's command buffers (a per-compile option; the
                  compiled HLO's `command_buffer` count in each row shows whether it took)
--no-command-buffers sets XLA_FLAGS=--xla_gpu_enable_command_buffer= for the whole process
instead (XLA flags are per process), for every variant; rows then say command_buffers=false.
--direct draws each variant's weights directly in its serving layout (benchmarks/common.py), never
building the bf16 model: the process peak is then that layout's own serving peak (run one
variant per process, e.g. under XLA_PYTHON_CLIENT_MEM_FRACTION as a 24 GB card's cap). Its
outputs come from other weights, so it saves no parity.
The jitted function takes the weights as a flat list of arrays (no pytree walk of the nnx.State per
call); it is compiled once per (variant, batch) with `.lower().compile()`, and the kernels XLA chose
are counted in its HLO. Timing: warm-up, then median / p90 over >= --iters synchronous calls
(block_until_ready), inputs rotated among 3 random observation sets; `dispatch_ms` is the time
until the call returns (host work). Memory per row: weights_gib (exact bytes of the layout's
arrays, int4 at 4 bits: inference.weight_bytes), device_delta_gib (device bytes_in_use added by
building the layout: the check that the card stores it that way), xla_temp_gib / xla_peak_gib
(the compiled program's temporaries / peak per XLA's memory analysis), peak_gib (the process peak
so far). --profile traces the --profile-variants (default: the first) at the first batch.
--parity-out saves every variant's outputs on one observation for the torch process
(latency_torch.py). Results (card, command, date) are rewritten after every row (benchmarks/results/
or --out), so a killed run keeps what it measured.
"""

from __future__ import annotations

import argparse
import datetime
import gc
import json
import os
import platform
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

_FUSED = dict(unroll=True, fuse=True)
VARIANTS = {
    "scan": dict(layout="as_trained", prepare=None, attention="keep"),
    "scan-cudnn": dict(layout="as_trained", prepare=None, attention="cudnn"),
    "unrolled-cudnn": dict(layout=None, prepare=dict(unroll=True, fuse=False), attention="cudnn"),
}
for _layout, _q in (("fused", None), ("fp8", "fp8"), ("int8", "int8"), ("int8g", "int8g"), ("int4", "int4")):
    for _attn, _suffix in (("keep", ""), ("cudnn", "-cudnn"), ("xla", "-xla")):
        if _attn == "xla" and _q:
            continue
        _prep = dict(_FUSED, quant_mode=_q) if _q else _FUSED
        if _q == "int8g":  # the serving layout's group (models/inference.py SERVING_LAYOUTS)
            _prep = dict(_prep, quant_group=32)
        VARIANTS[_layout + _suffix] = dict(layout=_layout, prepare=_prep, attention=_attn)
# "<variant>-nocb": the same compiled without XLA's command buffers (CUDA graphs). With them, each
# call re-records / updates one graph of ~1,200 kernels on the host before the GPU starts (the
# first profile showed ~3 ms of host time per call, serial with the GPU); without them the host
# launches kernels while the GPU runs the earlier ones.
NO_COMMAND_BUFFERS = {"xla_gpu_enable_command_buffer": ""}
VARIANTS.update({f"{k}-nocb": dict(v, options=NO_COMMAND_BUFFERS) for k, v in list(VARIANTS.items())})
# Custom-call targets / kernel kinds counted in each compiled program (which kernels XLA chose).
HLO_MARKERS = {"cublas_gemm": "__cublas$gemm", "cublaslt": "__cublas$lt$matmul", "cublaslt_fp8": "$lt$matmul$f8",
               "cudnn_fmha": "__cudnn$fmha", "triton_gemm": "__triton_gemm", "command_buffer": "command_buffer",
               "s4_operands": "s4["}


def fingerprint(state) -> np.ndarray:
    """Exact sample of a weight draw (16 float32 values of every 40th leaf): two processes that drew
    the same random weights give equal arrays (benchmarks/quant_gpu_layouts.py checks it)."""
    import jax
    import jax.numpy as jnp

    leaves = jax.tree_util.tree_leaves(state)
    return np.concatenate([np.asarray(jnp.ravel(x)[:16].astype(jnp.float32)) for x in leaves[::40]])


def device_name() -> str:
    import jax

    d = jax.devices()[0]
    return getattr(d, "device_kind", d.platform)


def variant_config(name, base_cfg):
    """The config of one variant (no weights)."""
    from evla_jax.models import inference

    spec = VARIANTS[name]
    if spec["prepare"] is None:
        return base_cfg if spec["attention"] == "keep" else base_cfg.replace(attention_impl=spec["attention"])
    return inference.inference_config(base_cfg, attention_impl=spec["attention"], **spec["prepare"])


def make_variant(name, base_cfg, base_state, seed=0):
    """(cfg, graphdef, state) of one serving layout, built from the trained-layout weights (or, with
    base_state None, drawn directly in that layout)."""
    import jax
    from flax import nnx

    from evla_jax.models import inference

    spec = VARIANTS[name]
    if base_state is None:
        from benchmarks.common import random_state

        cfg = variant_config(name, base_cfg)
        graphdef, state = random_state(cfg, seed)
        return cfg, graphdef, state
    if spec["prepare"] is None:
        cfg = variant_config(name, base_cfg)
        graphdef, _ = nnx.split(nnx.eval_shape(lambda: cfg.create(jax.random.key(0))))
        return cfg, graphdef, base_state
    return inference.prepare_inference(base_cfg, base_state, attention_impl=spec["attention"], **spec["prepare"])


def make_policy(graphdef, cfg, treedef, q01, q99):
    """policy(leaves, obs, ada_state) -> (actions, horizon, ada_state, bin_logits, cont, ids)."""
    import jax

    from evla_jax.actions import adahorizon as ah
    from evla_jax.actions.normalize import unnormalize
    from evla_jax.models import vla

    ada_cfg = ah.AdaHorizonConfig()

    def policy(leaves, obs, ada_state):
        state = jax.tree_util.tree_unflatten(treedef, leaves)
        out = vla.predict(graphdef, state, obs)
        cont = unnormalize(out.cont_actions, q01, q99)
        disc = unnormalize(out.disc_actions, q01, q99)
        res, ada_state = jax.vmap(lambda c, d, s: ah.adahorizon(c, d, s, ada_cfg))(cont, disc, ada_state)
        return res.actions, res.horizon, ada_state, out.disc_logits, out.cont_actions, out.disc_ids

    return jax.jit(policy)


def time_calls(fn, args_list, iters, warmup, min_s=0.0, max_s=20.0):
    """(median s, p90 s, median dispatch s, n): synchronous calls, inputs rotated."""
    import jax

    for i in range(warmup):
        jax.block_until_ready(fn(*args_list[i % len(args_list)]))
    ts, ds = [], []
    t_start = time.perf_counter()
    i = 0
    while i < iters or time.perf_counter() - t_start < min_s:
        t = time.perf_counter()
        out = fn(*args_list[i % len(args_list)])
        ds.append(time.perf_counter() - t)
        jax.block_until_ready(out)
        ts.append(time.perf_counter() - t)
        i += 1
        if time.perf_counter() - t_start > max_s and i >= 10:
            break
    return float(np.median(ts)), float(np.percentile(ts, 90)), float(np.median(ds)), len(ts)


def _mem(key="peak_bytes_in_use"):
    import jax

    try:
        return (jax.devices()[0].memory_stats() or {}).get(key, 0)
    except Exception:  # CPU devices have no memory stats
        return 0


def _xla_memory(compiled) -> dict:
    try:
        m = compiled.memory_analysis()
        return dict(xla_temp_gib=m.temp_size_in_bytes / 2**30, xla_peak_gib=m.peak_memory_in_bytes / 2**30)
    except Exception:  # best effort: not every backend reports it
        return {}


def _stats(cfg):
    g = np.random.default_rng(0)
    return (-np.abs(g.normal(size=cfg.action_dim)).astype(np.float32),
            np.abs(g.normal(size=cfg.action_dim)).astype(np.float32))


def bench_jax(a, batches, more_batches, variants, log, flush):
    import jax
    import jax.numpy as jnp

    from benchmarks.common import random_state
    from evla_jax.actions import adahorizon as ah
    from evla_jax.models.config import get_model_config
    from evla_jax.models.inference import describe, weight_bytes

    deadline = time.perf_counter() + a.time_budget
    rows, parity = [], {}
    t0 = time.perf_counter()
    base_cfg = get_model_config(a.size, lora_rank=0, remat=False)
    base_state = None
    if not a.direct:
        _, base_state = random_state(base_cfg, a.seed)
        jax.block_until_ready(jax.tree_util.tree_leaves(base_state))
        log(f"random {a.size} weights in {time.perf_counter() - t0:.1f} s")
    if a.export_hf:
        from evla_jax.weights.export_hf import export_hf

        t = time.perf_counter()
        hf_dtype = "float32" if base_cfg.param_dtype == "float32" else "bfloat16"  # the weights as they are
        export_hf(a.export_hf, base_state, base_cfg, dtype=hf_dtype, overwrite=True, log=lambda *x: None)
        log(f"exported the same weights (HF layout) to {a.export_hf} in {time.perf_counter() - t:.1f} s")
    q01, q99 = (jnp.asarray(x) for x in _stats(base_cfg))
    obs_sets = {b: [base_cfg.fake_obs(b, rng=100 * b + i) for i in range(3)] for b in sorted(set(batches + more_batches))}
    parity_obs = obs_sets[batches[0]][0]
    profile_set = set(a.profile_variants.split(",")) if a.profile_variants else {variants[0]}
    cb_env = bool(a.no_command_buffers)
    kept = {}  # the first --more-variants layouts stay on the device for the larger batches
    last = {}  # the previous variant's layout: -nocb / -cudnn twins of it reuse the same arrays

    def save_parity():
        if not a.parity_out or a.direct or not parity:
            return
        flat = {f"{v}/{k}": x for v, d in parity.items() for k, x in d.items()}
        obs = {f"obs/{k}": np.asarray(getattr(parity_obs, k)) for k in ("image", "tokens", "token_mask", "action_start")}
        tmp = a.parity_out + ".tmp.npz"
        np.savez(tmp, vocab_size=base_cfg.vocab_size, fingerprint=fingerprint(base_state), **flat, **obs)
        os.replace(tmp, a.parity_out)

    def build(name):
        spec = VARIANTS[name]
        key = (json.dumps(spec["prepare"], sort_keys=True), spec["attention"])
        if last.get("key") == key:
            return last["value"]
        last.clear()
        gc.collect()
        before = _mem("bytes_in_use")
        t = time.perf_counter()
        cfg, graphdef, state = make_variant(name, base_cfg, base_state, a.seed)
        leaves, treedef = jax.tree_util.tree_flatten(state)
        jax.block_until_ready(leaves)
        del state
        gc.collect()
        value = (cfg, graphdef, leaves, treedef, time.perf_counter() - t,
                 (_mem("bytes_in_use") - before) / 2**30, weight_bytes(leaves) / 2**30)
        last.update(key=key, value=value)
        return value

    def run_variant(vi, name, bs):
        if time.perf_counter() > deadline:
            rows.append(dict(impl=f"jax:{name}", batches=bs, error="skipped: --time-budget spent"))
            log(rows[-1])
            return
        spec = VARIANTS[name]
        try:
            if name in kept:
                cfg, graphdef, leaves, treedef, prep_s, delta_gib, weight_gib = kept[name]
            else:
                cfg, graphdef, leaves, treedef, prep_s, delta_gib, weight_gib = build(name)
                if vi < a.more_variants and more_batches:
                    kept[name] = (cfg, graphdef, leaves, treedef, prep_s, delta_gib, weight_gib)
            policy = make_policy(graphdef, cfg, treedef, q01, q99)
            for b in bs:
                if time.perf_counter() > deadline:
                    rows.append(dict(impl=f"jax:{name}", batch=b, error="skipped: --time-budget spent"))
                    log(rows[-1])
                    continue
                ada = ah.AdaHorizonState.zeros((b,))
                t = time.perf_counter()
                compiled = policy.lower(leaves, obs_sets[b][0], ada).compile(compiler_options=spec.get("options") or None)
                compile_s = time.perf_counter() - t
                try:
                    text = compiled.as_text()
                    hlo = {k: text.count(m) for k, m in HLO_MARKERS.items()}
                except Exception:  # as_text is best effort
                    hlo = {}
                args = [(leaves, o, ada) for o in obs_sets[b]]
                med, p90, disp, n = time_calls(compiled, args, a.iters, a.warmup)
                row = dict(impl=f"jax:{name}" + ("[nocb-env]" if cb_env else ""), variant=name,
                           layout=spec["layout"], command_buffers=not (cb_env or "options" in spec),
                           direct=bool(a.direct), describe=describe(cfg), batch=b, median_ms=med * 1e3,
                           p90_ms=p90 * 1e3, dispatch_ms=disp * 1e3, runs=n, chunks_per_s=b / med,
                           actions_per_s=b * cfg.chunk_len / med, compile_s=compile_s, prepare_s=prep_s,
                           weights_gib=weight_gib, device_delta_gib=delta_gib, **_xla_memory(compiled),
                           peak_gib=_mem() / 2**30, hlo=hlo)
                rows.append(row)
                log(row)
                if b == batches[0] and name not in parity and not a.direct:
                    out = compiled(leaves, parity_obs, ada)
                    parity[name] = dict(bin_logits=np.asarray(out[3], np.float32),
                                        cont_actions=np.asarray(out[4], np.float32),
                                        disc_ids=np.asarray(out[5], np.int64))
                    save_parity()
                if a.profile and name in profile_set and b == batches[0]:
                    from benchmarks import profile_summary

                    try:
                        s = profile_summary.profile(compiled, args[0], iterations=a.profile_iters,
                                                    out_dir=os.path.join(a.profile, f"profile_{name}"))
                        log("\n" + profile_summary.format_summary(s))
                        row["profile"] = dict(busy_ms=s["busy_us"] / 1e3, idle_ms=s["idle_us"] / 1e3,
                                              kernels=s["kernels_per_iter"],
                                              categories_ms={c: v["us"] / 1e3 for c, v in s["categories"].items()})
                    except Exception as e:  # e.g. no device kernels in a CPU trace
                        log(f"profile failed: {type(e).__name__}: {e}"[:300])
                flush(rows)
                del compiled
        except Exception as e:  # one failing variant (e.g. a kernel the card lacks) keeps the rest
            rows.append(dict(impl=f"jax:{name}", variant=name, error=f"{type(e).__name__}: {e}"[:600]))
            log(rows[-1])
            flush(rows)
        finally:
            leaves = None
            gc.collect()

    def run_more():
        for vi, name in enumerate(variants[: a.more_variants]):
            if more_batches:
                run_variant(vi, name, more_batches)
                kept.pop(name, None)

    after = min(a.more_after or len(variants), len(variants))
    for vi, name in enumerate(variants):  # variants at --batches; the larger batches after --more-after of them
        run_variant(vi, name, batches)
        if vi + 1 == after:
            run_more()
    if parity:
        log(f"outputs of {sorted(parity)} on the parity observation -> {a.parity_out}")
    return rows


def print_table(rows):
    print(f"\n{'impl':28s} {'batch':>5s} {'median ms':>10s} {'p90 ms':>8s} {'disp ms':>8s} {'chunks/s':>9s} "
          f"{'compile s':>9s} {'weights GiB':>11s} {'xla peak GiB':>12s} {'peak GiB':>8s}")
    for r in rows:
        if "error" in r:
            print(f"{r['impl']:28s} ERROR {r['error'][:90]}")
        elif r["impl"].startswith("parity:"):
            print(f"{r['impl']:28s} vs {r['against']:14s} KL(bins) mean {r['kl_bins_mean']:.2e} max "
                  f"{r['kl_bins_max']:.2e}  cont rel {r['cont_rel']:.2e}  ids equal {r['ids_equal']:.3f}")
        else:
            nan = float("nan")
            print(f"{r['impl']:28s} {r['batch']:5d} {r['median_ms']:10.2f} {r['p90_ms']:8.2f} "
                  f"{r.get('dispatch_ms', nan):8.2f} {r['chunks_per_s']:9.1f} {r.get('compile_s', nan):9.1f} "
                  f"{r.get('weights_gib', nan):11.3f} {r.get('xla_peak_gib', nan):12.3f} {r['peak_gib']:8.2f}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", default="debug")
    p.add_argument("--variants", default="scan,fused", help=f"comma list of {sorted(VARIANTS)}")
    p.add_argument("--batches", default="1", help="batches timed for every variant (the first: parity, profile)")
    p.add_argument("--more-batches", default="", help="batches timed for the first --more-variants variants only")
    p.add_argument("--more-variants", type=int, default=1)
    p.add_argument("--more-after", type=int, default=0,
                   help="time the larger batches after this many variants (default: after all)")
    p.add_argument("--iters", type=int, default=50)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--time-budget", type=float, default=1e9, help="seconds; later variants are skipped after it")
    p.add_argument("--direct", action="store_true", help="draw each layout's weights directly (no bf16 model)")
    p.add_argument("--no-command-buffers", action="store_true",
                   help="XLA_FLAGS --xla_gpu_enable_command_buffer= for this whole process")
    p.add_argument("--export-hf", default=None, help="write the random weights here (HF layout) for --torch-from")
    p.add_argument("--parity-out", default=None, help="save each variant's outputs on one observation (.npz)")
    p.add_argument("--torch-from", default=None, help="time ONLY the PyTorch reference loaded from this folder")
    p.add_argument("--parity-in", default=None, help="with --torch-from: compare the saved JAX outputs (a,b.npz)")
    p.add_argument("--ref-out", default=None, help="with --parity-in: save torch's outputs (.npz) for "
                   "benchmarks/quant_gpu_layouts.py --ref")
    p.add_argument("--profile", default=None, help="folder: trace --profile-variants at the first batch")
    p.add_argument("--profile-variants", default="", help="comma list (default: the first variant)")
    p.add_argument("--profile-iters", type=int, default=5)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    bad = [v for v in a.variants.split(",") if v not in VARIANTS]
    if bad:
        p.error(f"unknown variants {bad}; use {sorted(VARIANTS)}")
    if a.direct and (a.export_hf or a.parity_out):
        p.error("--direct draws other weights than the bf16 model: no --export-hf / --parity-out with it")
    batches = [int(x) for x in a.batches.split(",") if x]
    more = [int(x) for x in a.more_batches.split(",") if x]
    log = lambda *x: print(*x, flush=True)  # noqa: E731
    command = "python benchmarks/policy_latency.py " + " ".join(sys.argv[1:] if argv is None else argv)
    date = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")

    if a.torch_from:
        # the config / fake observations import JAX: keep it off the GPU that PyTorch measures on
        os.environ["JAX_PLATFORMS"] = "cpu"
        import torch

        card = torch.cuda.get_device_name() if torch.cuda.is_available() else platform.machine()
        versions, kind = dict(torch=torch.__version__), "torch"
    else:
        if a.no_command_buffers:  # before the backend starts: XLA reads its flags once per process
            os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_gpu_enable_command_buffer=").strip()
        import jax

        card, versions, kind = device_name(), dict(jax=jax.__version__), jax.devices()[0].platform
    out = a.out or os.path.join(ROOT, "benchmarks", "results", f"policy_latency_{kind}_{a.size}.json")

    def flush(rows):
        rec = dict(benchmark="policy_latency", size=a.size, device=card, **versions, host=platform.node(),
                   date=date, command=command, xla_flags=os.environ.get("XLA_FLAGS", ""),
                   xla_mem_fraction=os.environ.get("XLA_PYTHON_CLIENT_MEM_FRACTION"), rows=rows)
        os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
        tmp = out + ".tmp"
        with open(tmp, "w") as f:
            json.dump(rec, f, indent=1)
        os.replace(tmp, out)

    if a.torch_from:
        from benchmarks.latency_torch import bench_torch

        rows = bench_torch(a, batches + [b for b in more if b not in batches], log)
    else:
        rows = bench_jax(a, batches, more, a.variants.split(","), log, flush)
    flush(rows)
    print_table(rows)
    return rows


if __name__ == "__main__":
    main()
