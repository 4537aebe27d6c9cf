"""The linear layer used everywhere in the model (except the LM head), with optional LoRA.

    y = x @ kernel + bias + (x @ lora_a @ lora_b) * (alpha / rank)

  kernel "in out"   (param_dtype; the TRANSPOSE of PyTorch's nn.Linear.weight "out in")
  bias   "out"
  lora_a "in r"     float32, N(0, 1/r)  (peft's init_lora_weights="gaussian"; = lora_A.weight.T)
  lora_b "r out"    float32, zeros      (so LoRA at init equals the base model; = lora_B.weight.T)

Scanned (stacked) layers carry a leading layer axis on all four arrays.
Also here: `trainable_filter(config)` (what the optimizer updates) and `merge_lora(state, scale)`
(fold the adapters into the kernels; the result loads into the same config with lora_rank=0).
This file knows nothing of the VLA's layout beyond the names of the fully-trained parts.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import nnx

from evla_jax.models import layers

# Parts that are trained in full even when LoRA is on (new modules, not in the pretrained VLM).
FULLY_TRAINED = ("action_head", "proprio_projector", "film_scale", "film_shift", "action_slot_embeddings",
                 "waypoint_head", "object_head")


class Linear(nnx.Module):
    """kernel_init: "normal" (std 0.02, timm / HF Llama), "torch" (nn.Linear default) or "zeros".
    `stack` adds leading axes to every array (layers scanned by nnx.scan)."""

    def __init__(
        self,
        in_features: int,
        out_features: int,
        *,
        init: layers.ParamInit,
        use_bias: bool = True,
        lora_rank: int = 0,
        lora_alpha: float = 1.0,
        dtype="float32",
        param_dtype="float32",
        kernel_init: str = "normal",
        stack: tuple = (),
    ):
        pdt = layers.as_dtype(param_dtype)
        self.dtype = layers.as_dtype(dtype)
        shape = stack + (in_features, out_features)
        if kernel_init == "normal":
            kernel = init.normal(shape, 0.02, pdt)
        elif kernel_init == "torch":
            kernel = init.torch_linear(shape, pdt)
        elif kernel_init == "zeros":
            kernel = init.zeros(shape, pdt)
        else:
            raise ValueError(f"kernel_init={kernel_init!r}; use 'normal', 'torch' or 'zeros'")
        self.kernel = nnx.Param(kernel)
        if use_bias and kernel_init == "torch":  # PyTorch draws the bias like the kernel
            self.bias = nnx.Param(init.uniform(stack + (out_features,), 1.0 / float(in_features) ** 0.5, pdt))
        elif use_bias:
            self.bias = nnx.Param(init.zeros(stack + (out_features,), pdt))
        else:
            self.bias = None
        self.lora_rank = int(lora_rank)
        if lora_rank > 0:
            self.lora_a = nnx.LoRAParam(init.normal(stack + (in_features, lora_rank), 1.0 / lora_rank, jnp.float32))
            self.lora_b = nnx.LoRAParam(init.zeros(stack + (lora_rank, out_features), jnp.float32))
            self.lora_scale = float(lora_alpha) / float(lora_rank)
        else:
            self.lora_a = None
            self.lora_b = None
            self.lora_scale = 0.0

    def __call__(self, x):
        x = x.astype(self.dtype)
        y = jnp.einsum("...i,io->...o", x, self.kernel[...].astype(self.dtype))
        if self.lora_a is not None:
            z = jnp.einsum("...i,ir->...r", x, self.lora_a[...].astype(self.dtype))
            z = jnp.einsum("...r,ro->...o", z, self.lora_b[...].astype(self.dtype))
            y = y + z * jnp.asarray(self.lora_scale, self.dtype)
        if self.bias is not None:
            y = y + self.bias[...].astype(self.dtype)
        return y


def trainable_filter(config) -> nnx.filterlib.Filter:
    """The nnx filter of the parameters the optimizer updates.

    lora_rank > 0: LoRA matrices + the fully-trained new parts (action head, proprio projector,
    FiLM projections). lora_rank == 0: every nnx.Param (full fine-tuning / training from scratch).
    """
    if config.lora_rank == 0:
        return nnx.Param
    full = nnx.All(nnx.Param, nnx.Any(*[nnx.PathContains(k) for k in FULLY_TRAINED]))
    return nnx.Any(nnx.LoRAParam, full)


def merge_lora(state: nnx.State, scale: float) -> nnx.State:
    """Fold every adapter into its kernel: kernel += (lora_a @ lora_b) * scale; drop lora_*.

    `scale` = alpha / rank (`ModelConfig.lora_scale`). Works on stacked (scanned) layers too.
    The merged state matches the graph of the same config with lora_rank=0.
    """
    flat = dict(nnx.to_flat_state(state))
    out = {}
    for path, var in flat.items():
        name = path[-1]
        if name in ("lora_a", "lora_b"):
            continue
        if name == "kernel" and path[:-1] + ("lora_a",) in flat:
            a = flat[path[:-1] + ("lora_a",)][...].astype(jnp.float32)
            b = flat[path[:-1] + ("lora_b",)][...].astype(jnp.float32)
            k = var[...]
            merged = (k.astype(jnp.float32) + jnp.matmul(a, b) * scale).astype(k.dtype)
            var = var.replace(merged)
        out[path] = var
    return nnx.from_flat_state(out)
