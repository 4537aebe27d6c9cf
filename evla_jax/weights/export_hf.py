"""Export a model trained here to OpenVLA's Hugging Face layout (the reverse of import_openvla).

    export_hf(out_dir, state, cfg, dataset_statistics=..., tokenizer=...)   # state: nnx.State / Module
    python -m evla_jax.weights.export_hf --ckpt=CKPT_DIR --out=HF_DIR      # an imported checkpoint
    python -m evla_jax.weights.export_hf --run=WORKDIR --out=HF_DIR        # a train.py run (latest step)

Writes config.json (OpenVLA fields + an `evla_jax` block), model*.safetensors (+ index) in OpenVLA's
key layout, OFT's action_head--<step>_checkpoint.pt and proprio_projector--<step>_checkpoint.pt
(keys as OFT's loader expects after it strips "module."), dataset_statistics.json, tokenizer.model
and the HF side files carried by the import.

LoRA is merged per tensor, W' = W + (A @ B) * alpha / r, in float32 and rounded ONCE to the export
dtype (merging in bf16, with the wrong scale, or leaving the heads behind are the ways OpenVLA-OFT
merges go wrong). Tensors OpenVLA stores but never runs (final ViT norms, SigLIP's attention-pool)
are copied from the import when available, else written as identity/zeros (documented, unused).
Each tensor is produced when its bytes are due (slices of stacked layers one at a time), so host
memory holds one tensor, never a second copy of the model. Written under a temporary name, renamed.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from typing import Optional

import ml_dtypes
import numpy as np
from flax import nnx

from evla_jax import atomic
from evla_jax.actions.tokenizer import model_file
from evla_jax.weights import mapping
from evla_jax.weights.hf_config import hf_config_from_model_config, timm_kwargs
from evla_jax.atomic import write_json_atomic
from evla_jax.weights.safetensors_io import Item, SafetensorsReader, write_file, write_sharded

_NP = {"bfloat16": np.dtype(ml_dtypes.bfloat16), "float32": np.dtype(np.float32), "float16": np.dtype(np.float16)}
COMPONENT_PREFIXES = {"action_head.": "action_head", "proprio_projector.": "proprio_projector"}


class ExportError(ValueError):
    pass


def _leaves(state) -> dict:
    if isinstance(state, nnx.Module):
        state = nnx.state(state)
    return {tuple(p): v.get_value() for p, v in nnx.to_flat_state(state) if isinstance(v, nnx.Variable)}


def _merged_getter(flat: dict, path: tuple, index: Optional[int], scale: float):
    """A producer of our (merged) array for one entry, as float32-merged numpy."""
    a_path, b_path = path[:-1] + ("lora_a",), path[:-1] + ("lora_b",)
    has_lora = path[-1] == "kernel" and a_path in flat

    def get():
        k = flat[path] if index is None else flat[path][index]
        if not has_lora:
            return np.asarray(k)
        a = flat[a_path] if index is None else flat[a_path][index]
        b = flat[b_path] if index is None else flat[b_path][index]
        k32 = np.asarray(k).astype(np.float32)
        delta = np.asarray(a).astype(np.float32) @ np.asarray(b).astype(np.float32)
        return k32 + delta * np.float32(scale)

    return get, has_lora


def synth_unused(cfg) -> list[Item]:
    """OpenVLA's never-run tensors for towers built by timm (final norm; SigLIP's MAP head)."""
    items = []
    for t, vit in (("featurizer", cfg.dino), ("fused_featurizer", cfg.siglip)):
        kw, d, m = timm_kwargs(vit, cfg.image_size), vit.width, vit.mlp_dim
        pre = f"vision_backbone.{t}."
        shapes = {"norm.weight": ((d,), 1.0), "norm.bias": ((d,), 0.0)}
        if kw["global_pool"] == "map":
            shapes.update({
                "attn_pool.latent": ((1, 1, d), 0.0), "attn_pool.q.weight": ((d, d), 0.0), "attn_pool.q.bias": ((d,), 0.0),
                "attn_pool.kv.weight": ((2 * d, d), 0.0), "attn_pool.kv.bias": ((2 * d,), 0.0),
                "attn_pool.proj.weight": ((d, d), 0.0), "attn_pool.proj.bias": ((d,), 0.0),
                "attn_pool.norm.weight": ((d,), 1.0), "attn_pool.norm.bias": ((d,), 0.0),
                "attn_pool.mlp.fc1.weight": ((m, d), 0.0), "attn_pool.mlp.fc1.bias": ((m,), 0.0),
                "attn_pool.mlp.fc2.weight": ((d, m), 0.0), "attn_pool.mlp.fc2.bias": ((d,), 0.0),
            })
        for name, (shape, fill) in shapes.items():
            items.append(Item(pre + name, shape, np.dtype(np.float32),
                              lambda s=shape, f=fill: np.full(s, f, np.float32)))
    return items


def _save_component(path_stem: str, items: list[Item], log) -> str:
    """OFT component checkpoint: torch.save of {name: tensor} (.pt); safetensors when torch is absent."""
    try:
        import torch
    except ImportError:
        write_file(path_stem + ".safetensors", items)
        log(f"torch is not installed: wrote {os.path.basename(path_stem)}.safetensors instead of .pt "
            f"(OFT's loader wants .pt; convert with torch.save(safetensors.torch.load_file(...)))")
        return path_stem + ".safetensors"
    sd = {}
    for it in items:
        x = np.ascontiguousarray(it.produce())
        if x.dtype == np.dtype(ml_dtypes.bfloat16):
            sd[it.name] = torch.from_numpy(x.view(np.int16)).view(torch.bfloat16).clone()
        else:
            sd[it.name] = torch.from_numpy(x.copy())
    tmp = f"{path_stem}.pt.tmp-{os.getpid()}"
    torch.save(sd, tmp)
    os.replace(tmp, path_stem + ".pt")
    return path_stem + ".pt"


def export_hf(out_dir: str, state, cfg, *, dataset_statistics: Optional[dict] = None,
              tokenizer: Optional[str] = None, hf_extra_dir: Optional[str] = None,
              unused_tensors: Optional[str] = None, dtype: str = "bfloat16", step: int = 0,
              max_shard_bytes: int = 5 << 30, overwrite: bool = False, log=print) -> dict:
    """Write `state` (nnx.State / nnx.Module of `cfg`, LoRA merged on the way) as an OpenVLA HF folder."""
    if dtype not in _NP:
        raise ExportError(f"dtype={dtype!r}; use one of {sorted(_NP)}")
    out_dt = _NP[dtype]
    flat = _leaves(state)
    has_lora = any(p[-1] in ("lora_a", "lora_b") for p in flat)
    if has_lora and cfg.lora_rank <= 0:
        raise ExportError("the state holds LoRA factors but cfg.lora_rank == 0: pass the config it was trained with")
    scale = cfg.lora_scale
    target = {p: tuple(np.shape(x)) for p, x in flat.items() if p[-1] not in ("lora_a", "lora_b")}
    entries = mapping.plan(target, cfg)

    main, comps, merged = [], {v: [] for v in COMPONENT_PREFIXES.values()}, 0
    for e in entries:
        get, lora = _merged_getter(flat, e.path, e.index, scale)
        merged += int(lora)
        item = Item(e.torch, mapping.torch_shape(e.kind, e.shape), out_dt,
                    lambda get=get, k=e.kind: np.ascontiguousarray(mapping.to_torch(k, get())).astype(out_dt))
        comp = next((c for p, c in COMPONENT_PREFIXES.items() if e.torch.startswith(p)), None)
        if comp is None:
            main.append(item)
        else:  # OFT component files hold names without the module prefix
            comps[comp].append(item._replace(name=e.torch[len(comp) + 1:]))

    carried = []
    if unused_tensors and os.path.isfile(unused_tensors):
        r = SafetensorsReader([unused_tensors])
        carried = [Item(k, r.shape(k), r.dtype(k), lambda k=k: np.asarray(r.get(k))) for k in r.keys()]
    else:
        carried = [it._replace(dtype=out_dt, produce=lambda p=it.produce: p().astype(out_dt))
                   for it in synth_unused(cfg)]
    main += carried

    out_dir = os.path.abspath(out_dir)
    atomic.check_replace(out_dir, overwrite, atomic.has_marker, what="Hugging Face export")
    with atomic.new_folder(out_dir, atomic.has_marker, what="Hugging Face export") as tmp:
        if hf_extra_dir and os.path.isdir(hf_extra_dir):
            for f in os.listdir(hf_extra_dir):
                if f != "config.json":
                    shutil.copyfile(os.path.join(hf_extra_dir, f), os.path.join(tmp, f))
        hf = hf_config_from_model_config(cfg, norm_stats=dataset_statistics, torch_dtype=dtype)
        write_json_atomic(os.path.join(tmp, "config.json"), hf)
        shards = write_sharded(tmp, main, max_shard_bytes=max_shard_bytes)
        files = list(shards)
        for comp, items in comps.items():
            if items:
                files.append(os.path.basename(_save_component(os.path.join(tmp, f"{comp}--{step}_checkpoint"),
                                                              items, log)))
        if dataset_statistics:
            write_json_atomic(os.path.join(tmp, "dataset_statistics.json"), dataset_statistics)
        if tokenizer:
            shutil.copyfile(tokenizer, os.path.join(tmp, "tokenizer.model"))
        atomic.write_marker(tmp, "evla_jax.weights.export_hf")  # what --overwrite may replace
    summary = dict(out=out_dir, files=files, tensors=len(main) + sum(map(len, comps.values())),
                   lora_merged=merged, unused_carried=bool(unused_tensors and os.path.isfile(unused_tensors)),
                   dtype=dtype)
    log(f"exported {summary['tensors']} tensors ({merged} LoRA-merged) -> {out_dir}")
    return summary


def export_checkpoint(ckpt_dir: str, out_dir: str, **kw) -> dict:
    """Export an imported checkpoint folder (checkpoint.py layout), side files included."""
    from evla_jax.weights import checkpoint as ck

    cfg = ck.load_config(ckpt_dir)
    state = ck.load_imported(ckpt_dir, cfg)
    stats = None
    if os.path.isfile(os.path.join(ckpt_dir, ck.STATS)):
        import json

        with open(os.path.join(ckpt_dir, ck.STATS)) as f:
            stats = json.load(f)
    tok = os.path.join(ckpt_dir, ck.TOKENIZER)
    return export_hf(out_dir, state, cfg, dataset_statistics=stats, tokenizer=tok if os.path.isfile(tok) else None,
                     hf_extra_dir=os.path.join(ckpt_dir, ck.HF_EXTRA),
                     unused_tensors=os.path.join(ckpt_dir, ck.UNUSED), **kw)


def export_run(run_dir: str, out_dir: str, step: Optional[int] = None, **kw) -> dict:
    """Export a train.py run (its workdir or checkpoints/ folder; default the latest step)."""
    from evla_jax.trained_policy import create_trained_policy

    tp = create_trained_policy(run_dir, step)  # weights only: no optimizer state read
    tok = tp.tokenizer_name
    if tok == "builtin:bytes":
        tok = None  # what a folder without tokenizer.model is read as
    elif isinstance(tok, str) and tok.startswith("builtin:"):
        raise ExportError(
            f"{run_dir} was trained with the tokenizer {tok!r}, which a Hugging Face folder cannot carry "
            f"(it holds a SentencePiece tokenizer.model or none, read as the byte tokenizer): export it "
            f"with `python -m evla_jax.export` (its manifest names the built-in tokenizer) instead")
    elif tok is not None:
        tok = model_file(tok)
        if not os.path.isfile(tok):
            raise ExportError(f"{run_dir} was trained with the tokenizer {tok!r}, which is not here: pass "
                              f"a run whose tokenizer.model exists on this machine")
    return export_hf(out_dir, tp.params, tp.model_config, dataset_statistics=tp.statistics_table or None,
                     tokenizer=tok, step=tp.step, **kw)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m evla_jax.weights.export_hf", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--ckpt", help="an imported checkpoint folder (import_openvla --out)")
    src.add_argument("--run", help="a train.py run folder (its workdir, or workdir/checkpoints)")
    ap.add_argument("--step", type=int, help="--run: which step (default the latest)")
    ap.add_argument("--out", required=True, help="output Hugging Face folder")
    ap.add_argument("--dtype", default="bfloat16", choices=sorted(_NP))
    ap.add_argument("--overwrite", action="store_true")
    a = ap.parse_args(argv)
    atomic.check_replace(a.out, a.overwrite, atomic.has_marker, what="Hugging Face export")  # before reading
    if a.ckpt:
        export_checkpoint(a.ckpt, a.out, dtype=a.dtype, overwrite=a.overwrite)
    else:
        export_run(a.run, a.out, a.step, dtype=a.dtype, overwrite=a.overwrite)
    return 0


if __name__ == "__main__":
    from evla_jax import cli

    cli.run(main, "evla_jax.weights.export_hf")
