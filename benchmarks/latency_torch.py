"""The PyTorch side of policy_latency.py: the reference's latency, and the parity of every JAX variant.

Run through `python benchmarks/policy_latency.py --torch-from=HF_DIR [--parity-in=A.npz,B.npz]` in
its own process (JAX stays on the CPU there: it must not reserve the card PyTorch measures on).
bench_torch: timm ViTs + transformers' Llama (SDPA), bf16 on the GPU (float32 on the CPU), eager,
loaded from the folder bench_jax exported with export_hf (the same weights).
parity_vs_torch: KL over the 256 action bins, continuous relative error and discrete id agreement
of each JAX variant's saved outputs against torch bf16 and (when it fits) torch float32.
This file never imports the JAX model.
"""

from __future__ import annotations

import time

import numpy as np


def _sync(dev):
    import torch

    if dev == "cuda":
        torch.cuda.synchronize()


def bench_torch(a, batches, log):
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
        rows += parity_vs_torch([p for p in a.parity_in.split(",") if p], model, dev, log,
                                ref_out=getattr(a, "ref_out", None))
    return rows


def _load_parity(paths):
    """{variant: outputs} from one or more npz files of bench_jax (same weights, same observation)."""
    ours, obs, vocab = {}, None, None
    for path in paths:
        z = np.load(path)
        vocab = int(z["vocab_size"])
        o = {k[4:]: np.array(z[k]) for k in z.files if k.startswith("obs/")}
        if obs is None:
            obs = o
        elif any(not np.array_equal(obs[k], o[k]) for k in obs):
            raise ValueError(f"{path} was saved on another observation than {paths[0]}: run both with the "
                             f"same --size, --seed and --batches")
        for k in z.files:
            if "/" in k and not k.startswith("obs/"):
                v, name = k.split("/", 1)
                ours.setdefault(v, {})[name] = np.array(z[k])
    return ours, obs, vocab


def save_refs(path, refs: dict, obs: dict, vocab: int, fingerprint=None):
    """The reference outputs {name: {bin_logits, cont_actions, disc_ids}} and their observation, for
    later JAX processes (benchmarks/quant_gpu_layouts.py --ref) that compare without PyTorch."""
    flat = {f"{r}/{k}": v for r, d in refs.items() for k, v in d.items()}
    extra = {} if fingerprint is None else {"fingerprint": fingerprint}
    tmp = path + ".tmp.npz"
    np.savez(tmp, vocab_size=vocab, **flat, **{f"obs/{k}": v for k, v in obs.items()}, **extra)
    import os

    os.replace(tmp, path)


def parity_vs_torch(paths, model, dev, log, ref_out=None):
    """KL (256 bins) / relative error / id agreement of each JAX variant vs torch bf16 and fp32;
    ref_out: also save the references' outputs there (save_refs)."""
    import torch

    from benchmarks.common import kl, rel

    ours, o, vocab = _load_parity(paths)
    lo = vocab - 256
    t = lambda k: torch.from_numpy(o[k]).to(dev)  # noqa: E731
    x = dict(images=[t("image")], tokens=t("tokens").long(), token_mask=t("token_mask"),
             action_start=t("action_start").long())

    def ref_outputs():
        with torch.inference_mode():
            out = model(**x)
        n = out["cont_actions"].shape[1] * out["cont_actions"].shape[2]
        return dict(bin_logits=out["logits"][:, :n, lo:vocab].float().cpu().numpy(),
                    cont_actions=out["cont_actions"].float().cpu().numpy(),
                    disc_ids=out["disc_ids"].cpu().numpy())

    def cmp(mine, ref):
        k = kl(ref["bin_logits"], mine["bin_logits"])
        return dict(kl_bins_mean=k[0], kl_bins_max=k[1], cont_rel=rel(mine["cont_actions"], ref["cont_actions"]),
                    ids_equal=float((mine["disc_ids"] == ref["disc_ids"]).mean()))

    refs = {("torch_bf16" if dev == "cuda" else "torch_fp32_cpu"): ref_outputs()}
    if dev == "cuda":
        try:
            model.float()
            refs["torch_fp32"] = ref_outputs()
        except Exception as e:  # out of memory on a small card: bf16 reference only
            log(f"no float32 reference: {type(e).__name__}: {e}"[:300])
    if ref_out:
        fp = np.load(paths[0]).get("fingerprint") if "fingerprint" in np.load(paths[0]).files else None
        save_refs(ref_out, refs, o, vocab, fp)
        log(f"reference outputs {sorted(refs)} -> {ref_out}")
    rows = []
    for rname, ref in refs.items():
        for v in sorted(ours):
            rows.append(dict(impl=f"parity:{v}", against=rname, **cmp(ours[v], ref)))
            log(rows[-1])
        if rname == "torch_fp32":
            rows.append(dict(impl="parity:torch_bf16", against=rname, **cmp(refs["torch_bf16"], ref)))
            log(rows[-1])
    return rows
