"""Raw Prismatic parts: timm tower files (timm key names, LayerScale `gamma`), an HF Llama-2 folder
with the UNPADDED vocabulary, and Prismatic's checkpoint .pt holding the projector."""

import os

import numpy as np
import pytest

from evla_jax.weights.checkpoint import read_params, abstract_params
from evla_jax.weights.import_openvla import main as import_main
from evla_jax.weights.import_openvla import import_openvla
from tests.weights.conftest import TORCH_MARK

pytestmark = TORCH_MARK


@pytest.fixture(scope="module")
def raw_parts(reference, tmp_path_factory):
    import torch
    from safetensors.torch import save_file

    cfg, ref, _ = reference
    d = tmp_path_factory.mktemp("raw")
    sd = ref.state_dict()
    for tower, fname in (("featurizer", "dino.safetensors"), ("fused_featurizer", "siglip.safetensors")):
        pre = f"vision_backbone.{tower}."
        save_file({k[len(pre):]: v.contiguous() for k, v in sd.items() if k.startswith(pre)}, str(d / fname))
    llama = d / "llama"
    llama.mkdir()
    pre = "language_model."
    lm = {k[len(pre):]: v.contiguous() for k, v in sd.items() if k.startswith(pre)}
    for k in ("model.embed_tokens.weight", "lm_head.weight"):  # Llama-2 ships the base vocabulary only
        lm[k] = lm[k][: cfg.vocab_size].contiguous()
    save_file(lm, str(llama / "model.safetensors"))
    (llama / "tokenizer.model").write_bytes(b"llama-tokenizer")
    proj = {k[len("projector."):]: v for k, v in sd.items() if k.startswith("projector.")}
    torch.save({"model": {"projector": proj}}, str(d / "prismatic.pt"))
    return cfg, sd, d


def test_raw_parts_import_pads_the_vocab_and_keeps_the_heads_at_init(raw_parts, tmp_path):
    cfg, sd, d = raw_parts
    out = str(tmp_path / "ck")
    man = import_openvla(None, out, raw=dict(dino=str(d / "dino.safetensors"), siglip=str(d / "siglip.safetensors"),
                                             llama=str(d / "llama"), prismatic=str(d / "prismatic.pt")),
                         size="debug", use_proprio=True, use_wrist=True, log=lambda s: None)
    assert man["left_at_init"] == ["action_head", "proprio_projector"]
    got = read_params(out, abstract_params(cfg.replace(lora_rank=0)))
    emb = np.asarray(got[("language_model", "embed_tokens")])
    ref_emb = sd["language_model.model.embed_tokens.weight"].numpy()
    np.testing.assert_array_equal(emb[: cfg.vocab_size], ref_emb[: cfg.vocab_size])
    np.testing.assert_allclose(emb[cfg.vocab_size:], np.broadcast_to(ref_emb[: cfg.vocab_size].mean(0),
                                                                      emb[cfg.vocab_size:].shape), rtol=1e-6, atol=1e-7)
    head = np.asarray(got[("language_model", "lm_head")])  # "D V": padded columns are the mean column
    np.testing.assert_array_equal(head[:, : cfg.vocab_size], sd["language_model.lm_head.weight"].numpy()[: cfg.vocab_size].T)
    ls = np.asarray(got[("vision_backbone", "featurizer", "blocks", 1, "ls2", "gamma")])
    np.testing.assert_array_equal(ls, sd["vision_backbone.featurizer.blocks.1.ls2.gamma"].numpy())
    np.testing.assert_array_equal(np.asarray(got[("projector", "fc3", "kernel")]), sd["projector.fc3.weight"].numpy().T)
    with open(os.path.join(out, "tokenizer.model"), "rb") as f:
        assert f.read() == b"llama-tokenizer"


def test_raw_parts_without_projector_need_an_explicit_opt_in(raw_parts, tmp_path):
    _, _, d = raw_parts
    args = [f"--dino={d / 'dino.safetensors'}", f"--siglip={d / 'siglip.safetensors'}", f"--llama={d / 'llama'}",
            "--size=debug", f"--out={tmp_path / 'ck'}"]
    from evla_jax.weights.import_openvla import WeightImportError

    with pytest.raises(WeightImportError, match="projector.fc1.weight"):
        import_main(args)
    assert import_main(args + ["--allow_missing=projector"]) == 0
