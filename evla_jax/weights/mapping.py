"""The tensor mapping table: OpenVLA / OpenVLA-OFT PyTorch names <-> our parameter paths.

One row per tensor family: (PyTorch name template, our path template, transform). `{t}` is a
tower (featurizer = DINOv2, fused_featurizer = SigLIP), `{i}` a block / layer index.
Transforms (PyTorch layout -> ours; the reverse is exact):
  copy    same array                                    (norm scales/biases, tokens, embeddings)
  linear  "out in" -> "in out" (transpose)              (every nn.Linear weight, the LM head)
  conv    "D C p q" -> "p q C D" (permute 2,3,1,0)      (the patch embedding)
No head splits are needed: our attention projections keep the fused/flat layout of timm (qkv
"D 3D", head order [q|k|v] x heads x head_dim) and of transformers' Llama (q/k already permuted
for rotate-half RoPE by HF's Llama conversion), so they copy through a transpose.

Names on the PyTorch side are OpenVLA's HF names (`vision_backbone.*`, `projector.*`,
`language_model.*`) and OFT's component checkpoints given a prefix (`action_head.model.*`,
`proprio_projector.*`). LayerScale is `ls1.scale_factor` in OpenVLA's HF files (timm: `ls1.gamma`;
the reader accepts both). Tensors OpenVLA stores but the VLA never runs (final ViT norms,
SigLIP's attention-pool head) are listed in DROPPED: consumed explicitly, never silently.

`plan(target, cfg)` expands the table for one model and checks coverage both ways: a parameter of
the model that no row fills, or a row that names no parameter, raises MappingError. Layers stacked
by nnx.scan get `index` = the layer, into axis 0. This file only maps names and layouts.
"""

from __future__ import annotations

import re
from typing import Iterable, NamedTuple, Optional

import numpy as np

COPY, LINEAR, CONV = "copy", "linear", "conv"


class MappingError(ValueError):
    pass


# ---------------------------------------------------------------- the table
# (PyTorch name under vision_backbone.{t}., our path under vision_backbone.{t}., transform)
TOWER = (
    ("patch_embed.proj.weight", "patch_embed.kernel", CONV),
    ("patch_embed.proj.bias", "patch_embed.bias", COPY),
    ("cls_token", "cls_token", COPY),
    ("reg_token", "reg_token", COPY),
    ("pos_embed", "pos_embed", COPY),  # patches only (timm no_embed_class / SigLIP: no cls position)
    ("blocks.{i}.norm1.weight", "blocks.{i}.norm1.scale", COPY),
    ("blocks.{i}.norm1.bias", "blocks.{i}.norm1.bias", COPY),
    ("blocks.{i}.attn.qkv.weight", "blocks.{i}.attn.qkv.kernel", LINEAR),
    ("blocks.{i}.attn.qkv.bias", "blocks.{i}.attn.qkv.bias", COPY),
    ("blocks.{i}.attn.proj.weight", "blocks.{i}.attn.proj.kernel", LINEAR),
    ("blocks.{i}.attn.proj.bias", "blocks.{i}.attn.proj.bias", COPY),
    ("blocks.{i}.ls1.scale_factor", "blocks.{i}.ls1.gamma", COPY),
    ("blocks.{i}.norm2.weight", "blocks.{i}.norm2.scale", COPY),
    ("blocks.{i}.norm2.bias", "blocks.{i}.norm2.bias", COPY),
    ("blocks.{i}.mlp.fc1.weight", "blocks.{i}.mlp.fc1.kernel", LINEAR),
    ("blocks.{i}.mlp.fc1.bias", "blocks.{i}.mlp.fc1.bias", COPY),
    ("blocks.{i}.mlp.fc2.weight", "blocks.{i}.mlp.fc2.kernel", LINEAR),
    ("blocks.{i}.mlp.fc2.bias", "blocks.{i}.mlp.fc2.bias", COPY),
    ("blocks.{i}.ls2.scale_factor", "blocks.{i}.ls2.gamma", COPY),
)
PROJECTOR = tuple(
    (f"projector.fc{n}.{w}", f"projector.fc{n}.{o}", k)
    for n in (1, 2, 3) for w, o, k in (("weight", "kernel", LINEAR), ("bias", "bias", COPY))
)
LLAMA = (
    ("language_model.model.embed_tokens.weight", "language_model.embed_tokens", COPY),
    ("language_model.model.layers.{i}.input_layernorm.weight", "language_model.layers.{i}.input_layernorm.scale", COPY),
    ("language_model.model.layers.{i}.self_attn.q_proj.weight", "language_model.layers.{i}.self_attn.q_proj.kernel", LINEAR),
    ("language_model.model.layers.{i}.self_attn.k_proj.weight", "language_model.layers.{i}.self_attn.k_proj.kernel", LINEAR),
    ("language_model.model.layers.{i}.self_attn.v_proj.weight", "language_model.layers.{i}.self_attn.v_proj.kernel", LINEAR),
    ("language_model.model.layers.{i}.self_attn.o_proj.weight", "language_model.layers.{i}.self_attn.o_proj.kernel", LINEAR),
    ("language_model.model.layers.{i}.post_attention_layernorm.weight", "language_model.layers.{i}.post_attention_layernorm.scale", COPY),
    ("language_model.model.layers.{i}.mlp.gate_proj.weight", "language_model.layers.{i}.mlp.gate_proj.kernel", LINEAR),
    ("language_model.model.layers.{i}.mlp.up_proj.weight", "language_model.layers.{i}.mlp.up_proj.kernel", LINEAR),
    ("language_model.model.layers.{i}.mlp.down_proj.weight", "language_model.layers.{i}.mlp.down_proj.kernel", LINEAR),
    ("language_model.model.norm.weight", "language_model.norm.scale", COPY),
    ("language_model.lm_head.weight", "language_model.lm_head", LINEAR),
)
ACTION_HEAD = (  # OFT action_head--*.pt keys "model.*", given the prefix "action_head."
    ("action_head.model.layer_norm1.weight", "action_head.layer_norm1.scale", COPY),
    ("action_head.model.layer_norm1.bias", "action_head.layer_norm1.bias", COPY),
    ("action_head.model.fc1.weight", "action_head.fc1.kernel", LINEAR),
    ("action_head.model.fc1.bias", "action_head.fc1.bias", COPY),
    ("action_head.model.mlp_resnet_blocks.{i}.ffn.0.weight", "action_head.mlp_resnet_blocks.{i}.norm.scale", COPY),
    ("action_head.model.mlp_resnet_blocks.{i}.ffn.0.bias", "action_head.mlp_resnet_blocks.{i}.norm.bias", COPY),
    ("action_head.model.mlp_resnet_blocks.{i}.ffn.1.weight", "action_head.mlp_resnet_blocks.{i}.fc.kernel", LINEAR),
    ("action_head.model.mlp_resnet_blocks.{i}.ffn.1.bias", "action_head.mlp_resnet_blocks.{i}.fc.bias", COPY),
    ("action_head.model.layer_norm2.weight", "action_head.layer_norm2.scale", COPY),
    ("action_head.model.layer_norm2.bias", "action_head.layer_norm2.bias", COPY),
    ("action_head.model.fc2.weight", "action_head.fc2.kernel", LINEAR),
    ("action_head.model.fc2.bias", "action_head.fc2.bias", COPY),
)
PROPRIO = tuple(  # OFT proprio_projector--*.pt keys "fc1.*", "fc2.*", given the prefix "proprio_projector."
    (f"proprio_projector.fc{n}.{w}", f"proprio_projector.fc{n}.{o}", k)
    for n in (1, 2) for w, o, k in (("weight", "kernel", LINEAR), ("bias", "bias", COPY))
)
TOWERS = ("featurizer", "fused_featurizer")

# Stored by OpenVLA, never run by the VLA (features come from the second-to-last block, no final
# norm, no pooling): consumed explicitly on import, carried back on export when available.
DROPPED = (
    r"vision_backbone\.(featurizer|fused_featurizer)\.norm\.(weight|bias)",
    r"vision_backbone\.(featurizer|fused_featurizer)\.fc_norm\.(weight|bias)",
    r"vision_backbone\.(featurizer|fused_featurizer)\.attn_pool\..+",
    r"language_model\.model\.(layers\.\d+\.self_attn\.)?rotary_emb\.inv_freq",
)
_DROPPED = [re.compile(p) for p in DROPPED]


def is_dropped(name: str) -> bool:
    return any(p.fullmatch(name) for p in _DROPPED)


# ---------------------------------------------------------------- transforms
def to_ours(kind: str, x: np.ndarray) -> np.ndarray:
    if kind == COPY:
        return x
    if kind == LINEAR:
        return x.T
    if kind == CONV:
        return x.transpose(2, 3, 1, 0)
    raise MappingError(f"unknown transform {kind!r}")


def to_torch(kind: str, x: np.ndarray) -> np.ndarray:
    if kind == COPY:
        return x
    if kind == LINEAR:
        return x.T
    if kind == CONV:
        return x.transpose(3, 2, 0, 1)
    raise MappingError(f"unknown transform {kind!r}")


def torch_shape(kind: str, ours: tuple) -> tuple:
    if kind == COPY:
        return tuple(ours)
    if kind == LINEAR:
        return tuple(ours[::-1])
    if kind == CONV:
        p, q, c, d = ours
        return (d, c, p, q)
    raise MappingError(f"unknown transform {kind!r}")


# ---------------------------------------------------------------- expansion
class Entry(NamedTuple):
    torch: str  # PyTorch (OpenVLA HF) name
    path: tuple  # our parameter path in the target tree (stacked arrays: without the layer index)
    index: Optional[int]  # layer index into axis 0 of a stacked array, or None
    kind: str
    shape: tuple  # our shape of this one tensor (one layer's slice when stacked)


def _path(s: str) -> tuple:
    return tuple(int(p) if p.isdigit() else p for p in s.split("."))


def path_name(path: tuple) -> str:
    return ".".join(str(p) for p in path)


def _rows(cfg) -> Iterable[tuple[str, str, str, Optional[int], bool]]:
    """(torch, ours, kind, layer index, is_llm_layer) for every tensor of the model family."""
    depth = {"featurizer": cfg.dino.depth, "fused_featurizer": cfg.siglip.depth}
    for t in TOWERS:
        for tn, on, kind in TOWER:
            tn, on = f"vision_backbone.{t}.{tn}", f"vision_backbone.{t}.{on}"
            for i in (range(depth[t]) if "{i}" in tn else [None]):
                yield tn.format(i=i), on.format(i=i), kind, None, False
    for tn, on, kind in PROJECTOR:
        yield tn, on, kind, None, False
    for tn, on, kind in LLAMA:
        for i in (range(cfg.llm_depth) if "{i}" in tn else [None]):
            yield tn.format(i=i), on.format(i=i), kind, i, i is not None
    for tn, on, kind in ACTION_HEAD:
        for i in (range(cfg.head_num_blocks) if "{i}" in tn else [None]):
            yield tn.format(i=i), on.format(i=i), kind, None, False
    for tn, on, kind in PROPRIO:
        yield tn, on, kind, None, False


def plan(target: dict, cfg) -> list[Entry]:
    """Expand the table against `target` {our path tuple: shape} (the model's nnx.Param leaves).

    Optional parts (cls/reg tokens, LayerScale, action head, proprio projector) are expanded only
    where the target has them. Raises MappingError listing every parameter no row fills.
    """
    target = {tuple(p): tuple(s) for p, s in target.items()}
    stacked = ("language_model", "layers", "input_layernorm", "scale") in target
    entries, covered = [], set()
    for tn, on, kind, layer, is_llm in _rows(cfg):
        path = _path(on)
        index = None
        if is_llm and stacked:
            path = path[:2] + path[3:]  # drop the layer index: "language_model.layers.<...>"
            index = layer
        if path not in target:
            continue
        shape = target[path][1:] if index is not None else target[path]
        entries.append(Entry(tn, path, index, kind, shape))
        covered.add(path)
    film = [p for p in target if any(str(x).startswith("film_") for x in p)]
    if film:
        raise MappingError(f"FiLM parameters ({path_name(film[0])}, ...) have no mapping: importing/exporting "
                           f"FiLM models is not supported")
    if ("action_slot_embeddings",) in target:
        raise MappingError("the model has learned action-slot embeddings (model.slot_embeddings=True), which "
                           "OpenVLA / OFT checkpoints do not hold: such a policy exports with export.py "
                           "(jax.export), not to the Hugging Face layout")
    missing = sorted(path_name(p) for p in target if p not in covered)
    if missing:
        raise MappingError(f"{len(missing)} model parameters have no row in the mapping table "
                           f"(evla_jax/weights/mapping.py): {missing[:12]}")
    if stacked:
        for p, s in target.items():
            if p[:2] == ("language_model", "layers"):
                n = sum(1 for e in entries if e.path == p)
                if s[0] != cfg.llm_depth or n != cfg.llm_depth:
                    raise MappingError(f"stacked {path_name(p)} has {s[0]} layers, {n} rows, config depth {cfg.llm_depth}")
    return entries


def check_source(entries: list[Entry], source_keys: Iterable[str], optional_prefixes=()) -> tuple[list, list]:
    """(missing torch names, unmapped source names); optional_prefixes may be absent from the source."""
    want = {e.torch for e in entries}
    have = set(source_keys)
    missing = sorted(k for k in want - have if not k.startswith(tuple(optional_prefixes)))
    unmapped = sorted(k for k in have - want if not is_dropped(k))
    return missing, unmapped
