"""The per-leaf sharded init (training/param_init.py) records every parameter's draw and replays it
to exactly the values of a jitted `cfg.create`, with the config's dtypes."""

import jax
import jax.numpy as jnp
import numpy as np

from evla_jax.models.config import get_model_config
from evla_jax.models.lora import trainable_filter
from evla_jax.training import param_init
from evla_jax.training import sharding as shd


def _paths(state):
    names = [shd.path_str(p) for p, _ in jax.tree_util.tree_leaves_with_path(state)]
    return [n[: -len("/value")] if n.endswith("/value") else n for n in names]


def test_every_leaf_is_recorded_with_the_configs_dtypes():
    cfg = get_model_config("debug", param_dtype="bfloat16", lora_rank=4)
    _, trainable, frozen, (d_tr, d_fr) = param_init.abstract_split(cfg, jax.random.PRNGKey(0),
                                                                   trainable_filter(cfg))
    assert None not in d_tr and None not in d_fr  # no leaf needs the whole-model fallback
    for leaf, d in zip(jax.tree_util.tree_leaves(trainable) + jax.tree_util.tree_leaves(frozen),
                       d_tr + d_fr):
        assert (tuple(leaf.shape), jnp.dtype(leaf.dtype).name) == (d.shape, d.dtype)
    tr = dict(zip(_paths(trainable), jax.tree_util.tree_leaves(trainable)))
    fr = dict(zip(_paths(frozen), jax.tree_util.tree_leaves(frozen)))
    assert any("lora_a" in p for p in tr) and all("lora" not in p for p in fr)
    assert all(v.dtype == jnp.float32 for v in tr.values())  # LoRA + action head
    kernels = [v for p, v in fr.items() if p.endswith("kernel") and "action_head" not in p]
    assert kernels and all(v.dtype == jnp.bfloat16 for v in kernels)
    lora_b = [d for p, d in zip(_paths(trainable), d_tr) if p.endswith("lora_b")]
    assert lora_b and all(d.method == "full" and d.arg == 0.0 for d in lora_b)  # LoRA starts at identity


def test_replayed_draws_equal_the_jitted_create():
    cfg = get_model_config("debug", param_dtype="bfloat16", lora_rank=4)
    key = jax.random.PRNGKey(5)
    filt = trainable_filter(cfg)
    _, trainable, frozen, draws = param_init.abstract_split(cfg, key, filt)
    names = [_paths(trainable), _paths(frozen)]
    # One leaf of each kind of draw: normal (bf16 kernel, f32 lora_a), torch-uniform (head),
    # full (LayerScale, lora_b), stacked (scanned Llama layers).
    want = ["lora_a", "lora_b", "action_head/fc1/kernel", "ls1/gamma", "layers/mlp/up_proj/kernel",
            "embed_tokens"]
    which = []
    for w in want:
        hits = [(i, j) for i in (0, 1) for j, n in enumerate(names[i]) if w in n]
        assert hits, w
        which.append(hits[0])
    mesh = shd.make_mesh(1, 1)
    rep = shd.replicated(mesh)
    sh = [[rep] * len(names[0]), [rep] * len(names[1])]
    ref = param_init._jitted_leaves(cfg, key, filt, which, sh)
    k = np.asarray(key)
    for (i, j), r in zip(which, ref):
        d = draws[i][j]
        got = param_init._drawer(d.method, d.shape, d.arg, d.dtype, rep)(k, np.int32(d.count))
        assert got.dtype == r.dtype and got.shape == r.shape
        np.testing.assert_array_equal(np.asarray(got, np.float32), np.asarray(r, np.float32),
                                      err_msg=names[i][j])
