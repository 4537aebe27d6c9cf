"""One-chunk policy latency: our jitted forward + both heads + unnormalize + AdaHorizon in several
serving layouts, against the PyTorch reference of the same architecture on the same random weights.

  # one H100, two processes in one device call (benchmarks/gpu_call_latency.sh):
  python benchmarks/policy_latency.py --size=7b --variants=fused-cudnn,fp8-cudnn,scan \
      --batches=1 --more-batches=4,16,64 --export-hf=/dev/shm/hf7b --parity-out=/dev/shm/p.npz \
      --profile=$OUT
  python benchmarks/policy_latency.py --size=7b --torch-from=/dev/shm/hf7b --batches=1,4,16,64 \
      --parity-in=/dev/shm/p.npz
  python benchmarks/policy_latency.py --size=debug --variants=scan,fused,fp8  # CPU smoke run

Variants (models/inference.py builds each from the same trained-layout weights):
  scan            the layout we train: stacked layers under lax.scan, attention as configured
  scan-cudnn      the same with cuDNN fused attention
  unrolled-cudnn  layers unrolled (no per-layer slice of the stacked weights)
  fused[-cudnn|-xla]  unrolled + q|k|v and gate|up fused into one GEMM each
  fp8[-cudnn]     fused + fp8 (e4m3) weights and activations in every decoder GEMM
  int8[-cudnn]    fused + int8 weight-only decoder GEMMs
The jitted function takes the weights as a flat list of arrays (no pytree walk of the nnx.State per
call); it is compiled once per (variant, batch) with `.lower().compile()`, and the kernels XLA
chose are counted in its HLO (XLA's cost analysis is not recorded: on the GPU it leaves out the
cuBLAS GEMMs, most of the work). Timing: warm-up, then median / p90 over >= --iters synchronous calls
(block_until_ready), inputs rotated among 3 random observation sets; `dispatch_ms` is the time
until the call returns (host work). --profile traces the first variant at batch 1 and writes the
kernel summary (profile_summary.py). --parity-out saves every variant's outputs on one observation
so that the torch process can report KL / relative errors (the quantized variants' accuracy cost).
Results: JSON with card, command and date (benchmarks/results/ or --out).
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
sys.path.insert(0, ROOT)

VARIANTS = {
    "scan": dict(prepare=None, attention="keep"),
    "scan-cudnn": dict(prepare=None, attention="cudnn"),
    "unrolled-cudnn": dict(prepare=dict(unroll=True, fuse=False), attention="cudnn"),
    "fused": dict(prepare=dict(unroll=True, fuse=True), attention="keep"),
    "fused-cudnn": dict(prepare=dict(unroll=True, fuse=True), attention="cudnn"),
    "fused-xla": dict(prepare=dict(unroll=True, fuse=True), attention="xla"),
    "fp8": dict(prepare=dict(unroll=True, fuse=True, quant_mode="fp8"), attention="keep"),
    "fp8-cudnn": dict(prepare=dict(unroll=True, fuse=True, quant_mode="fp8"), attention="cudnn"),
    "int8": dict(prepare=dict(unroll=True, fuse=True, quant_mode="int8"), attention="keep"),
    "int8-cudnn": dict(prepare=dict(unroll=True, fuse=True, quant_mode="int8"), attention="cudnn"),
}
# "<variant>-nocb": the same compiled without XLA's command buffers (CUDA graphs). With them, each
# call re-records / updates one graph of ~1,200 kernels on the host before the GPU starts (the
# first profile showed ~3 ms of host time per call, serial with the GPU); without them the host
# launches kernels while the GPU runs the earlier ones.
NO_COMMAND_BUFFERS = {"xla_gpu_enable_command_buffer": ""}
VARIANTS.update({f"{k}-nocb": dict(v, options=NO_COMMAND_BUFFERS) for k, v in list(VARIANTS.items())})
# Custom-call targets / kernel kinds counted in each compiled program (which kernels XLA chose).
HLO_MARKERS = {"cublas_gemm": "__cublas$gemm", "cublaslt": "__cublas$lt$matmul", "cublaslt_fp8": "$lt$matmul$f8",
               "cudnn_fmha": "__cudnn$fmha", "triton_gemm": "__triton_gemm", "command_buffer": "command_buffer"}


def device_name() -> str:
    import jax

    d = jax.devices()[0]
    return getattr(d, "device_kind", d.platform)


def make_variant(name, base_cfg, base_state):
    """(cfg, graphdef, state) of one serving layout, built from the trained-layout weights."""
    import jax
    from flax import nnx

    from evla_jax.models import inference

    spec = VARIANTS[name]
    if spec["prepare"] is None:
        cfg = base_cfg if spec["attention"] == "keep" else base_cfg.replace(attention_impl=spec["attention"])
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


def _peak_gib():
    import jax

    try:
        return jax.devices()[0].memory_stats().get("peak_bytes_in_use", 0) / 2**30
    except Exception:  # CPU devices have no memory stats
        return 0.0


def _stats(cfg):
    g = np.random.default_rng(0)
    return (-np.abs(g.normal(size=cfg.action_dim)).astype(np.float32),
            np.abs(g.normal(size=cfg.action_dim)).astype(np.float32))


def bench_jax(a, batches, more_batches, variants, log):
    import jax
    import jax.numpy as jnp

    from benchmarks.common import random_state
    from evla_jax.actions import adahorizon as ah
    from evla_jax.models.config import get_model_config
    from evla_jax.models.inference import describe

    deadline = time.perf_counter() + a.time_budget
    rows, parity = [], {}
    t0 = time.perf_counter()
    base_cfg = get_model_config(a.size, lora_rank=0, remat=False)
    _, base_state = random_state(base_cfg, a.seed)
    jax.block_until_ready(jax.tree_util.tree_leaves(base_state))
    log(f"random {a.size} weights in {time.perf_counter() - t0:.1f} s")
    if a.export_hf:
        from evla_jax.weights.export_hf import export_hf

        t = time.perf_counter()
        export_hf(a.export_hf, base_state, base_cfg, dtype="bfloat16", overwrite=True, log=lambda *x: None)
        log(f"exported the same weights (HF layout) to {a.export_hf} in {time.perf_counter() - t:.1f} s")
    q01, q99 = (jnp.asarray(x) for x in _stats(base_cfg))
    obs_sets = {b: [base_cfg.fake_obs(b, rng=100 * b + i) for i in range(3)] for b in sorted(set(batches + more_batches))}
    parity_obs = obs_sets[batches[0]][0]
    kept = {}  # the first --more-variants layouts stay on the device for the larger batches

    def run_variant(vi, name, bs):
        if time.perf_counter() > deadline:
            rows.append(dict(impl=f"jax:{name}", batches=bs, error="skipped: --time-budget spent"))
            log(rows[-1])
            return
        try:
            t = time.perf_counter()
            if name in kept:
                cfg, graphdef, leaves, treedef, prep_s = kept[name]
            else:
                cfg, graphdef, state = make_variant(name, base_cfg, base_state)
                leaves, treedef = jax.tree_util.tree_flatten(state)
                jax.block_until_ready(leaves)
                prep_s = time.perf_counter() - t
                del state
                if vi < a.more_variants and more_batches:
                    kept[name] = (cfg, graphdef, leaves, treedef, prep_s)
            weight_gib = sum(x.size * x.dtype.itemsize for x in leaves) / 2**30
            policy = make_policy(graphdef, cfg, treedef, q01, q99)
            for b in bs:
                if time.perf_counter() > deadline:
                    rows.append(dict(impl=f"jax:{name}", batch=b, error="skipped: --time-budget spent"))
                    log(rows[-1])
                    continue
                ada = ah.AdaHorizonState.zeros((b,))
                t = time.perf_counter()
                compiled = policy.lower(leaves, obs_sets[b][0], ada).compile(
                    compiler_options=VARIANTS[name].get("options") or None)
                compile_s = time.perf_counter() - t
                try:
                    text = compiled.as_text()
                    hlo = {k: text.count(m) for k, m in HLO_MARKERS.items()}
                except Exception:  # as_text is best effort
                    hlo = {}
                args = [(leaves, o, ada) for o in obs_sets[b]]
                med, p90, disp, n = time_calls(compiled, args, a.iters, a.warmup)
                row = dict(impl=f"jax:{name}", layout=describe(cfg), batch=b, median_ms=med * 1e3,
                           p90_ms=p90 * 1e3, dispatch_ms=disp * 1e3, runs=n, chunks_per_s=b / med,
                           actions_per_s=b * cfg.chunk_len / med, compile_s=compile_s, prepare_s=prep_s,
                           weights_gib=weight_gib, peak_gib=_peak_gib(), hlo=hlo)
                rows.append(row)
                log(row)
                if b == batches[0] and name not in parity:
                    out = compiled(leaves, parity_obs, ada)
                    parity[name] = dict(bin_logits=np.asarray(out[3], np.float32),
                                        cont_actions=np.asarray(out[4], np.float32),
                                        disc_ids=np.asarray(out[5], np.int64))
                if a.profile and vi == 0 and b == batches[0]:
                    from benchmarks import profile_summary

                    try:
                        s = profile_summary.profile(compiled, args[0], iterations=a.profile_iters,
                                                    out_dir=a.profile)
                        log("\n" + profile_summary.format_summary(s))
                        row["profile"] = dict(busy_ms=s["busy_us"] / 1e3, idle_ms=s["idle_us"] / 1e3,
                                              kernels=s["kernels_per_iter"],
                                              categories_ms={c: v["us"] / 1e3 for c, v in s["categories"].items()})
                    except Exception as e:  # e.g. no device kernels in a CPU trace
                        log(f"profile failed: {type(e).__name__}: {e}"[:300])
                del compiled
        except Exception as e:  # one failing variant (e.g. a kernel the card lacks) keeps the rest
            rows.append(dict(impl=f"jax:{name}", error=f"{type(e).__name__}: {e}"[:600]))
            log(rows[-1])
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
    if a.parity_out:
        flat = {f"{v}/{k}": x for v, d in parity.items() for k, x in d.items()}
        obs = {f"obs/{k}": np.asarray(getattr(parity_obs, k)) for k in ("image", "tokens", "token_mask", "action_start")}
        tmp = a.parity_out + ".tmp.npz"
        np.savez(tmp, vocab_size=base_cfg.vocab_size, **flat, **obs)
        os.replace(tmp, a.parity_out)
        log(f"outputs of {sorted(parity)} on the parity observation -> {a.parity_out}")
    return rows


# ---------------------------------------------------------------- the PyTorch reference
def _sync(dev):
    import torch

    if dev == "cuda":
        torch.cuda.synchronize()


def bench_torch(a, batches, log):
    """timm ViTs + transformers' Llama (SDPA), bf16, eager, from the folder bench_jax exported."""
    import torch

    from evla_jax.models.config import get_model_config
    from tests.weights.torch_reference import load_hf_dir

    cfg = get_model_config(a.size, lora_rank=0)
    dev = "cuda" if torch.cuda.is_available() else "cpu"
    t = time.perf_counter()
    model = load_hf_dir(a.torch_from, dtype=torch.bfloat16 if dev == "cuda" else torch.float32, device=dev).eval()
    log(f"torch reference loaded in {time.perf_counter() - t:.1f} s")
    rows = []
    for b in batches:
        obs_sets = [cfg.fake_obs(b, rng=100 * b + i) for i in range(3)]
        inputs = [dict(images=[torch.from_numpy(np.asarray(o.image)).to(dev)],
                       tokens=torch.from_numpy(np.asarray(o.tokens)).long().to(dev),
                       token_mask=torch.from_numpy(np.asarray(o.token_mask)).to(dev),
                       action_start=torch.from_numpy(np.asarray(o.action_start)).long().to(dev)) for o in obs_sets]

        @torch.inference_mode()
        def run(x):
            out = model(**x)
            _sync(dev)
            return out

        for i in range(a.warmup):
            run(inputs[i % 3])
        if dev == "cuda":
            torch.cuda.reset_peak_memory_stats()
        ts = []
        t_start = time.perf_counter()
        while len(ts) < a.iters:
            t = time.perf_counter()
            run(inputs[len(ts) % 3])
            ts.append(time.perf_counter() - t)
            if time.perf_counter() - t_start > 20.0 and len(ts) >= 10:
                break
        med, p90 = float(np.median(ts)), float(np.percentile(ts, 90))
        rows.append(dict(impl="torch:eager-sdpa", batch=b, median_ms=med * 1e3, p90_ms=p90 * 1e3, runs=len(ts),
                         chunks_per_s=b / med, actions_per_s=b * cfg.chunk_len / med,
                         peak_gib=(torch.cuda.max_memory_allocated() if dev == "cuda" else 0) / 2**30))
        log(rows[-1])
    if a.parity_in:
        rows += parity_vs_torch(a.parity_in, model, dev, log)
    return rows


def parity_vs_torch(path, model, dev, log):
    """KL (256 bins) / relative error / id agreement of each JAX variant vs torch bf16 and fp32."""
    import torch

    from benchmarks.common import kl, rel

    z = np.load(path)
    vocab = int(z["vocab_size"])
    lo = vocab - 256
    t = lambda k: torch.from_numpy(np.array(z[f"obs/{k}"])).to(dev)  # noqa: E731
    x = dict(images=[t("image")], tokens=t("tokens").long(), token_mask=t("token_mask"),
             action_start=t("action_start").long())
    variants = sorted({k.split("/")[0] for k in z.files if "/" in k and not k.startswith("obs/")})

    def ref_outputs():
        with torch.inference_mode():
            out = model(**x)
        n = out["cont_actions"].shape[1] * out["cont_actions"].shape[2]
        return dict(bin_logits=out["logits"][:, :n, lo:vocab].float().cpu().numpy(),
                    cont_actions=out["cont_actions"].float().cpu().numpy(),
                    disc_ids=out["disc_ids"].cpu().numpy())

    def cmp(ours, ref):
        k = kl(ref["bin_logits"], ours["bin_logits"])
        return dict(kl_bins_mean=k[0], kl_bins_max=k[1], cont_rel=rel(ours["cont_actions"], ref["cont_actions"]),
                    ids_equal=float((ours["disc_ids"] == ref["disc_ids"]).mean()))

    ours = {v: {k: z[f"{v}/{k}"] for k in ("bin_logits", "cont_actions", "disc_ids")} for v in variants}
    refs = {"torch_bf16": ref_outputs()}
    try:
        model.float()
        refs["torch_fp32"] = ref_outputs()
    except Exception as e:  # out of memory on a small card: bf16 reference only
        log(f"no float32 reference: {type(e).__name__}: {e}"[:300])
    rows = []
    for rname, ref in refs.items():
        for v in variants:
            rows.append(dict(impl=f"parity:{v}", against=rname, **cmp(ours[v], ref)))
            log(rows[-1])
        if rname == "torch_fp32":
            rows.append(dict(impl="parity:torch_bf16", against=rname, **cmp(refs["torch_bf16"], ref)))
            log(rows[-1])
    return rows


def print_table(rows):
    print(f"\n{'impl':24s} {'batch':>5s} {'median ms':>10s} {'p90 ms':>8s} {'disp ms':>8s} {'chunks/s':>9s} "
          f"{'compile s':>9s} {'peak GiB':>8s}")
    for r in rows:
        if "error" in r:
            print(f"{r['impl']:24s} ERROR {r['error'][:90]}")
        elif r["impl"].startswith("parity:"):
            print(f"{r['impl']:24s} vs {r['against']:10s} KL(bins) mean {r['kl_bins_mean']:.2e} max {r['kl_bins_max']:.2e}"
                  f"  cont rel {r['cont_rel']:.2e}  ids equal {r['ids_equal']:.3f}")
        else:
            print(f"{r['impl']:24s} {r['batch']:5d} {r['median_ms']:10.2f} {r['p90_ms']:8.2f} "
                  f"{r.get('dispatch_ms', float('nan')):8.2f} {r['chunks_per_s']:9.1f} "
                  f"{r.get('compile_s', float('nan')):9.1f} {r['peak_gib']:8.2f}")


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
    p.add_argument("--export-hf", default=None, help="write the random weights here (HF layout) for --torch-from")
    p.add_argument("--parity-out", default=None, help="save each variant's outputs on one observation (.npz)")
    p.add_argument("--torch-from", default=None, help="time ONLY the PyTorch reference loaded from this folder")
    p.add_argument("--parity-in", default=None, help="with --torch-from: compare the saved JAX outputs")
    p.add_argument("--profile", default=None, help="folder: trace the first variant at the first batch")
    p.add_argument("--profile-iters", type=int, default=5)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    bad = [v for v in a.variants.split(",") if v not in VARIANTS]
    if bad:
        p.error(f"unknown variants {bad}; use {sorted(VARIANTS)}")
    batches = [int(x) for x in a.batches.split(",") if x]
    more = [int(x) for x in a.more_batches.split(",") if x]
    log = lambda *x: print(*x, flush=True)  # noqa: E731

    if a.torch_from:
        # the config / fake observations import JAX: keep it off the GPU that PyTorch measures on
        os.environ["JAX_PLATFORMS"] = "cpu"
        rows = bench_torch(a, batches + [b for b in more if b not in batches], log)
        import torch

        card = torch.cuda.get_device_name() if torch.cuda.is_available() else platform.machine()
        versions = dict(torch=torch.__version__)
        kind = "torch"
    else:
        import jax

        rows = bench_jax(a, batches, more, a.variants.split(","), log)
        card, versions, kind = device_name(), dict(jax=jax.__version__), jax.devices()[0].platform
    print_table(rows)
    rec = dict(benchmark="policy_latency", size=a.size, device=card, **versions, host=platform.node(),
               date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
               command="python benchmarks/policy_latency.py " + " ".join(sys.argv[1:] if argv is None else argv),
               rows=rows)
    out = a.out or os.path.join(ROOT, "benchmarks", "results", f"policy_latency_{kind}_{a.size}.json")
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    tmp = out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(rec, f, indent=1)
    os.replace(tmp, out)
    return rows


if __name__ == "__main__":
    main()
