"""Config options: proprio token, wrist image and FiLM (all on in one graph), and the unrolled
(scan_layers=False) layout equal to the scanned one."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from tests.models.conftest import make_forward


@pytest.fixture(scope="module")
def opts(cfg):
    c = cfg.replace(use_proprio=True, use_wrist=True, use_film=True)
    return (c,) + make_forward(c)


def set_film(state, seed, scale=0.05):
    g = np.random.default_rng(seed)
    flat = []
    for p, v in nnx.to_flat_state(state):
        if any(str(k).startswith("film_") for k in p) and p[-1] == "kernel":
            v = v.replace(jnp.asarray(g.normal(size=v.shape) * scale, v.dtype))
        flat.append((p, v))
    return nnx.from_flat_state(flat)


def test_proprio_wrist_film(opts):
    cfg, _, state, f = opts
    assert cfg.num_inserted == 2 * cfg.patches_per_image + 1
    obs = cfg.fake_obs(2, rng=4)
    out = f(state, obs)
    P, n = cfg.num_inserted, cfg.num_action_tokens
    start = np.asarray(obs.action_start)[:, None]
    np.testing.assert_array_equal(np.asarray(out.hidden["readout_index"]), start - 1 + np.arange(n + 1)[None] + P)
    assert out.hidden["vision_features"].shape == (2, 2 * cfg.patches_per_image, cfg.vision_dim)

    def moved(o, b=0):
        return np.abs(np.asarray(o.cont_actions[b]) - np.asarray(out.cont_actions[b])).max() > 1e-6

    assert moved(f(state, dataclasses.replace(obs, proprio=obs.proprio + 1.0)))
    assert moved(f(state, dataclasses.replace(obs, wrist_image=255 - obs.wrist_image)))
    # FiLM starts as the identity (zero projections): the prompt does not reach the ViTs ...
    tok = np.array(obs.tokens)
    tok[0, 1] = 3 + (tok[0, 1] - 3 + 5) % (cfg.first_bin_id - 3)
    obs2 = dataclasses.replace(obs, tokens=jnp.asarray(tok))
    np.testing.assert_array_equal(np.asarray(f(state, obs2).hidden["vision_features"]),
                                  np.asarray(out.hidden["vision_features"]))
    # ... and once trained, it does, for the changed example only
    film = set_film(state, 0)
    a, b = f(film, obs).hidden["vision_features"], f(film, obs2).hidden["vision_features"]
    assert np.abs(np.asarray(a[0]) - np.asarray(b[0])).max() > 1e-5
    np.testing.assert_array_equal(np.asarray(a[1]), np.asarray(b[1]))


def unstack_layers(state, depth):
    """Scanned layout (language_model.layers.<x> "L ...") -> unrolled (language_model.layers.<i>.<x>)."""
    flat = []
    for p, v in nnx.to_flat_state(state):
        if p[:2] == ("language_model", "layers"):
            for i in range(depth):
                flat.append((p[:2] + (i,) + p[2:], v.replace(v[...][i])))
        else:
            flat.append((p, v))
    return nnx.from_flat_state(flat)


def test_unrolled_layers_equal_scanned(cfg, base_model):
    _, state, f = base_model
    cfg_u = cfg.replace(lora_rank=0, scan_layers=False)
    _, s_u, f_u = make_forward(cfg_u)
    assert set(p for p, _ in nnx.to_flat_state(s_u)) == set(
        p for p, _ in nnx.to_flat_state(unstack_layers(state, cfg.llm_depth)))
    obs = cfg.fake_obs(2, rng=6)
    a, b = f(state, obs), f_u(unstack_layers(state, cfg.llm_depth), obs)
    np.testing.assert_allclose(np.asarray(a.logits), np.asarray(b.logits), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(a.hidden["llm_layers"]), np.asarray(b.hidden["llm_layers"]),
                               rtol=1e-5, atol=1e-5)


def test_learned_slot_embeddings(cfg, base_model):
    """model.slot_embeddings: slot s enters the decoder as row s of `action_slot_embeddings`; with the
    rows zeroed the model is the OFT layout's (the base graph, whose draws come first); input ids at
    the slots still change nothing; LoRA trains the rows; the HF export refuses them by name."""
    from evla_jax.models.lora import trainable_filter
    from evla_jax.weights import mapping

    _, base_state, f_base = base_model
    c = cfg.replace(lora_rank=0, slot_embeddings=True)
    _, state, f = make_forward(c)
    n, P = c.num_action_tokens, c.num_inserted
    rows = np.asarray(state["action_slot_embeddings"][...])
    assert rows.shape == (n, c.llm_width) and 0.01 < rows.std() < 0.03
    obs = cfg.fake_obs(2, rng=7)
    out = f(state, obs)
    seq = np.asarray(out.hidden["llm_inputs"])
    for b, s in enumerate(np.asarray(obs.action_start)):
        np.testing.assert_allclose(seq[b, s + P: s + P + n], rows, rtol=1e-6)  # token j sits at j + P
    # zero rows: exactly the OFT layout (every other parameter is the base graph's)
    flat = [(p, v.replace(jnp.zeros_like(v[...])) if p == ("action_slot_embeddings",) else v)
            for p, v in nnx.to_flat_state(state)]
    zeroed = f(nnx.from_flat_state(flat), obs)
    ref = f_base(base_state, obs)
    np.testing.assert_allclose(np.asarray(zeroed.cont_actions), np.asarray(ref.cont_actions), rtol=1e-5, atol=1e-6)
    assert np.abs(np.asarray(out.cont_actions) - np.asarray(ref.cont_actions)).max() > 1e-5
    # the ids at the slots are still ignored
    tok = np.array(obs.tokens)
    for b, s in enumerate(np.asarray(obs.action_start)):
        tok[b, s: s + n] = np.random.default_rng(b).integers(0, c.vocab_size, n)
    np.testing.assert_array_equal(np.asarray(f(state, dataclasses.replace(obs, tokens=jnp.asarray(tok))).cont_actions),
                                  np.asarray(out.cont_actions))
    # LoRA: the rows are trained in full, like the action head
    lc = cfg.replace(slot_embeddings=True)
    trained = nnx.state(lc.create(0), trainable_filter(lc))
    assert ("action_slot_embeddings",) in {p for p, _ in nnx.to_flat_state(trained)}
    with pytest.raises(mapping.MappingError, match="slot_embeddings"):
        mapping.plan({p: v.shape for p, v in nnx.to_flat_state(state)}, c)
