"""One ViT tower, covering DINOv2 ViT-L/14-reg4 and SigLIP So400m/14 (timm semantics).

    tokens = [cls?] + [reg x R] + (patch_embed(x) + pos_embed)      # no_embed_class layout
    block:   x = x + ls1(attn(norm1(x)));  [FiLM];  x = x + ls2(mlp(norm2(x)))
    output:  state after blocks[feature_block] (default -2), prefix tokens dropped, NO final norm.

Blocks after the feature block are built (they exist in the checkpoints and count in the
parameter totals) but never run. The input must already be normalized for this tower
(vision.py does it). Must not know about the LLM beyond the optional FiLM embedding width.

Parameter layout vs timm (PyTorch -> here), for the importer:
  patch_embed.proj.weight "D C p p"   -> patch_embed.kernel "p p C D"   (permute 2,3,1,0)
  patch_embed.proj.bias               -> patch_embed.bias
  cls_token "1 1 D", reg_token "1 R D" -> same names and shapes
  pos_embed "1 N D"                   -> pos_embed "1 N D", PATCHES ONLY. timm's DINOv2-reg
      conversion folds the cls position into cls_token and keeps pos_embed[:, 1:]
      (no_embed_class=True); OpenVLA builds timm with img_size=224, so its checkpoint already
      stores the 16x16 grid (1, 256, D). SigLIP has no cls token: (1, 256, 1152).
  blocks.i.norm1/norm2.{weight,bias}  -> blocks[i].norm1/norm2.{scale,bias}
  blocks.i.attn.qkv / attn.proj / mlp.fc1 / mlp.fc2 .weight "out in" -> .kernel "in out" (transpose)
  blocks.i.ls1.gamma (OpenVLA HF: ls1.scale_factor) -> blocks[i].ls1.gamma
  FiLM (OFT): blocks.i.scale / blocks.i.shift  -> blocks[i].film_scale / film_shift
  Not built (unused by the VLA): final `norm`, SigLIP's MAP head `attn_pool`.
Activation: timm's vit_so400m_patch14_siglip_224 (timm 0.9.x and 1.0.x) sets no act_layer, so it
uses nn.GELU (exact erf); OpenVLA passes no override. big_vision / HF SigLIP use the tanh GELU:
choose it with ViTConfig.mlp_act="gelu_tanh" when importing non-timm weights.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp
from flax import nnx

from evla_jax.models import layers
from evla_jax.models.lora import Linear

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
SIGLIP_MEAN = (0.5, 0.5, 0.5)
SIGLIP_STD = (0.5, 0.5, 0.5)

# size name -> (width, depth, heads, mlp_dim). "mu*"/"small*" are this project's scratch sizes.
VIT_SIZES = {
    "mu": (32, 3, 2, 64),
    "mu-so": (48, 3, 2, 96),
    "mini": (96, 3, 2, 192),  # the CPU default's towers: cheap beside its decoder (configs/sim.py)
    "small": (256, 6, 4, 1024),
    "small-so": (288, 6, 4, 1072),
    "Ti": (192, 12, 3, 768),
    "S": (384, 12, 6, 1536),
    "B": (768, 12, 12, 3072),
    "L": (1024, 24, 16, 4096),
    "So400m": (1152, 27, 16, 4304),  # timm: mlp_ratio 3.7362 -> int(1152 * 3.7362) = 4304
}


@dataclasses.dataclass(frozen=True)
class ViTConfig:
    """One ViT tower (timm VisionTransformer semantics, pre-norm blocks, qkv bias)."""

    variant: str
    width: int
    depth: int
    num_heads: int
    mlp_dim: int
    patch_size: int
    num_registers: int = 0
    class_token: bool = False
    layer_scale_init: float | None = None  # None: no LayerScale (SigLIP); DINOv2: 1e-5
    mlp_act: str = "gelu"  # exact erf GELU for both towers in timm (see vit.py docstring)
    norm_eps: float = 1e-6
    pixel_mean: tuple = IMAGENET_MEAN
    pixel_std: tuple = IMAGENET_STD
    feature_block: int = -2  # python index into blocks: -2 = output of the second-to-last block

    @property
    def num_prefix_tokens(self) -> int:
        return int(self.class_token) + self.num_registers

    @property
    def feature_block_index(self) -> int:
        return self.feature_block % self.depth


def _decode_variant(variant: str):
    try:
        size, patch = variant.split("/")
        width, depth, heads, mlp = VIT_SIZES[size]
        return dict(width=width, depth=depth, num_heads=heads, mlp_dim=mlp, patch_size=int(patch))
    except (ValueError, KeyError):
        raise ValueError(
            f"bad ViT variant {variant!r}; use '<size>/<patch>' with size in {sorted(VIT_SIZES)}"
        ) from None


def dinov2_config(variant: str = "L/14", **overrides) -> ViTConfig:
    """DINOv2 with 4 registers (timm vit_*_patch14_reg4_dinov2): cls + 4 reg tokens, LayerScale."""
    kw = dict(variant=variant, **_decode_variant(variant), num_registers=4, class_token=True,
              layer_scale_init=1e-5, pixel_mean=IMAGENET_MEAN, pixel_std=IMAGENET_STD)
    kw.update(overrides)
    return ViTConfig(**kw)


def siglip_config(variant: str = "So400m/14", **overrides) -> ViTConfig:
    """SigLIP image tower as timm builds it (vit_so400m_patch14_siglip_224): no prefix tokens."""
    kw = dict(variant=variant, **_decode_variant(variant), num_registers=0, class_token=False,
              layer_scale_init=None, pixel_mean=SIGLIP_MEAN, pixel_std=SIGLIP_STD)
    kw.update(overrides)
    return ViTConfig(**kw)



class PatchEmbed(nnx.Module):
    def __init__(self, cfg: ViTConfig, *, dtype, param_dtype, init: layers.ParamInit):
        p, pdt = cfg.patch_size, layers.as_dtype(param_dtype)
        self.patch = p
        self.dtype = layers.as_dtype(dtype)
        self.kernel = nnx.Param(init.normal((p, p, 3, cfg.width), 0.02, pdt))
        self.bias = nnx.Param(init.zeros((cfg.width,), pdt))

    def __call__(self, x):  # "B H W 3" -> "B N D" (row-major grid, as conv + flatten in timm)
        b, h, w, c = x.shape
        p = self.patch
        x = x.reshape(b, h // p, p, w // p, p, c).transpose(0, 1, 3, 2, 4, 5)
        x = x.reshape(b, (h // p) * (w // p), p, p, c).astype(self.dtype)
        y = jnp.einsum("bnpqc,pqcd->bnd", x, self.kernel[...].astype(self.dtype))
        return y + self.bias[...].astype(self.dtype)


class LayerScale(nnx.Module):
    def __init__(self, dim: int, value: float, *, init: layers.ParamInit, param_dtype):
        self.gamma = nnx.Param(init.full((dim,), value, layers.as_dtype(param_dtype)))

    def __call__(self, x):
        return x * self.gamma[...].astype(x.dtype)


class Attention(nnx.Module):
    def __init__(self, cfg: ViTConfig, *, impl, lin):
        self.num_heads = cfg.num_heads
        self.impl = impl
        self.qkv = lin(cfg.width, 3 * cfg.width)
        self.proj = lin(cfg.width, cfg.width)

    def __call__(self, x):
        b, t, d = x.shape
        qkv = self.qkv(x).reshape(b, t, 3, self.num_heads, d // self.num_heads)  # timm order
        y = layers.attention(qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2], implementation=self.impl)
        return self.proj(y.reshape(b, t, d))


class Mlp(nnx.Module):
    def __init__(self, cfg: ViTConfig, *, lin):
        self.fc1 = lin(cfg.width, cfg.mlp_dim)
        self.fc2 = lin(cfg.mlp_dim, cfg.width)
        self.act = layers.activation(cfg.mlp_act)

    def __call__(self, x):
        return self.fc2(self.act(self.fc1(x)))


class Block(nnx.Module):
    def __init__(self, cfg: ViTConfig, *, film_dim: int | None, impl, lin, dtype, param_dtype, init):
        ln = dict(init=init, eps=cfg.norm_eps, dtype=dtype, param_dtype=param_dtype)
        self.norm1 = layers.LayerNorm(cfg.width, **ln)
        self.attn = Attention(cfg, impl=impl, lin=lin)
        self.norm2 = layers.LayerNorm(cfg.width, **ln)
        self.mlp = Mlp(cfg, lin=lin)
        if cfg.layer_scale_init is not None:
            self.ls1 = LayerScale(cfg.width, cfg.layer_scale_init, init=init, param_dtype=param_dtype)
            self.ls2 = LayerScale(cfg.width, cfg.layer_scale_init, init=init, param_dtype=param_dtype)
        else:
            self.ls1 = self.ls2 = None
        if film_dim:
            # FiLM projections are new, fully-trained, float32 and zero-initialised so that FiLM
            # starts as the identity (OFT uses PyTorch's default init; zero is the exact identity).
            film = dict(init=init, dtype=dtype, param_dtype="float32", kernel_init="zeros")
            self.film_scale = Linear(film_dim, cfg.width, **film)
            self.film_shift = Linear(film_dim, cfg.width, **film)
        else:
            self.film_scale = self.film_shift = None

    def __call__(self, x, lang=None):
        y = self.attn(self.norm1(x))
        x = x + (self.ls1(y) if self.ls1 is not None else y)
        if self.film_scale is not None and lang is not None:
            gamma = self.film_scale(lang)[:, None, :]
            beta = self.film_shift(lang)[:, None, :]
            x = x * (1 + gamma) + beta
        y = self.mlp(self.norm2(x))
        return x + (self.ls2(y) if self.ls2 is not None else y)


class ViT(nnx.Module):
    def __init__(self, cfg: ViTConfig, image_size: int, *, init: layers.ParamInit, dtype="float32",
                 param_dtype="float32", lora_rank=0, lora_alpha=1.0, attention_impl=None,
                 film_dim: int | None = None, remat: bool = False):
        pdt = layers.as_dtype(param_dtype)
        self.cfg = cfg
        self.dtype = layers.as_dtype(dtype)
        self.remat = remat
        n = (image_size // cfg.patch_size) ** 2

        def lin(i, o):
            return Linear(i, o, init=init, lora_rank=lora_rank, lora_alpha=lora_alpha, dtype=dtype,
                          param_dtype=param_dtype, kernel_init="normal")

        self.patch_embed = PatchEmbed(cfg, dtype=dtype, param_dtype=param_dtype, init=init)
        self.cls_token = nnx.Param(init.full((1, 1, cfg.width), 1e-6, pdt)) if cfg.class_token else None
        self.reg_token = (nnx.Param(init.full((1, cfg.num_registers, cfg.width), 1e-6, pdt))
                          if cfg.num_registers else None)
        self.pos_embed = nnx.Param(init.normal((1, n, cfg.width), 0.02, pdt))
        self.blocks = nnx.List([
            Block(cfg, film_dim=film_dim, impl=attention_impl, lin=lin, dtype=dtype,
                  param_dtype=param_dtype, init=init)
            for _ in range(cfg.depth)
        ])

    def __call__(self, x, lang=None, return_all: bool = False):
        """x "B H W 3" normalized float -> features "B N D" (and per-block states if return_all)."""
        b = x.shape[0]
        h = self.patch_embed(x) + self.pos_embed[...].astype(self.dtype)
        prefix = []
        if self.cls_token is not None:
            prefix.append(jnp.broadcast_to(self.cls_token[...].astype(self.dtype), (b, 1, h.shape[-1])))
        if self.reg_token is not None:
            r = self.reg_token[...].astype(self.dtype)
            prefix.append(jnp.broadcast_to(r, (b,) + r.shape[1:]))
        h = jnp.concatenate(prefix + [h], axis=1) if prefix else h

        def call(blk, y, l):
            if not self.remat:
                return blk(y, l)
            # jax.checkpoint over the split block: blocks never mutate state, and this composes with
            # a model merged inside jax.grad (train and frozen states at different trace levels).
            gdef, st = nnx.split(blk)
            return jax.checkpoint(lambda st, y, l: nnx.merge(gdef, st)(y, l))(st, y, l)

        states = []
        for blk in self.blocks[: self.cfg.feature_block_index + 1]:
            h = call(blk, h, lang)
            if return_all:
                states.append(h)
        feats = h[:, self.cfg.num_prefix_tokens:]
        return (feats, states) if return_all else feats
