"""The loader against the ground truth the fixture wrote: chunks, masks, images, order, resume."""

import json

import numpy as np
import pytest

from evla_jax.data.loader import make_dataset
from evla_jax.data.statistics import compute_statistics
from evla_jax.data.testing import frame_code
from evla_jax.data.trajectory import libero_gripper

LIBERO = "libero_spatial_no_noops"


def _take(it, n):
    out = [next(it) for _ in range(n)]
    return out


def _order(batches):
    return [(int(e), int(t), int(d)) for b in batches
            for e, t, d in zip(b["episode_id"], b["step"], b["dataset_index"])]


def _expected_chunk(truth_action, t, k):
    a = libero_gripper(truth_action)
    idx = np.minimum(t + np.arange(k), len(a) - 1)
    return a[idx], t + np.arange(k) < len(a)


def _expected_waypoint(truth, t):
    """Brute force: the state's xyz at the first later step whose gripper (after the LIBERO
    transform, >= 0.5 open) differs from step t's, else at the last step, minus step t's."""
    g = libero_gripper(truth["action"])[:, 6] >= 0.5
    s = next((u for u in range(t + 1, len(g)) if g[u] != g[t]), len(g) - 1)
    return truth["state"][s, :3] - truth["state"][t, :3]


def test_one_epoch_chunks_masks_images(fake_libero):
    it = make_dataset(LIBERO, fake_libero.data_dir, batch_size=2, chunk=8, seed=3, image_size=64,
                      shuffle_buffer=16, wrist=True, num_epochs=1)
    seen = []
    for b in it:
        assert b["image"].dtype == np.uint8 and b["image"].shape == (2, 64, 64, 3)
        assert b["actions"].shape == (2, 8, 7) and b["pad_mask"].shape == (2, 8)
        for i, (e, t) in enumerate(zip(b["episode_id"], b["step"])):
            truth = fake_libero.episodes[e]
            want, mask = _expected_chunk(truth["action"], t, 8)
            np.testing.assert_array_equal(b["actions"][i], want)
            np.testing.assert_array_equal(b["pad_mask"][i], mask)
            np.testing.assert_array_equal(b["proprio"][i], truth["state"][t])
            np.testing.assert_allclose(b["waypoint"][i], _expected_waypoint(truth, t), atol=1e-6)
            assert abs(b["image"][i, ..., 0].mean() - frame_code(e, t)) < 3
            assert abs(b["wrist_image"][i, ..., 0].mean() - (255 - frame_code(e, t))) < 3
            assert b["instruction"][i] == truth["instruction"]
            seen.append((int(e), int(t)))
    it.close()
    everything = [(e, t) for e, ep in enumerate(fake_libero.episodes) for t in range(len(ep["action"]))]
    assert sorted(seen) == everything  # one epoch = every frame exactly once
    assert seen != everything  # ... shuffled


def test_unshuffled_order_and_gripper_convention(fake_libero):
    it = make_dataset(LIBERO, fake_libero.data_dir, batch_size=1, chunk=1, image_size=64,
                      shuffle=False, num_epochs=1, prefetch=0)
    batches = list(it)
    everything = [(e, t) for e, ep in enumerate(fake_libero.episodes) for t in range(len(ep["action"]))]
    assert [(e, t) for e, t, _ in _order(batches)] == everything
    raw = np.concatenate([ep["action"][:, 6] for ep in fake_libero.episodes])
    got = np.array([b["actions"][0, 0, 6] for b in batches])
    np.testing.assert_array_equal(got, np.where(raw < 0, 1.0, 0.0))  # -1 (open) -> 1, +1 -> 0
    with pytest.raises(StopIteration):
        next(it)


def test_same_seed_same_stream_and_resume(fake_libero):
    kw = dict(batch_size=4, chunk=8, seed=11, image_size=64, shuffle_buffer=15)
    a = make_dataset(LIBERO, fake_libero.data_dir, **kw)  # background thread
    first = _take(a, 10)
    saved = json.loads(json.dumps(a.state()))  # what a checkpoint stores
    rest = _take(a, 12)  # 88 frames in all: past the end of the 46-frame epoch
    a.close()
    b = make_dataset(LIBERO, fake_libero.data_dir, prefetch=0, **kw)  # synchronous
    again = _take(b, 22)
    b.close()
    assert _order(again) == _order(first + rest)
    for x, y in zip(again, first + rest):
        np.testing.assert_array_equal(x["image"], y["image"])
        np.testing.assert_array_equal(x["actions"], y["actions"])
    c = make_dataset(LIBERO, fake_libero.data_dir, resume_from=saved, **kw)
    resumed = _take(c, 12)
    c.close()
    assert _order(resumed) == _order(rest)
    d = make_dataset(LIBERO, fake_libero.data_dir, **dict(kw, seed=12))
    other = _take(d, 10)
    d.close()
    assert _order(other) != _order(first)
    assert saved["streams"][0]["epoch"] == 0 and saved["frames"] == 40


def test_mixture_weights_resume_and_image_sizes(fake_libero, fake_sim):
    kw = dict(batch_size=4, chunk=4, seed=5, image_size=64, shuffle_buffer=10)
    mix = [(LIBERO, 3.0), ("evla_sim_test", 1.0)]
    it = make_dataset(mix, fake_libero.data_dir, **kw)
    batches = _take(it, 60)
    saved = it.state()
    tail = _take(it, 5)
    it.close()
    order = _order(batches)
    frac = np.mean([d == 0 for _, _, d in order])
    assert abs(frac - 0.75) < 0.07, frac
    truths = [fake_libero.episodes, fake_sim.episodes]
    for b in batches[:10]:
        assert b["image"].shape == (4, 64, 64, 3)  # the 48 px sim images are resized
        for i, (e, t, d) in enumerate(zip(b["episode_id"], b["step"], b["dataset_index"])):
            want, mask = _expected_chunk(truths[d][e]["action"], t, 4)
            np.testing.assert_array_equal(b["actions"][i], want)
            assert abs(b["image"][i, ..., 0].mean() - frame_code(e, t)) < 3
    again = make_dataset(mix, fake_libero.data_dir, resume_from=saved, **kw)
    assert _order(_take(again, 5)) == _order(tail)
    again.close()


def test_host_sharding_splits_episodes(fake_libero):
    per_host = []
    for h in range(2):
        it = make_dataset(LIBERO, fake_libero.data_dir, batch_size=4, chunk=2, image_size=64,
                          host_index=h, host_count=2, num_epochs=1, prefetch=0, shuffle_buffer=4)
        b = next(it)
        assert b["image"].shape[0] == 2  # the global batch of 4 split over 2 hosts
        per_host.append({e for e, _, _ in _order([b] + list(it))})
        it.close()
    assert per_host[0].isdisjoint(per_host[1])
    assert per_host[0] | per_host[1] == set(range(len(fake_libero.episodes)))
    with pytest.raises(ValueError, match="host_index"):
        make_dataset(LIBERO, fake_libero.data_dir, batch_size=4, host_index=2, host_count=2)


def test_bad_resume_and_statistics_are_clear_errors(fake_libero, fake_sim):
    kw = dict(batch_size=2, chunk=4, seed=0, image_size=64)
    it = make_dataset(LIBERO, fake_libero.data_dir, prefetch=0, **kw)
    next(it)
    state = it.state()
    with pytest.raises(ValueError, match="seed"):
        make_dataset(LIBERO, fake_libero.data_dir, resume_from=state, **dict(kw, seed=1))
    with pytest.raises(ValueError, match="names"):
        make_dataset("evla_sim_test", fake_sim.data_dir, resume_from=state, **kw)
    with pytest.raises(ValueError, match="not a loader state"):
        make_dataset(LIBERO, fake_libero.data_dir, resume_from={"frames": 3}, **kw)
    sim_stats = compute_statistics("evla_sim_test", fake_sim.data_dir, progress=False)
    with pytest.raises(ValueError, match="evla_sim_test.*libero_spatial_no_noops"):
        make_dataset(LIBERO, fake_libero.data_dir, statistics=sim_stats, **kw)
    with pytest.raises(ValueError, match="divisible"):
        make_dataset(LIBERO, fake_libero.data_dir, batch_size=3, host_count=2)


def test_prefetch_to_device_keeps_order_and_values():
    import jax

    from evla_jax.data.loader import prefetch_to_device

    batches = [{"image": np.full((2, 4, 4, 3), i, np.uint8), "instruction": [f"x{i}", "y"]} for i in range(5)]
    out = list(prefetch_to_device(iter(batches), size=2))
    assert len(out) == 5
    for i, b in enumerate(out):
        assert isinstance(b["image"], jax.Array)
        np.testing.assert_array_equal(b["image"], batches[i]["image"])
        assert b["instruction"] == [f"x{i}", "y"]


def test_tensorflow_sees_no_accelerator():
    from evla_jax.data._tf import tf

    assert tf().config.get_visible_devices("GPU") == []
