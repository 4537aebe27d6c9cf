"""The continuous action head of OpenVLA-OFT (L1 regression MLP-ResNet).

  input: the K*D shifted hidden states "B K*D d" -> grouped per chunk step "B K D*d"
  LayerNorm -> Linear(D*d -> h) -> ReLU -> blocks x: x + ReLU(Linear(LayerNorm(x)))
  -> LayerNorm -> Linear(h -> D)                                       -> "B K D" float32

Trained in full (no LoRA), parameters float32, matmuls in the compute dtype, norms float32,
LayerNorm eps 1e-5 (PyTorch default, set explicitly). The discrete head is the LM head itself
(llama.py). Names vs OFT (action_head.model.*): layer_norm1, fc1, mlp_resnet_blocks.i.ffn.0 (LN)
-> mlp_resnet_blocks[i].norm, ffn.1 (Linear) -> mlp_resnet_blocks[i].fc, layer_norm2, fc2;
kernels are the transposes of PyTorch's weights. WaypointHead and ObjectPositionHead: training-only
auxiliary heads (no policy output reads them).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from evla_jax.models import layers
from evla_jax.models.lora import Linear


class MLPResNetBlock(nnx.Module):
    def __init__(self, dim: int, *, eps, dtype, init: layers.ParamInit):
        self.norm = layers.LayerNorm(dim, init=init, eps=eps, dtype=dtype, param_dtype="float32")
        self.fc = Linear(dim, dim, init=init, dtype=dtype, param_dtype="float32", kernel_init="torch")

    def __call__(self, x):
        return x + layers.relu(self.fc(self.norm(x)))


class L1RegressionActionHead(nnx.Module):
    def __init__(self, cfg, *, init: layers.ParamInit):
        d_in, h, eps, dt = cfg.action_dim * cfg.llm_width, cfg.head_dim_hidden, cfg.head_norm_eps, cfg.dtype
        lin = dict(init=init, dtype=dt, param_dtype="float32", kernel_init="torch")
        self.chunk_len, self.action_dim = cfg.chunk_len, cfg.action_dim
        self.layer_norm1 = layers.LayerNorm(d_in, init=init, eps=eps, dtype=dt, param_dtype="float32")
        self.fc1 = Linear(d_in, h, **lin)
        self.mlp_resnet_blocks = nnx.List(
            [MLPResNetBlock(h, eps=eps, dtype=dt, init=init) for _ in range(cfg.head_num_blocks)]
        )
        self.layer_norm2 = layers.LayerNorm(h, init=init, eps=eps, dtype=dt, param_dtype="float32")
        self.fc2 = Linear(h, cfg.action_dim, **lin)

    def __call__(self, hidden):
        """hidden "B K*D d" (slot order: step-major, dim-minor) -> actions "B K D" float32."""
        b = hidden.shape[0]
        x = hidden.reshape(b, self.chunk_len, -1)
        x = layers.relu(self.fc1(self.layer_norm1(x)))
        for block in self.mlp_resnet_blocks:
            x = block(x)
        return self.fc2(self.layer_norm2(x)).astype(jnp.float32)


class WaypointHead(nnx.Module):
    """Training-only auxiliary head (cfg.waypoint_head): the mean of the K*D action slots' states ->
    LayerNorm -> Linear(d -> 3), the next gripper waypoint relative to the gripper ("B 3" float32,
    normalized proprio units). Not part of OFT; policies ignore it."""

    def __init__(self, cfg, *, init: layers.ParamInit):
        self.norm = layers.LayerNorm(cfg.llm_width, init=init, eps=cfg.head_norm_eps, dtype=cfg.dtype,
                                     param_dtype="float32")
        self.fc = Linear(cfg.llm_width, 3, init=init, dtype=cfg.dtype, param_dtype="float32", kernel_init="torch")

    def __call__(self, hidden):
        """hidden "B K*D d" -> "B 3" float32."""
        return self.fc(self.norm(jnp.mean(hidden.astype(jnp.float32), axis=1).astype(hidden.dtype))).astype(jnp.float32)


class ObjectPositionHead(nnx.Module):
    """Training-only auxiliary head (cfg.object_head = 3 or 6, issue 39): the projector's image tokens
    "B N d" (the camera's patches as the decoder receives them, before the proprio token joins) ->
    LayerNorm -> attention pooling with one learned query (softmax over the N patches of
    LN(x) . q / sqrt(d)) -> Linear(d -> d) -> ReLU -> Linear(d -> out): the manipulated object's
    position (and its target), dataset-normalized ("B out" float32). It reads only image tokens, so
    its gradient reaches the vision towers and the projector and nothing it predicts can come from
    the proprio token or the instruction. Not part of OFT; policies ignore it."""

    def __init__(self, cfg, *, init: layers.ParamInit):
        out, d = int(cfg.object_head), cfg.llm_width
        if out not in (3, 6):
            raise ValueError(f"object_head={out}: use 0 (no head), 3 (the object's position) or 6 (+ its target)")
        lin = dict(init=init, dtype=cfg.dtype, param_dtype="float32", kernel_init="torch")
        self.norm = layers.LayerNorm(d, init=init, eps=cfg.head_norm_eps, dtype=cfg.dtype, param_dtype="float32")
        self.query = nnx.Param(init.normal((d,), d ** -0.5, jnp.float32))
        self.fc1 = Linear(d, d, **lin)
        self.fc2 = Linear(d, out, **lin)

    def __call__(self, tokens):
        """tokens "B N d" -> "B out" float32."""
        x = self.norm(tokens)
        scores = jnp.einsum("bnd,d->bn", x.astype(jnp.float32), self.query[...]) / jnp.sqrt(x.shape[-1])
        pooled = jnp.einsum("bn,bnd->bd", jax.nn.softmax(scores, axis=-1), x.astype(jnp.float32))
        return self.fc2(layers.relu(self.fc1(pooled.astype(x.dtype)))).astype(jnp.float32)
