"""The frozen model config: every size is a field, and the config owns construction.

    cfg = get_model_config("debug")            # "debug" | "small" | "7b", **overrides
    model = cfg.create(jax.random.key(0))      # -> VLA (nnx.Module)
    spec = cfg.inputs_spec(batch=8)            # Observation of jax.ShapeDtypeStruct
    obs = cfg.fake_obs(batch=2, rng=0)         # valid tokens, right padding, action_start

Sizes: "debug" (tests, seconds on CPU), "small" (~40M params, trained from scratch with the
byte tokenizer), "7b" (exactly Prismatic-7B / OpenVLA-7B: DINOv2 ViT-L/14-reg4 + SigLIP
So400m/14 at 224 px, Llama-2-7B with vocab 32000 padded to 32064).
Vision variants are decoded from strings ("L/14", "So400m/14") as in big_vision.
The ViT tower configs (ViTConfig, VIT_SIZES, dinov2_config, siglip_config) live in vit.py beside the
tower and are re-exported here. This file holds no model code (the VLA is imported lazily by
`create`) and no data code.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from evla_jax.actions import bins
from evla_jax.actions.tokenizer import PROMPTS
from evla_jax.models.vit import (  # noqa: F401  (the ViT sizes live beside the tower, re-exported here)
    IMAGENET_MEAN, IMAGENET_STD, SIGLIP_MEAN, SIGLIP_STD, VIT_SIZES, ViTConfig, dinov2_config, siglip_config)
from evla_jax.types import Observation


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    name: str
    dino: ViTConfig
    siglip: ViTConfig
    image_size: int
    # Llama decoder
    llm_width: int
    llm_depth: int
    llm_heads: int
    llm_kv_heads: int
    llm_mlp_dim: int
    rope_theta: float = 10000.0
    llm_norm_eps: float = 1e-5
    # vocabulary: BASE vocab whose last 256 ids are the action bins; embeddings are padded
    vocab_size: int = bins.LLAMA_VOCAB_SIZE
    padded_vocab_size: int = 32064
    bos_id: int = 1
    eos_id: int = 2
    pad_id: int = 0
    max_tokens: int = 128  # L: [BOS] + prompt + K*D slots + [</s>] + right padding
    prompt: str = "openvla"  # the prompt layout (actions/tokenizer.py PROMPTS): "openvla" | "bare"
    # action chunk and heads
    chunk_len: int = 8  # K
    action_dim: int = 7  # D
    head_hidden_dim: int | None = None  # None -> llm_width (OFT: 4096)
    head_num_blocks: int = 2
    head_norm_eps: float = 1e-5  # PyTorch nn.LayerNorm default, as in the OFT head
    # LoRA (paper: rank 32, alpha 16 on every linear layer except the LM head)
    lora_rank: int = 0
    lora_alpha: float = 16.0
    # numerics / compilation
    dtype: str = "float32"  # activations / matmul inputs
    param_dtype: str = "float32"  # frozen weights (LoRA and fully-trained heads stay float32)
    attention_impl: str | None = None  # None | "xla" | "cudnn" | "matmul" (layers.attention)
    scan_layers: bool = True
    remat: bool = False
    # inference layouts (models/inference.py `prepare_inference` converts a trained state to them)
    fused_projections: bool = False  # Llama q|k|v -> one qkv_proj, gate|up -> one gate_up_proj
    weight_quant: str | None = None  # None | "fp8" (e4m3 weights and activations) | "int8" | "int8g" | "int4" (weights)
    quant_group_size: int = 128  # int8g / int4: scales per group of this many inputs (models/quant.py; 0: per channel)
    # options (off for the paper's runs)
    use_proprio: bool = False
    proprio_dim: int = 8
    use_wrist: bool = False
    use_film: bool = False
    # training-only auxiliary head: the next gripper waypoint relative to the gripper, "B 3", from the
    # mean of the action slots' states (loss.waypoint_weight; data/trajectory.py waypoint_targets)
    waypoint_head: bool = False
    # training-only auxiliary head (issue 39): the manipulated object's position (3) or it and its
    # target (6), in dataset-normalized units, attention-pooled from the projector's image tokens
    # (heads.ObjectPositionHead; loss.object_weight); 0: no head. Policies never read it
    object_head: int = 0
    # learned action-slot embeddings ("K*D d", as Octo's readout tokens) in place of OFT's zeros: with
    # zeros every slot's layer-0 query is 0, so layer 0 averages all tokens uniformly and the 56 slots
    # leave it identical (docs/learning.md 2.5); OFT / OpenVLA checkpoints have no such tensor
    slot_embeddings: bool = False

    def __post_init__(self):
        def bad(msg):
            raise ValueError(f"ModelConfig({self.name!r}): {msg}")

        if self.dino.patch_size != self.siglip.patch_size:
            bad(f"both towers need the same patch size, got {self.dino.patch_size} and {self.siglip.patch_size}")
        if self.image_size % self.dino.patch_size:
            bad(f"image_size={self.image_size} is not a multiple of patch {self.dino.patch_size}")
        if self.vocab_size < bins.N_BINS + 3:
            bad(f"vocab_size={self.vocab_size} must hold <unk>,<s>,</s> and the {bins.N_BINS} bins")
        if self.padded_vocab_size < self.vocab_size:
            bad(f"padded_vocab_size={self.padded_vocab_size} < vocab_size={self.vocab_size}")
        if self.llm_width % self.llm_heads or self.llm_heads % self.llm_kv_heads:
            bad(f"llm_width={self.llm_width}, heads={self.llm_heads}, kv_heads={self.llm_kv_heads} do not divide")
        if (self.llm_width // self.llm_heads) % 2:
            bad("the Llama head dim must be even for RoPE")
        if self.max_tokens < self.num_action_tokens + 3:
            bad(f"max_tokens={self.max_tokens} cannot hold BOS + prompt + {self.num_action_tokens} slots + EOS")
        if self.attention_impl not in (None, "xla", "cudnn", "matmul"):
            bad(f"attention_impl={self.attention_impl!r}; use None, 'xla', 'cudnn' or 'matmul'")
        if self.prompt not in PROMPTS:
            bad(f"prompt={self.prompt!r}; use one of {sorted(PROMPTS)}")
        if self.lora_rank < 0:
            bad(f"lora_rank={self.lora_rank} must be >= 0")
        if self.weight_quant not in (None, "fp8", "int8", "int8g", "int4"):
            bad(f"weight_quant={self.weight_quant!r}; use None, 'fp8', 'int8', 'int8g' or 'int4'")
        if self.quant_group_size < 0:
            bad(f"quant_group_size={self.quant_group_size} must be >= 0 (0: one int4 scale per channel)")
        if (self.fused_projections or self.weight_quant) and self.lora_rank:
            bad("fused_projections / weight_quant are inference layouts without adapters: set "
                "lora_rank=0 and convert a trained state with models.inference.prepare_inference")

    # ------------------------------------------------------------ derived sizes
    @property
    def num_action_tokens(self) -> int:
        return self.chunk_len * self.action_dim

    @property
    def patches_per_image(self) -> int:
        return (self.image_size // self.dino.patch_size) ** 2

    @property
    def num_images(self) -> int:
        return 2 if self.use_wrist else 1

    @property
    def num_patches(self) -> int:
        """Vision tokens inserted after BOS (all images)."""
        return self.patches_per_image * self.num_images

    @property
    def num_inserted(self) -> int:
        """P: embeddings inserted after BOS (patches + proprio token). Token j>=1 sits at j + P."""
        return self.num_patches + int(self.use_proprio)

    @property
    def vision_dim(self) -> int:
        return self.dino.width + self.siglip.width

    @property
    def projector_hidden_dim(self) -> int:
        return 4 * self.vision_dim

    @property
    def head_dim_hidden(self) -> int:
        return self.head_hidden_dim or self.llm_width

    @property
    def lora_scale(self) -> float:
        return self.lora_alpha / self.lora_rank if self.lora_rank else 0.0

    @property
    def first_bin_id(self) -> int:
        return bins.first_bin_id(self.vocab_size)

    def seq_len(self, num_tokens: int | None = None) -> int:
        return (num_tokens or self.max_tokens) + self.num_inserted

    def replace(self, **kw) -> ModelConfig:
        return dataclasses.replace(self, **kw)

    # ------------------------------------------------------------ construction
    def create(self, rng: jax.Array):
        """Build the VLA (nnx.Module). Wrap in `nnx.eval_shape` for abstract 7B init."""
        from evla_jax.models.vla import VLA

        return VLA(self, rng)

    def inputs_spec(self, batch: int = 1) -> Observation:
        b, h, L = batch, self.image_size, self.max_tokens
        sds = jax.ShapeDtypeStruct
        return Observation(
            image=sds((b, h, h, 3), jnp.uint8),
            tokens=sds((b, L), jnp.int32),
            token_mask=sds((b, L), jnp.bool_),
            action_start=sds((b,), jnp.int32),
            wrist_image=sds((b, h, h, 3), jnp.uint8) if self.use_wrist else None,
            proprio=sds((b, self.proprio_dim), jnp.float32) if self.use_proprio else None,
        )

    def fake_obs(self, batch: int = 1, rng=0, prompt_len: int | None = None) -> Observation:
        """Random but valid observation: random prompt lengths (right padding), bin ids in the slots."""
        if not isinstance(rng, (int, np.integer)):
            rng = int(jax.random.randint(rng, (), 0, 2**31 - 1))
        g = np.random.default_rng(rng)
        L, n_act = self.max_tokens, self.num_action_tokens
        max_prompt = L - n_act - 2
        tokens = np.full((batch, L), self.pad_id, np.int32)
        mask = np.zeros((batch, L), bool)
        start = np.zeros((batch,), np.int32)
        for i in range(batch):
            n = prompt_len if prompt_len is not None else int(g.integers(min(4, max_prompt), max_prompt + 1))
            if not 1 <= n <= max_prompt:
                raise ValueError(f"prompt_len={n} must be in 1..{max_prompt} for max_tokens={L}")
            prompt = g.integers(3, self.first_bin_id, size=n)
            slots = g.integers(self.first_bin_id, self.vocab_size, size=n_act)
            row = np.concatenate([[self.bos_id], prompt, slots, [self.eos_id]])
            tokens[i, : len(row)] = row
            mask[i, : len(row)] = True
            start[i] = 1 + n
        h = self.image_size
        image = g.integers(0, 256, size=(batch, h, h, 3), dtype=np.uint8)
        wrist = g.integers(0, 256, size=(batch, h, h, 3), dtype=np.uint8) if self.use_wrist else None
        proprio = g.normal(size=(batch, self.proprio_dim)).astype(np.float32) if self.use_proprio else None
        as_j = lambda x: None if x is None else jnp.asarray(x)
        return Observation(image=as_j(image), tokens=as_j(tokens), token_mask=as_j(mask),
                           action_start=as_j(start), wrist_image=as_j(wrist), proprio=as_j(proprio))


def _debug() -> ModelConfig:
    return ModelConfig(
        name="debug",
        dino=dinov2_config("mu/14", layer_scale_init=0.1),
        siglip=siglip_config("mu-so/14"),
        image_size=56,  # 4x4 = 16 patches
        llm_width=64, llm_depth=2, llm_heads=4, llm_kv_heads=2, llm_mlp_dim=128,
        vocab_size=515, padded_vocab_size=576,  # byte tokenizer: 3 specials + 256 bytes + 256 bins
        max_tokens=160, lora_rank=4, lora_alpha=2.0,
        dtype="float32", param_dtype="float32", scan_layers=True, remat=False,
    )


def _small() -> ModelConfig:
    return ModelConfig(
        name="small",
        dino=dinov2_config("small/14", layer_scale_init=0.1),
        siglip=siglip_config("small-so/14"),
        image_size=112,  # 8x8 = 64 patches
        llm_width=512, llm_depth=8, llm_heads=8, llm_kv_heads=8, llm_mlp_dim=1376,
        vocab_size=515, padded_vocab_size=576,
        max_tokens=192, lora_rank=0, lora_alpha=16.0,  # trained from scratch: every parameter
        dtype="bfloat16", param_dtype="float32", scan_layers=True, remat=False,
    )


def _7b() -> ModelConfig:
    return ModelConfig(
        name="7b",
        dino=dinov2_config("L/14"),
        siglip=siglip_config("So400m/14"),
        image_size=224,  # 16x16 = 256 patches
        llm_width=4096, llm_depth=32, llm_heads=32, llm_kv_heads=32, llm_mlp_dim=11008,
        vocab_size=32000, padded_vocab_size=32064,
        max_tokens=128, lora_rank=32, lora_alpha=16.0,
        dtype="bfloat16", param_dtype="bfloat16", scan_layers=True, remat=True,
    )


_SIZES = {"debug": _debug, "small": _small, "7b": _7b}


def get_model_config(name: str, **overrides) -> ModelConfig:
    """'debug' | 'small' | '7b', with any field overridden (e.g. lora_rank=0, use_proprio=True); a
    tower (dino, siglip) may be given as a variant string ("Ti/14"), keeping the size's LayerScale."""
    if name not in _SIZES:
        raise ValueError(f"unknown model size {name!r}; use one of {sorted(_SIZES)}")
    base = _SIZES[name]()
    for tower, make in (("dino", dinov2_config), ("siglip", siglip_config)):
        if isinstance(overrides.get(tower), str):  # a variant name, e.g. dino="Ti/14" (run configs are JSON)
            kw = {"layer_scale_init": getattr(base, tower).layer_scale_init} if tower == "dino" else {}
            overrides = dict(overrides, **{tower: make(overrides[tower], **kw)})
    return dataclasses.replace(base, **overrides) if overrides else base
