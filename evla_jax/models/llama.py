"""The Llama-2 decoder (run bidirectionally, as OpenVLA-OFT does): RMSNorm, rotate-half RoPE,
SwiGLU, optional GQA, layers stacked on axis 0 and scanned (jax.lax.scan, optional remat).

Letters: B batch, S sequence, D width, N query heads, K kv heads, H head dim, V padded vocab.
Numerics: RMSNorm, RoPE, attention logits and softmax in float32; activations and matmul inputs
in the compute dtype; LM-head logits in float32.
The attention is NOT causal: only keys at index >= kv_lengths[b] (right padding) are masked.
This file knows nothing of images, actions or the sequence layout (vla.py builds it).

Parameter layout vs transformers' LlamaForCausalLM (PyTorch -> here), for the importer:
  model.embed_tokens.weight "V D"            -> language_model.embed_tokens "V D"
  model.layers.i.input_layernorm.weight      -> language_model.layers.input_layernorm.scale
  model.layers.i.self_attn.{q,k,v,o}_proj.weight "out in" -> layers.self_attn.{q,k,v,o}_proj.kernel "in out"
  model.layers.i.post_attention_layernorm    -> layers.post_attention_layernorm.scale
  model.layers.i.mlp.{gate,up,down}_proj.weight "out in"   -> layers.mlp.{gate,up,down}_proj.kernel "in out"
  model.norm.weight                          -> language_model.norm.scale
  lm_head.weight "V D"                       -> language_model.lm_head "D V" (transpose)
  scan_layers=True: every layer array is STACKED on a new axis 0 ("L ..."), i.e. kernel "L in out";
  scan_layers=False: layers is an nnx.List, paths layers.<i>.<...> with unstacked arrays.
  HF's q_proj/k_proj weights are already permuted for rotate-half RoPE: copy them unchanged.
Inference layouts (config.fused_projections / weight_quant; built by inference.prepare_inference,
never imported or trained): self_attn.qkv_proj.kernel "in (N+2K)*H" = [q | k | v] along out,
mlp.gate_up_proj.kernel "in 2F" = [gate | up]; with weight_quant, each of these Linears is a
quant.QuantLinear (qweight "out in" 8-bit or int4, w_scale "out", int4 "out G").
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from evla_jax.models import layers
from evla_jax.models.lora import Linear
from evla_jax.models.quant import QuantLinear


def rope_cos_sin(positions, head_dim: int, theta: float):
    """positions "S" -> cos, sin "S H" float32, HF layout: freqs duplicated (concat, not interleave)."""
    inv_freq = 1.0 / (theta ** (jnp.arange(0, head_dim, 2, dtype=jnp.float32) / head_dim))
    freqs = positions.astype(jnp.float32)[:, None] * inv_freq[None, :]
    emb = jnp.concatenate([freqs, freqs], axis=-1)
    return jnp.cos(emb), jnp.sin(emb)


def apply_rope(x, cos, sin):
    """x "B S N H" -> x * cos + rotate_half(x) * sin, in float32, cast back to x.dtype."""
    x32 = x.astype(jnp.float32)
    half = x.shape[-1] // 2
    rot = jnp.concatenate([-x32[..., half:], x32[..., :half]], axis=-1)
    return (x32 * cos[None, :, None, :] + rot * sin[None, :, None, :]).astype(x.dtype)


class LlamaAttention(nnx.Module):
    def __init__(self, cfg, *, lin):  # lin(in, out) -> Linear
        self.n_heads, self.n_kv = cfg.llm_heads, cfg.llm_kv_heads
        self.head_dim = cfg.llm_width // cfg.llm_heads
        self.impl = cfg.attention_impl
        d, hd = cfg.llm_width, self.head_dim
        self.fused = cfg.fused_projections
        if self.fused:  # one matmul for q|k|v (inference layout, see inference.py)
            self.qkv_proj = lin(d, (self.n_heads + 2 * self.n_kv) * hd)
        else:
            self.q_proj = lin(d, self.n_heads * hd)
            self.k_proj = lin(d, self.n_kv * hd)
            self.v_proj = lin(d, self.n_kv * hd)
        self.o_proj = lin(self.n_heads * hd, d)

    def __call__(self, x, cos, sin, kv_lengths):
        b, s, _ = x.shape
        if self.fused:
            nq, nk = self.n_heads * self.head_dim, self.n_kv * self.head_dim
            qkv = self.qkv_proj(x)
            q, k, v = qkv[..., :nq], qkv[..., nq: nq + nk], qkv[..., nq + nk:]
        else:
            q, k, v = self.q_proj(x), self.k_proj(x), self.v_proj(x)
        q = q.reshape(b, s, self.n_heads, self.head_dim)
        k = k.reshape(b, s, self.n_kv, self.head_dim)
        v = v.reshape(b, s, self.n_kv, self.head_dim)
        q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
        y = layers.attention(q, k, v, implementation=self.impl, kv_lengths=kv_lengths)
        return self.o_proj(y.reshape(b, s, self.n_heads * self.head_dim))


class LlamaMLP(nnx.Module):
    def __init__(self, cfg, *, lin):
        self.fused = cfg.fused_projections
        if self.fused:  # one matmul for gate|up (inference layout)
            self.gate_up_proj = lin(cfg.llm_width, 2 * cfg.llm_mlp_dim)
        else:
            self.gate_proj = lin(cfg.llm_width, cfg.llm_mlp_dim)
            self.up_proj = lin(cfg.llm_width, cfg.llm_mlp_dim)
        self.down_proj = lin(cfg.llm_mlp_dim, cfg.llm_width)

    def __call__(self, x):
        if self.fused:
            gu = self.gate_up_proj(x)
            f = gu.shape[-1] // 2
            g, u = gu[..., :f], gu[..., f:]
        else:
            g, u = self.gate_proj(x), self.up_proj(x)
        return self.down_proj(layers.silu(g) * u)


class DecoderLayer(nnx.Module):
    """One layer; with stack=(n,) its arrays hold n layers on axis 0 (call it only under nnx.scan)."""

    def __init__(self, cfg, *, init: layers.ParamInit, stack: tuple = ()):
        def lin(i, o):
            if cfg.weight_quant:
                return QuantLinear(i, o, mode=cfg.weight_quant, dtype=cfg.dtype, stack=stack,
                                   group_size=cfg.quant_group_size)
            return Linear(i, o, init=init, use_bias=False, lora_rank=cfg.lora_rank,
                          lora_alpha=cfg.lora_alpha, dtype=cfg.dtype, param_dtype=cfg.param_dtype,
                          kernel_init="normal", stack=stack)

        norm = dict(init=init, eps=cfg.llm_norm_eps, dtype=cfg.dtype, param_dtype=cfg.param_dtype, stack=stack)
        self.input_layernorm = layers.RMSNorm(cfg.llm_width, **norm)
        self.self_attn = LlamaAttention(cfg, lin=lin)
        self.post_attention_layernorm = layers.RMSNorm(cfg.llm_width, **norm)
        self.mlp = LlamaMLP(cfg, lin=lin)

    def __call__(self, x, cos, sin, kv_lengths):
        x = x + self.self_attn(self.input_layernorm(x), cos, sin, kv_lengths)
        return x + self.mlp(self.post_attention_layernorm(x))


class LlamaModel(nnx.Module):
    """embed_tokens + decoder layers + final norm + lm_head (applied by the caller where needed)."""

    def __init__(self, cfg, *, init: layers.ParamInit):
        pdt = layers.as_dtype(cfg.param_dtype)
        self.dtype = layers.as_dtype(cfg.dtype)
        self.scan_layers, self.remat = cfg.scan_layers, cfg.remat
        self.head_dim, self.theta = cfg.llm_width // cfg.llm_heads, cfg.rope_theta
        V, d = cfg.padded_vocab_size, cfg.llm_width
        self.embed_tokens = nnx.Param(init.normal((V, d), 0.02, pdt))
        if cfg.scan_layers:  # one module whose arrays are stacked "depth ..."
            self.layers = DecoderLayer(cfg, init=init, stack=(cfg.llm_depth,))
        else:
            self.layers = nnx.List([DecoderLayer(cfg, init=init) for _ in range(cfg.llm_depth)])
        self.norm = layers.RMSNorm(d, init=init, eps=cfg.llm_norm_eps, dtype=cfg.dtype, param_dtype=cfg.param_dtype)
        self.lm_head = nnx.Param(init.normal((d, V), 0.02, pdt))

    def embed(self, tokens):
        """tokens "B L" int -> "B L D" in the compute dtype."""
        return jnp.take(self.embed_tokens[...], tokens, axis=0).astype(self.dtype)

    def decode(self, x, kv_lengths, return_layers: bool = False):
        """x "B S D" -> (normed final states "B S D", per-layer outputs "L B S D" or None)."""
        cos, sin = rope_cos_sin(jnp.arange(x.shape[1]), self.head_dim, self.theta)

        def body(layer, h):
            h = layer(h, cos, sin, kv_lengths)
            return h, (h if return_layers else None)

        if self.scan_layers:
            # Plain jax.lax.scan over the stacked layer state (merged per step): unlike nnx.scan it
            # composes with jax.grad/jax.jit applied to a model merged inside them (the train step).
            gdef, stacked = nnx.split(self.layers)

            def scan_body(h, st):
                return body(nnx.merge(gdef, st), h)

            if self.remat:
                scan_body = jax.checkpoint(scan_body)
            x, per_layer = jax.lax.scan(scan_body, x, stacked)
        else:
            outs = []
            for layer in self.layers:
                if self.remat:  # as above: checkpoint a pure function of the layer's state
                    gdef, st = nnx.split(layer)
                    x, y = jax.checkpoint(lambda st, h, gdef=gdef: body(nnx.merge(gdef, st), h))(st, x)
                else:
                    x, y = body(layer, x)
                outs.append(y)
            per_layer = jnp.stack(outs) if return_layers else None
        return self.norm(x), per_layer

    def logits(self, h):
        """h "B T D" -> "B T V" float32 (bf16 inputs, float32 accumulation and output)."""
        w = self.lm_head[...].astype(self.dtype)
        return jnp.einsum("btd,dv->btv", h.astype(self.dtype), w, preferred_element_type=jnp.float32)
