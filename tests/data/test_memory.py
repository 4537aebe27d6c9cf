"""The in-memory source against the RLDS reader on the same episodes (written by EpisodeWriter,
PNG so images are lossless), and both against chunks and statistics computed here by hand."""

import json

import numpy as np
import pytest

from evla_jax.data.loader import make_dataset
from evla_jax.data.memory import MemoryDataset, make_memory_dataset
from evla_jax.data.statistics import compute_statistics
from evla_jax.data.write import EpisodeWriter

LENGTHS = {"evla_sim_mem_a": [9, 3, 12, 6, 10], "evla_sim_mem_b": [7, 11, 4]}
SIZE = 24
KEYS = ("image", "proprio", "actions", "pad_mask", "dataset_index", "episode_id", "step")


def _episode(rng, t_len, e):
    """One episode as sim.collect.run_batch hands it to a sink (LIBERO raw gripper -1/0/+1)."""
    action = rng.normal(0.0, 0.2, (t_len, 7)).astype(np.float32)
    action[:, 6] = rng.choice([-1.0, 0.0, 1.0], t_len)
    last = np.arange(t_len) == t_len - 1
    return dict(
        image=rng.integers(0, 256, (t_len, SIZE, SIZE, 3), dtype=np.uint8),
        state=rng.normal(size=(t_len, 8)).astype(np.float32),
        joint_state=rng.normal(size=(t_len, 7)).astype(np.float32),
        action=action, reward=last.astype(np.float32), discount=np.ones(t_len, np.float32),
        is_first=np.arange(t_len) == 0, is_last=last, is_terminal=last,
        language_instruction=["pick up the block and place it to the left", "open the drawer"][e % 2],
    )


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    """The same episodes in an RLDS folder and in MemoryDatasets; returns (data_dir, {name: ds}, truth)."""
    root = str(tmp_path_factory.mktemp("mem_vs_rlds"))
    rng = np.random.default_rng(0)
    memory, truth = {}, {}
    for name, lengths in LENGTHS.items():
        eps = [_episode(rng, t, e) for e, t in enumerate(lengths)]
        with EpisodeWriter(root, name, SIZE, encoding="png", episodes_per_shard=2) as w:
            for ep in eps:
                w.add_episode(ep)
        ds = MemoryDataset(name, image_size=SIZE)
        for ep in eps:
            ds.add_episode(ep)
        memory[name], truth[name] = ds, eps
    return root, memory, truth


def _hand_stats(eps):
    a = np.concatenate([ep["action"] for ep in eps]).astype(np.float64)
    a[:, 6] = 1.0 - np.clip(a[:, 6], 0.0, 1.0)  # LIBERO raw -> 1 open, 0 closed
    return a, np.concatenate([ep["state"] for ep in eps])


def test_statistics_equal_rlds_and_hand_computed(both):
    root, memory, truth = both
    for name, ds in memory.items():
        mem, rlds = ds.statistics(), compute_statistics(name, root, progress=False)
        m, r = mem.entry(), rlds.entry()
        assert {k: v for k, v in m.items() if k != "evla_dataset_hash"} == \
               {k: v for k, v in r.items() if k != "evla_dataset_hash"}
        a, p = _hand_stats(truth[name])
        for got, x in ((mem.action, a), (mem.proprio, p)):
            np.testing.assert_allclose(got.q01, np.percentile(x, 1, axis=0), rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(got.q99, np.percentile(x, 99, axis=0), rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(got.mean, x.mean(0), rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(got.std, x.std(0), rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(mem.action.mask, [True] * 6 + [False])
        assert mem.num_transitions == sum(LENGTHS[name]) and mem.num_trajectories == len(LENGTHS[name])


def test_same_batches_as_rlds_and_chunks_by_hand(both):
    root, memory, truth = both
    kw = dict(batch_size=4, chunk=8, seed=5, image_size=SIZE, shuffle_buffer=20, prefetch=0)
    names = list(LENGTHS)
    frames = sum(sum(v) for v in LENGTHS.values())
    n_batches = 2 * frames // 4 + 1  # past the end of the first epoch of both datasets
    rl = make_dataset([(names[0], 1.0), (names[1], 2.0)], root, **kw)
    me = make_memory_dataset([(memory[names[0]], 1.0), (memory[names[1]], 2.0)], **kw)
    for _ in range(n_batches):
        x, y = next(rl), next(me)
        for k in KEYS:
            np.testing.assert_array_equal(x[k], y[k], err_msg=k)
        assert x["instruction"] == y["instruction"]
        for i in range(4):
            ep = truth[names[int(y["dataset_index"][i])]][int(y["episode_id"][i])]
            t, t_len = int(y["step"][i]), len(ep["action"])
            idx = [min(t + j, t_len - 1) for j in range(8)]
            want = ep["action"][idx].copy()
            want[:, 6] = np.where(want[:, 6] > 0, 1.0 - want[:, 6], 1.0)  # raw +1 close -> 0, -1/0 -> 1
            np.testing.assert_array_equal(y["actions"][i], want)
            np.testing.assert_array_equal(y["pad_mask"][i], [t + j < t_len for j in range(8)])
            np.testing.assert_array_equal(y["image"][i], ep["image"][t])
            np.testing.assert_array_equal(y["proprio"][i], ep["state"][t])
            assert y["instruction"][i] == ep["language_instruction"]
    saved = json.loads(json.dumps(me.state()))
    rest = [next(me) for _ in range(3)]
    again = make_memory_dataset([(memory[names[0]], 1.0), (memory[names[1]], 2.0)], resume_from=saved, **kw)
    for a, b in zip(rest, [next(again) for _ in range(3)]):
        for k in KEYS:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    rl.close()


def test_resize_hash_and_errors(both):
    _, memory, truth = both
    ds = memory["evla_sim_mem_a"]
    it = make_memory_dataset(ds, batch_size=2, chunk=4, seed=0, image_size=16, prefetch=0)
    b = next(it)
    assert b["image"].shape == (2, 16, 16, 3) and b["image"].dtype == np.uint8
    same = MemoryDataset("evla_sim_mem_a", image_size=SIZE)
    for ep in truth["evla_sim_mem_a"]:
        same.add_episode(ep)
    assert same.dataset_hash == ds.dataset_hash
    same.add_episode(truth["evla_sim_mem_a"][0])
    assert same.dataset_hash != ds.dataset_hash
    with pytest.raises(ValueError, match="cannot resume"):
        make_memory_dataset(same, batch_size=2, chunk=4, resume_from=it.state())
    with pytest.raises(KeyError, match="wrist"):  # stored without a wrist camera
        make_memory_dataset(ds, batch_size=2, wrist=True)
    with pytest.raises(ValueError, match="no episodes"):
        make_memory_dataset(MemoryDataset("evla_sim_empty", 16), batch_size=2)
    with pytest.raises(ValueError, match=r"image has shape"):
        ds.reader()  # a reader is a snapshot: adding after it is fine, a bad episode is not
        MemoryDataset("evla_sim_x", 32).add_episode(truth["evla_sim_mem_a"][0])
    with pytest.raises(TypeError, match="MemoryDataset"):
        make_memory_dataset([("evla_sim_mem_a", 1.0)], batch_size=2)
