"""The device-resident path (data/device.py) against the host loader as the reference: the same
frames give the same raw batch and the same transformed batch (augmentation, proprio noise,
normalization, bins, tokens, waypoint); draws follow the host stream's per-frame distribution
(mixture weights, head_repeat) within binomial bounds; bad input is refused at the boundary."""

import numpy as np
import pytest

from evla_jax.data.memory import MemoryDataset, make_memory_dataset

LENGTHS = {"evla_sim_dev_a": [9, 3, 12, 6], "evla_sim_dev_b": [7, 11, 1, 5]}
WEIGHTS = {"evla_sim_dev_a": 1.0, "evla_sim_dev_b": 3.0}
STORED, CHUNK, REPEAT, HEAD = 64, 8, 3, 2
TEXTS = ["pick up the block and place it to the left", "open the drawer", "close the drawer"]


def _episode(rng, t_len, e):
    action = rng.normal(0.0, 0.2, (t_len, 7)).astype(np.float32)
    action[:, 6] = rng.choice([-1.0, 1.0], t_len)
    return dict(image=rng.integers(0, 256, (t_len, STORED, STORED, 3), dtype=np.uint8),
                state=rng.normal(size=(t_len, 8)).astype(np.float32), action=action,
                language_instruction=TEXTS[e % 3])


@pytest.fixture(scope="module")
def setup():
    """Two in-memory datasets (stored at 64 px, the debug model's 56 px: the loader resizes), the
    debug model's transform with augmentation, proprio noise and the waypoint target on."""
    from configs.sim import get_config
    from evla_jax.actions.tokenizer import get_tokenizer
    from evla_jax.data.augment import AugmentConfig
    from evla_jax.training.trainer import model_config_from
    from evla_jax.transforms import PolicyTransform

    rng = np.random.default_rng(0)
    mem = {}
    for name, lengths in LENGTHS.items():
        ds = MemoryDataset(name, image_size=STORED)
        for e, t in enumerate(lengths):
            ds.add_episode(_episode(rng, t, e))
        mem[name] = ds
    mcfg = model_config_from(get_config("debug"))
    stats = [mem[n].statistics() for n in LENGTHS]
    transform = PolicyTransform.from_config(mcfg, stats, get_tokenizer(None), augment=AugmentConfig(),
                                            use_proprio=True, waypoint=True, proprio_noise=(0.1,) * 8)
    return mem, stats, transform, mcfg


def _loader(setup, batch_size=8, seed=0, resize=True, **kw):
    mem, stats, _, mcfg = setup
    return make_memory_dataset([(mem[n], WEIGHTS[n]) for n in LENGTHS], batch_size=batch_size, chunk=CHUNK,
                               seed=seed, image_size=mcfg.image_size if resize else None, statistics=stats,
                               prefetch=0,
                               head_repeat=REPEAT, head_frames=HEAD, **kw)


def _source(setup, batch_size=8):
    from evla_jax.data.device import DeviceFrames, DeviceSource

    it = _loader(setup)
    frames = DeviceFrames.from_loader(it, setup[2].tokenize)
    it.close()
    src = DeviceSource(frames, setup[2], seed=0, batch_size=batch_size)
    src.place(keep_host=True)
    return src


def test_gathered_and_transformed_batch_equal_the_host_path(setup):
    import jax

    from evla_jax.data.device import gather

    transform = setup[2]
    src = _source(setup)
    it = _loader(setup, seed=3)
    batches = [next(it) for _ in range(3)]
    it.close()
    fr = src.frames
    assert fr.num_frames == sum(sum(v) for v in LENGTHS.values())
    assert set(fr.frames) == {"image", "proprio", "actions", "pad_mask", "waypoint", "dataset_index",
                              "episode_id", "step", "instruction_id"}
    fused = jax.jit(lambda a, i, s: (gather(a, i), src.batch_at(a, i, s)))
    for pos, host in enumerate(batches):
        idx = np.array([fr.index_of(k, e, t) for k, e, t in
                        zip(host["dataset_index"], host["episode_id"], host["step"])], np.int32)
        raw, (obs, tg) = fused(src.arrays, idx, pos)
        for key in ("image", "proprio", "actions", "pad_mask", "waypoint", "dataset_index", "episode_id", "step"):
            np.testing.assert_array_equal(np.asarray(raw[key]), host[key], err_msg=key)
        for key, want in zip(("tokens", "token_mask", "action_start"), transform.tokenize(host["instruction"])):
            np.testing.assert_array_equal(np.asarray(raw[key]), np.asarray(want), err_msg=key)
        # the host path: TransformSource's key for batch `pos`
        h_obs, h_tg = transform.train_batch(host, jax.random.fold_in(jax.random.PRNGKey(0 + 1), pos))
        for key in ("image", "proprio"):  # augmented image, noised normalized proprio
            np.testing.assert_allclose(np.asarray(getattr(obs, key)), np.asarray(getattr(h_obs, key)),
                                       atol=2e-6, err_msg=key)
        for key in ("tokens", "token_mask", "action_start"):
            np.testing.assert_array_equal(np.asarray(getattr(obs, key)), np.asarray(getattr(h_obs, key)))
        assert obs.wrist_image is None and h_obs.wrist_image is None
        assert set(tg) == set(h_tg) == {"actions", "action_ids", "pad_mask", "waypoint"}
        np.testing.assert_allclose(np.asarray(tg["actions"]), np.asarray(h_tg["actions"]), atol=1e-6)
        np.testing.assert_allclose(np.asarray(tg["waypoint"]), np.asarray(h_tg["waypoint"]), atol=1e-6)
        np.testing.assert_array_equal(np.asarray(tg["action_ids"]), np.asarray(h_tg["action_ids"]))
        np.testing.assert_array_equal(np.asarray(tg["pad_mask"]), host["pad_mask"])
    # augmentation really ran: another step's key gives another image
    _, (obs2, _) = fused(src.arrays, idx, 99)
    assert np.abs(np.asarray(obs2.image) - np.asarray(obs.image)).max() > 0.01


def _expected(weights, head_repeat):
    """Per-frame probabilities written out from sampler.py's rule, frames in the loader's order."""
    p = []
    total_w = sum(weights.values())
    for name, lengths in LENGTHS.items():
        mult = np.concatenate([np.where(np.arange(t) < HEAD, head_repeat, 1) for t in lengths])
        p.append(weights[name] / total_w * mult / mult.sum())
    return np.concatenate(p)


def _binomial_ok(count, n, p, z=4.5):
    return abs(count - n * p) <= z * np.sqrt(n * p * (1 - p)) + 1


def test_draws_follow_the_host_streams_distribution(setup):
    import jax

    from evla_jax.data.device import sample_indices

    src = _source(setup)
    fr = src.frames
    n = 6000
    idx = np.asarray(jax.jit(sample_indices, static_argnums=2)(src.arrays, jax.random.PRNGKey(5), n))
    p = _expected(WEIGHTS, REPEAT)
    ds_of = fr.frames["dataset_index"]
    head = fr.frames["step"] < HEAD
    # the host loader's stream, the reference: the same marginals over ~whole epochs
    it = _loader(setup, batch_size=200, resize=False)  # the order does not depend on the image size
    host = [next(it) for _ in range(n // 200)]
    it.close()
    h_ds = np.concatenate([b["dataset_index"] for b in host])
    h_head = np.concatenate([b["step"] for b in host]) < HEAD
    for what, dev_mask, host_mask, p_mask in (
            ("dataset a", ds_of[idx] == 0, h_ds == 0, ds_of == 0),
            ("head frames of b", head[idx] & (ds_of[idx] == 1), h_head & (h_ds == 1), head & (ds_of == 1)),
            ("head frames", head[idx], h_head, head)):
        want = p[p_mask].sum()
        assert _binomial_ok(dev_mask.sum(), n, want), (what, dev_mask.sum(), n * want)
        assert _binomial_ok(host_mask.sum(), n, want), (what, host_mask.sum(), n * want)
    # frame by frame (Pearson chi-square over the 64 frames, df 63: P(chi2 > 120) ~ 1e-5)
    counts = np.bincount(idx, minlength=len(p))
    assert ((counts - n * p) ** 2 / (n * p)).sum() < 120
    # a dataset of weight 0 is never drawn; each step draws anew, a step twice draws the same
    arrays = dict(src.arrays, log_w=np.array([-np.inf, 0.0], np.float32))  # host_arrays' log of [0, 1]
    idx0 = np.asarray(sample_indices(arrays, jax.random.PRNGKey(1), 500))
    assert (ds_of[idx0] == 1).all()
    a0, a1 = (np.asarray(src.indices(src.arrays, s)) for s in (0, 1))
    assert not np.array_equal(a0, a1) and np.array_equal(a0, np.asarray(src.indices(src.arrays, 0)))


def test_sampling_table_by_hand():
    from evla_jax.data.device import sampling_table

    table, start, count = sampling_table([np.array([3, 1]), np.array([2])], head_repeat=2, head_frames=2)
    # dataset 0: frames 0 1 2 | 3, heads 0 1 and 3 once more; dataset 1: frames 4 5, heads 4 5 again
    assert table.tolist() == [0, 1, 2, 0, 1, 3, 3, 4, 5, 4, 5]
    assert start.tolist() == [0, 7] and count.tolist() == [7, 4]


def test_refuses_other_sources_budget_and_unknown_fields(setup):
    import ml_collections

    from evla_jax.data.device import DeviceFrames, device_source

    config = ml_collections.ConfigDict(dict(seed=0, data=dict(device_budget_gib=1e-6),
                                            train=dict(batch_size=8)))
    with pytest.raises(ValueError, match="source='memory'"):
        device_source(config, "rlds", lambda r: None, setup[2], log=lambda s: None)
    with pytest.raises(ValueError, match="device_budget_gib=0.00 after [0-9]+ frames"):
        device_source(config, "memory", lambda r: _loader(setup), setup[2], log=lambda s: None)
    it = _loader(setup)
    frames = DeviceFrames.from_loader(it, setup[2].tokenize)

    class SmallDevice:  # a device that says it holds 1 MB

        def memory_stats(self):
            return {"bytes_limit": 2**20}

    frames.check_budget(2**40, None)
    with pytest.raises(ValueError, match="over half of"):
        frames.check_budget(2**40, SmallDevice())
    real = it.batch_of
    it.batch_of = lambda picks: dict(real(picks), note="a string")
    with pytest.raises(TypeError, match="'note'"):
        DeviceFrames.from_loader(it, setup[2].tokenize)
    it.close()


def test_an_extra_per_frame_field_is_carried(setup):
    """A field the loader adds later (an auxiliary target, say) reaches the gathered batch as is."""
    import jax

    from evla_jax.data.device import DeviceFrames, gather

    it = _loader(setup)
    real = it.batch_of
    it.batch_of = lambda picks: dict(real(picks), aux=np.stack([ep.proprio[t, :2] * 10 for _, ep, t in picks]))
    frames = DeviceFrames.from_loader(it, setup[2].tokenize)
    host = real([it._mixture.next() for _ in range(5)])
    it.close()
    arrays = jax.device_put(frames.host_arrays())
    idx = np.array([frames.index_of(k, e, t) for k, e, t in
                    zip(host["dataset_index"], host["episode_id"], host["step"])])
    np.testing.assert_array_equal(np.asarray(gather(arrays, idx)["aux"]), host["proprio"][:, :2] * 10)
