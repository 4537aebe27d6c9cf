"""Numerical parity of our VLA with the PyTorch reference at full size, through export_hf.

    python benchmarks/parity_7b.py --size=debug                    # CPU, seconds (checks the pipeline)
    python benchmarks/parity_7b.py --size=7b                       # one GPU (H100/H200), a few minutes

Random weights of sane scale (linears ~ N(0, 1/fan_in), norms ~ 1 + 0.1 N) in OUR model, bf16,
with random non-zero LoRA adapters (rank --lora_rank, 0 for none) -> export_hf (LoRA merged in
float32, rounded once to bf16) -> tests/weights/torch_reference.py (timm ViTs + transformers' Llama,
OpenVLA's key layout, loaded strictly) in bf16 on CUDA. Compared on the same observations:
  ours (LoRA unmerged, as trained) and ours (merged, the exact exported weights) vs torch bf16,
  and, with --fp32_reference, each bf16 run vs torch float32 on the same (bf16-valued) weights:
  KL(p_ref || p_ours) of the LM-head distributions (full padded vocab, and the 256 bins only),
  relative L2 error of the continuous actions, the fraction of identical discrete action ids,
  relative L2 error of the fused vision features / projector output / final hidden states.
Memory: one model at a time on the device (JAX arrays freed, allocator set to return memory
before torch loads); host memory holds one tensor at a time during export.
Prints a table; appends a record (card, command, date, versions) to benchmarks/results/parity_<size>.json.
Must not be imported by the package; it measures, it does not assert.
"""

from __future__ import annotations

import os

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
os.environ.setdefault("XLA_PYTHON_CLIENT_ALLOCATOR", "platform")  # give memory back before torch runs

import argparse  # noqa: E402
import datetime  # noqa: E402
import gc  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

from evla_jax.models.config import get_model_config  # noqa: E402
from evla_jax.models.lora import merge_lora  # noqa: E402
from evla_jax.models.vla import policy_from_forward  # noqa: E402
from evla_jax.weights.export_hf import export_hf  # noqa: E402

from benchmarks.common import compare, random_state  # noqa: E402,F401

RESULTS = os.path.join(ROOT, "benchmarks", "results")


# ---------------------------------------------------------------- the two sides
def run_ours(graphdef, state, cfg, obs) -> dict:
    f = jax.jit(lambda st, o: nnx.merge(graphdef, st)(o, return_hidden=True))
    out = f(state, obs)
    pol = policy_from_forward(out, cfg)
    h = out.hidden
    res = dict(logits=out.logits, cont_actions=out.cont_actions, disc_ids=pol.disc_ids,
               vision_features=h["vision_features"], projected=h["projected"], llm_final=h["llm_final"])
    return {k: np.asarray(jax.device_get(v), np.float32 if k != "disc_ids" else np.int64) for k, v in res.items()}


def run_torch(hf_dir: str, obs, dtype, device) -> dict:
    import torch

    from tests.weights.torch_reference import load_hf_dir

    ref = load_hf_dir(hf_dir, dtype=dtype, device=device)
    t = lambda x: torch.from_numpy(np.array(x)).to(device)  # noqa: E731
    images = [t(obs.image)] + ([t(obs.wrist_image)] if obs.wrist_image is not None else [])
    out = ref(images, t(obs.tokens).long(), t(obs.token_mask), t(obs.action_start).long(),
              t(obs.proprio) if obs.proprio is not None else None)
    keys = ("logits", "cont_actions", "disc_ids", "vision_features", "projected", "llm_final")
    res = {k: (out[k].float() if k != "disc_ids" else out[k]).cpu().numpy() for k in keys}
    del ref, out
    gc.collect()
    if device != "cpu":
        torch.cuda.empty_cache()
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="7b", choices=["debug", "small", "7b"])
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--lora_rank", type=int, default=32, help="random adapters merged on export (0: none)")
    ap.add_argument("--oft", action="store_true", help="OFT LIBERO options: wrist image + proprio token")
    ap.add_argument("--attention", default=None, choices=[None, "xla", "cudnn"])
    ap.add_argument("--fp32_reference", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--workdir", default=None, help="where the exported HF folder goes (default: a temp dir)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    import torch

    device = "cuda" if torch.cuda.is_available() else "cpu"
    times = {}
    t0 = time.perf_counter()
    cfg = get_model_config(a.size, dtype="bfloat16", param_dtype="bfloat16", remat=False, lora_rank=a.lora_rank,
                           lora_alpha=16.0, attention_impl=a.attention, use_wrist=a.oft, use_proprio=a.oft)
    graphdef, state = random_state(cfg, a.seed)
    obs = cfg.fake_obs(a.batch, rng=a.seed + 1)
    times["init_s"] = time.perf_counter() - t0

    t = time.perf_counter()
    ours_lora = run_ours(graphdef, state, cfg, obs)
    times["ours_lora_s"] = time.perf_counter() - t
    work = a.workdir or tempfile.mkdtemp(prefix="parity_")
    hf_dir = os.path.join(work, f"hf_{a.size}")
    t = time.perf_counter()
    export_hf(hf_dir, state, cfg, dtype="bfloat16", overwrite=True)
    times["export_s"] = time.perf_counter() - t
    t = time.perf_counter()
    ours_merged = ours_lora
    if a.lora_rank:
        merged = merge_lora(state, cfg.lora_scale)
        del state
        mcfg = cfg.replace(lora_rank=0)
        mgraph, _ = nnx.split(nnx.eval_shape(lambda: mcfg.create(jax.random.key(0))))
        ours_merged = run_ours(mgraph, merged, mcfg, obs)
        del merged
    else:
        del state
    gc.collect()
    jax.clear_caches()
    times["ours_merged_s"] = time.perf_counter() - t

    t = time.perf_counter()
    ref16 = run_torch(hf_dir, obs, torch.bfloat16, device)
    times["torch_bf16_s"] = time.perf_counter() - t
    rows = {"ours_lora_vs_torch_bf16": compare(ours_lora, ref16, cfg.vocab_size),
            "ours_merged_vs_torch_bf16": compare(ours_merged, ref16, cfg.vocab_size)}
    if a.fp32_reference:
        t = time.perf_counter()
        ref32 = run_torch(hf_dir, obs, torch.float32, device)
        times["torch_fp32_s"] = time.perf_counter() - t
        rows.update({"ours_merged_vs_torch_fp32": compare(ours_merged, ref32, cfg.vocab_size),
                     "torch_bf16_vs_torch_fp32": compare(ref16, ref32, cfg.vocab_size)})
    if not a.workdir:
        shutil.rmtree(work, ignore_errors=True)

    cols = ["kl_mean", "kl_max", "kl_bins_mean", "cont_rel", "ids_equal", "vision_rel", "projector_rel", "final_rel"]
    card = torch.cuda.get_device_name() if device == "cuda" else platform.processor() or platform.machine()
    print(f"\nparity, size={a.size}, batch={a.batch}, lora_rank={a.lora_rank}, oft={a.oft}, card={card}")
    print(f"{'comparison':28s}" + "".join(f"{c:>14s}" for c in cols))
    for name, r in rows.items():
        print(f"{name:28s}" + "".join(f"{r[c]:14.3e}" if c != "ids_equal" else f"{r[c]:14.4f}" for c in cols))
    print("times: " + ", ".join(f"{k}={v:.1f}" for k, v in times.items()))

    record = dict(date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                  command=" ".join(["python", os.path.relpath(__file__, ROOT)]
                                   + (sys.argv[1:] if argv is None else list(argv))),
                  card=card, jax_device=str(jax.devices()[0].device_kind), jax=jax.__version__,
                  torch=torch.__version__, size=a.size, batch=a.batch, lora_rank=a.lora_rank, oft=a.oft,
                  attention=a.attention, seq_len=cfg.seq_len(), results=rows, times_s=times)
    os.makedirs(RESULTS, exist_ok=True)
    path = os.path.join(RESULTS, f"parity_{a.size}.json")
    from benchmarks.common import append_record

    append_record(path, record, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
