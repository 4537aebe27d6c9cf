"""Shared fixtures of the weight-import tests: one tiny OpenVLA-OFT reference, saved and imported once.

The reference is the debug model size with OFT's LIBERO options (wrist image + proprio), random
weights in PyTorch, written in OpenVLA's HF layout (2 safetensors shards + index, DDP-prefixed
action_head / proprio_projector .pt files, dataset_statistics.json, tokenizer.model).
"""

import dataclasses
import json
import os

import numpy as np
import pytest

from evla_jax.models.config import get_model_config
from tests.require import TORCH_ORACLE, require_modules

STATS = {"libero_spatial_no_noops": {"action": {"q01": [-0.9] * 7, "q99": [0.9] * 7, "mask": [True] * 6 + [False],
                                                 "mean": [0.0] * 7, "std": [1.0] * 7, "min": [-1.0] * 7,
                                                 "max": [1.0] * 7},
                                     "proprio": {"q01": [-1.0] * 8, "q99": [1.0] * 8},
                                     "num_transitions": 10, "num_trajectories": 1}}
TOKENIZER_BYTES = b"\x0a\x0bnot-a-real-sentencepiece-model"


def debug_cfg(**kw):
    """The model of these tests: debug size + wrist + proprio; LoRA rank 4 (alpha 2 -> scale 0.5)."""
    return get_model_config("debug", use_proprio=True, use_wrist=True, **kw)


def need_torch():
    """The PyTorch oracle (torch, torchvision, timm, transformers) must import: skip without it here,
    fail under CI=true (tests/require.py). Modules use `pytestmark = TORCH_MARK` instead."""
    require_modules(*TORCH_ORACLE)


TORCH_MARK = pytest.mark.requires(*TORCH_ORACLE)


def openvla_config(cfg, spec) -> dict:
    """config.json as OpenVLA writes it, plus the evla_jax block that names the tiny sizes."""
    return dict(
        model_type="openvla", architectures=["OpenVLAForActionPrediction"], vision_backbone_id="dinosiglip-vit-so-224px",
        llm_backbone_id="llama2-7b-pure", arch_specifier="no-align+fused-gelu-mlp", use_fused_vision_backbone=True,
        image_resize_strategy="resize-naive", image_sizes=[cfg.image_size] * 2,
        timm_model_ids=["tiny-dino", "tiny-siglip"], timm_override_act_layers=[None, None],
        pad_token_id=cfg.vocab_size, pad_to_multiple_of=cfg.padded_vocab_size - cfg.vocab_size, n_action_bins=256,
        text_config=dict(model_type="llama", **spec.text_config), num_images_in_input=cfg.num_images,
        norm_stats=STATS,
        evla_jax=dict(model_config=json.loads(json.dumps(dataclasses.asdict(cfg.replace(lora_rank=0)))),
                      timm_kwargs=[t["kwargs"] for t in spec.towers], vocab_size=cfg.vocab_size,
                      chunk_len=cfg.chunk_len))


@pytest.fixture(scope="session")
def reference(tmp_path_factory):
    """(cfg, torch reference, HF folder in OpenVLA-OFT layout)."""
    need_torch()
    from tests.weights.torch_reference import RefSpec, RefVLA, randomize_, save_openvla_layout

    cfg = debug_cfg()
    spec = RefSpec.from_model_config(cfg)
    ref = randomize_(RefVLA(spec), seed=0).eval()
    hf_dir = str(tmp_path_factory.mktemp("openvla_hf"))
    save_openvla_layout(ref, hf_dir, openvla_config(cfg, spec), shards=2, dataset_statistics=STATS,
                        tokenizer_bytes=TOKENIZER_BYTES)
    return cfg, ref, hf_dir


@pytest.fixture(scope="session")
def imported(reference, tmp_path_factory):
    """(manifest, checkpoint folder) of the reference imported through the CLI entry point."""
    from evla_jax.weights import import_openvla

    _, _, hf_dir = reference
    out = str(tmp_path_factory.mktemp("ckpt") / "imported")
    assert import_openvla.main([f"--src={hf_dir}", f"--out={out}", "--group_mb=0.25"]) == 0  # several groups
    with open(os.path.join(out, "import_manifest.json")) as f:
        return json.load(f), out


@pytest.fixture(scope="session")
def forward():
    """One jitted forward for every test on the LoRA debug graph: f(state, obs) -> ForwardOutput."""
    import jax
    from flax import nnx

    cfg = debug_cfg()
    graphdef, _ = nnx.split(nnx.eval_shape(lambda: cfg.create(jax.random.key(0))))
    f = jax.jit(lambda st, o: nnx.merge(graphdef, st)(o, return_hidden=True))
    return cfg, graphdef, f


def lora_init_state(cfg, seed=0, b_scale=0.0):
    """A concrete nnx.State of the LoRA debug graph: LoRA a ~ N(0, 1/r), b = b_scale * N(0, 1); other
    Params zero (they are to be filled from a checkpoint)."""
    import jax
    import jax.numpy as jnp
    from flax import nnx

    _, abstract = nnx.split(nnx.eval_shape(lambda: cfg.create(jax.random.key(0))))
    g = np.random.default_rng(seed)
    flat = {}
    for p, v in nnx.to_flat_state(abstract):
        s = v.get_value()
        if p[-1] == "lora_a":
            x = g.normal(size=s.shape) / cfg.lora_rank
        elif p[-1] == "lora_b":
            x = b_scale * g.normal(size=s.shape)
        else:
            x = np.zeros(s.shape)
        flat[p] = v.replace(jnp.asarray(x, s.dtype))
    return nnx.from_flat_state(flat)


def torch_inputs(obs):
    """An Observation as the reference's forward arguments (wrist image / proprio when present)."""
    import torch

    t = lambda x: torch.from_numpy(np.array(x))  # noqa: E731
    images = [t(obs.image)] + ([t(obs.wrist_image)] if obs.wrist_image is not None else [])
    return dict(images=images, tokens=t(obs.tokens).long(), token_mask=t(obs.token_mask),
                action_start=t(obs.action_start).long(),
                proprio=t(obs.proprio) if obs.proprio is not None else None)
