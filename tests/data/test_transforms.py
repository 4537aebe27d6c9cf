"""PolicyTransform: targets against the BOUNDS_Q99 formula, the eval crop, the TF-free deploy path."""

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

import jax

from evla_jax.actions.tokenizer import ByteTokenizer, build_tokens
from evla_jax.data import augment as A
from evla_jax.data.loader import make_dataset
from evla_jax.data.statistics import compute_statistics
from evla_jax.transforms import PolicyTransform

LIBERO = "libero_spatial_no_noops"


@pytest.fixture(scope="module")
def setup(fake_libero, fake_sim):
    stats = [compute_statistics(n, fake_libero.data_dir, progress=False) for n in (LIBERO, "evla_sim_test")]
    tr = PolicyTransform(image_size=64, chunk=4, action_dim=7, vocab_size=32000, max_len=160,
                         statistics=stats, tokenizer=ByteTokenizer(), use_proprio=True)
    it = make_dataset([(LIBERO, 1.0), ("evla_sim_test", 1.0)], fake_libero.data_dir, batch_size=8,
                      chunk=4, seed=2, image_size=64, prefetch=0)
    batch = next(it)
    it.close()
    return tr, stats, batch


def _q99_formula(x, q01, q99, mask):
    y = np.clip(2 * (x - q01) / (q99 - q01 + 1e-8) - 1, -1, 1)
    y = np.where(q01 == q99, 0.0, y)
    return np.where(mask, y, x)


def test_train_batch_targets_match_formula(setup):
    tr, stats, batch = setup
    tr.check_datasets([LIBERO, "evla_sim_test"])
    assert len(set(batch["dataset_index"].tolist())) == 2  # both datasets' statistics used
    obs, tgt = tr.train_batch(batch, jax.random.key(0))
    for i, d in enumerate(batch["dataset_index"]):
        s = stats[d]
        want = _q99_formula(batch["actions"][i], s.action.q01, s.action.q99, s.action.mask)
        np.testing.assert_allclose(tgt["actions"][i], want, atol=1e-6)
        ids = 32000 - np.digitize(np.clip(want, -1, 1), np.linspace(-1, 1, 256))
        np.testing.assert_array_equal(tgt["action_ids"][i], ids)
        np.testing.assert_allclose(obs.proprio[i], _q99_formula(
            batch["proprio"][i], s.proprio.q01, s.proprio.q99, s.proprio.mask), atol=1e-6)
    np.testing.assert_array_equal(tgt["actions"][..., 6], batch["actions"][..., 6])  # gripper as is
    np.testing.assert_array_equal(tgt["pad_mask"], batch["pad_mask"])
    assert tgt["action_ids"].dtype == np.int32 and tgt["actions"].dtype == np.float32
    tokens, mask, start = build_tokens(ByteTokenizer(), batch["instruction"], 28, 160)
    np.testing.assert_array_equal(obs.tokens, tokens)
    np.testing.assert_array_equal(obs.token_mask, mask)
    np.testing.assert_array_equal(obs.action_start, start)
    assert obs.image.shape == (8, 64, 64, 3) and obs.image.dtype == np.float32
    ref = jax.jit(A.augment)(batch["image"], jax.random.split(jax.random.key(0))[0])
    np.testing.assert_allclose(obs.image, ref, atol=1e-5)
    obs2, _ = tr.train_batch(batch, jax.random.key(1))
    assert not np.allclose(obs.image, obs2.image)


def test_waypoint_target_in_proprio_units(setup):
    """The loader's waypoint offsets (raw proprio units) reach the targets scaled as the proprio is
    normalized: BOUNDS_Q99 maps [q01, q99] to [-1, 1], so an offset scales by 2 / (q99 - q01)."""
    tr, stats, batch = setup
    assert batch["waypoint"].shape == (8, 3) and np.abs(batch["waypoint"]).max() > 0
    assert "waypoint" not in tr.eval_batch(batch)[1]  # off (no waypoint head): no unused target on the device
    tr = dataclasses.replace(tr, waypoint=True)
    _, tgt = tr.eval_batch(batch)
    for i, d in enumerate(batch["dataset_index"]):
        p = stats[d].proprio
        want = batch["waypoint"][i] * 2.0 / (np.asarray(p.q99)[:3] - np.asarray(p.q01)[:3])
        np.testing.assert_allclose(np.asarray(tgt["waypoint"][i]), want, rtol=1e-5)
    no_wp = {k: v for k, v in batch.items() if k != "waypoint"}
    assert "waypoint" not in tr.eval_batch(no_wp)[1]


def test_unnormalize_inverts_inside_the_bounds(setup):
    tr, stats, batch = setup
    s = stats[0].action
    x = np.random.default_rng(0).uniform(s.q01, s.q99, (5, 4, 7)).astype(np.float32)
    back = np.asarray(tr.unnormalize_actions(tr.normalize_actions(x, LIBERO), LIBERO))
    np.testing.assert_allclose(back, x, rtol=1e-5, atol=1e-5)
    y = np.asarray(tr.unnormalize_actions(np.zeros((1, 7), np.float32), 1))
    np.testing.assert_allclose(y[0, :6], (stats[1].action.q01 + stats[1].action.q99)[:6] / 2, rtol=1e-5)
    with pytest.raises(KeyError, match="libero_goal_no_noops"):
        tr.unnormalize_actions(x, "libero_goal_no_noops")


def test_inference_obs_is_the_eval_crop(setup, fake_libero):
    tr, _, batch = setup
    frames = np.random.default_rng(1).integers(0, 255, (2, 80, 80, 3), dtype=np.uint8)  # camera size
    obs = tr.inference_obs(frames, ["Put the bowl on the plate", "open the drawer"],
                           proprio=np.zeros((2, 8), np.float32))
    want = jax.jit(lambda f: A.center_crop(A.resize_like_loader(f, 64), 0.9))(frames)
    np.testing.assert_allclose(obs.image, want, atol=1e-5)
    assert obs.image.shape == (2, 64, 64, 3) and obs.proprio.shape == (2, 8)
    tokens, _, _ = build_tokens(ByteTokenizer(), ["Put the bowl on the plate", "open the drawer"], 28, 160)
    np.testing.assert_array_equal(obs.tokens, tokens)
    with pytest.raises(ValueError, match="uint8"):
        tr.inference_obs(frames.astype(np.float32), ["a", "b"])
    with pytest.raises(ValueError, match="instructions"):
        tr.inference_obs(frames, ["only one"])


def test_mismatches_are_clear_errors(setup):
    tr, stats, batch = setup
    with pytest.raises(ValueError, match="evla_sim_test"):
        tr.check_datasets([LIBERO])
    bad = dict(batch, dataset_index=np.full((8,), 2, np.int32))
    with pytest.raises(ValueError, match="no statistics"):
        tr.train_batch(bad, jax.random.key(0))
    with pytest.raises(ValueError, match="action dims"):
        PolicyTransform(image_size=64, chunk=4, action_dim=6, vocab_size=32000, max_len=160,
                        statistics=stats, tokenizer=ByteTokenizer())


def test_deploy_path_imports_no_tensorflow():
    code = ("import sys; import evla_jax.transforms, evla_jax.data.augment, evla_jax.data.statistics; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('tensorflow', 'tensorflow_datasets')]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_from_model_config(setup):
    from evla_jax.models.config import get_model_config

    _, stats, _ = setup
    cfg = get_model_config("debug", use_proprio=True)
    tr = PolicyTransform.from_config(cfg, stats, ByteTokenizer())
    assert (tr.image_size, tr.chunk, tr.action_dim, tr.vocab_size, tr.max_len) == (
        cfg.image_size, cfg.chunk_len, cfg.action_dim, cfg.vocab_size, cfg.max_tokens)
    assert tr.use_proprio and not tr.use_wrist
    spec = cfg.inputs_spec(2)
    obs = tr.inference_obs(np.zeros((2, 32, 32, 3), np.uint8), ["a", "b"], proprio=np.zeros((2, 8)))
    assert obs.image.shape == spec.image.shape and obs.tokens.shape == spec.tokens.shape


def test_proprio_noise_is_training_only(setup):
    """proprio_noise: train_batch adds N(0, s^2) to the normalized dims of the normalized proprio
    (the gripper, not normalized, is left as is); eval_batch and inference_obs never add it; the
    images and targets are those of the same key without noise."""
    tr, stats, batch = setup
    m = np.ones(8, bool)
    m[7] = False  # one dim BOUNDS_Q99 leaves as is (the sim's proprio normalizes all eight)
    stats = [dataclasses.replace(s, proprio=dataclasses.replace(s.proprio, mask=m)) for s in stats]
    tr = dataclasses.replace(tr, statistics=tuple(stats))
    noisy = dataclasses.replace(tr, proprio_noise=0.2)
    key = jax.random.key(3)
    (o0, t0), (o1, t1) = tr.train_batch(batch, key), noisy.train_batch(batch, key)
    mask = np.stack([np.asarray(stats[d].proprio.mask) for d in batch["dataset_index"]])
    diff = np.asarray(o1.proprio) - np.asarray(o0.proprio)
    assert mask.any() and (~mask).any()
    np.testing.assert_array_equal(diff[~mask], 0.0)
    assert 0.12 < diff[mask].std() < 0.28 and abs(diff[mask].mean()) < 0.1  # the std asked for (n ~ 50)
    np.testing.assert_array_equal(np.asarray(o1.image), np.asarray(o0.image))
    np.testing.assert_array_equal(np.asarray(t1["actions"]), np.asarray(t0["actions"]))
    assert not np.allclose(noisy.train_batch(batch, jax.random.key(4))[0].proprio, o1.proprio)
    np.testing.assert_array_equal(np.asarray(noisy.eval_batch(batch)[0].proprio), np.asarray(tr.eval_batch(batch)[0].proprio))
    with pytest.raises(ValueError, match="proprio_noise"):
        dataclasses.replace(tr, proprio_noise=-0.1)


def test_proprio_noise_per_dim(setup):
    """proprio_noise as one std per dim (proprio_noise_stds(s, "x,y")): the named dims get N(0, s^2),
    the others stay exact; bad names and a wrong count are refused by name."""
    from evla_jax.transforms import PROPRIO_NAMES, proprio_noise_stds

    tr, _, batch = setup
    stds = proprio_noise_stds(0.2, "x,y")
    assert stds == (0.2, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0) and proprio_noise_stds(0.2, "") == 0.2
    noisy = dataclasses.replace(tr, proprio_noise=list(stds))
    assert noisy.proprio_noise == stds  # stored as a hashable tuple (a static jit argument)
    key = jax.random.key(5)
    diff = np.asarray(noisy.train_batch(batch, key)[0].proprio) - np.asarray(tr.train_batch(batch, key)[0].proprio)
    np.testing.assert_array_equal(diff[:, 2:], 0.0)
    assert 0.1 < diff[:, :2].std() < 0.3
    # the same key with one std for all: the x, y noise is the same draw
    every = dataclasses.replace(tr, proprio_noise=0.2)
    d_all = np.asarray(every.train_batch(batch, key)[0].proprio) - np.asarray(tr.train_batch(batch, key)[0].proprio)
    np.testing.assert_allclose(diff[:, :2], d_all[:, :2], atol=1e-6)
    assert np.abs(d_all[:, 2:]).max() > 0
    with pytest.raises(ValueError, match="finger_l"):
        proprio_noise_stds(0.2, "x,height")
    with pytest.raises(ValueError, match="8"):
        dataclasses.replace(tr, proprio_noise=(0.1, 0.1))
    with pytest.raises(ValueError, match=">= 0"):
        dataclasses.replace(tr, proprio_noise=(0.1,) * 7 + (-0.1,))
    assert len(PROPRIO_NAMES) == 8
