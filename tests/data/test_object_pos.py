"""The optional per-step object_pos (issue 39's auxiliary target) through storage and the loaders:
kept by the in-memory dataset and by the RLDS writer / reader, served in batches at the drawn
frame, normalized by the transform against a NumPy transcription; datasets without it still load
(no object_pos in their batches), and a model asking for it says what to do."""

import jax
import numpy as np
import pytest

from evla_jax.actions.tokenizer import ByteTokenizer
from evla_jax.data.loader import make_dataset
from evla_jax.data.memory import MemoryDataset, make_memory_dataset
from evla_jax.data.rlds import RLDSDataset
from evla_jax.data.datasets import get_spec
from evla_jax.data.write import EpisodeWriter
from evla_jax.transforms import PolicyTransform

SIZE = 16
LENGTHS = [7, 5, 9]


def _episode(rng, t_len, obj=True):
    action = rng.normal(0.0, 0.2, (t_len, 7)).astype(np.float32)
    action[:, 6] = rng.choice([-1.0, 1.0], t_len)
    ep = dict(image=rng.integers(0, 256, (t_len, SIZE, SIZE, 3), dtype=np.uint8),
              state=rng.normal(0.1, 0.05, size=(t_len, 8)).astype(np.float32), action=action,
              language_instruction="open the drawer")
    if obj:
        ep["object_pos"] = rng.normal(0.1, 0.05, (t_len, 6)).astype(np.float32)
    return ep


def _transform(stats, head):
    return PolicyTransform(image_size=SIZE, chunk=2, action_dim=7, vocab_size=32000, max_len=160,
                           statistics=[stats], tokenizer=ByteTokenizer(), augment=None, object_pos=head)


def test_memory_batches_carry_the_frame_s_object_pos_normalized():
    rng = np.random.default_rng(0)
    eps = [_episode(rng, t) for t in LENGTHS]
    ds = MemoryDataset("evla_sim_obj", image_size=SIZE)
    for ep in eps:
        ds.add_episode(ep)
    stats = ds.statistics()
    it = make_memory_dataset(ds, batch_size=8, chunk=2, seed=1, statistics=stats, prefetch=0)
    batch = next(it)
    it.close()
    for e, t, p in zip(batch["episode_id"], batch["step"], batch["object_pos"]):
        np.testing.assert_array_equal(p, eps[e]["object_pos"][t])  # the drawn frame's own value
    lo, hi = np.asarray(stats.proprio.q01)[:3], np.asarray(stats.proprio.q99)[:3]
    for head in (3, 6):
        _, tgt = _transform(stats, head).train_batch(batch, jax.random.key(0))
        want = (2 * (batch["object_pos"].reshape(8, 2, 3) - lo) / (hi - lo) - 1).reshape(8, 6)[:, :head]
        np.testing.assert_allclose(np.asarray(tgt["object_pos"]), want, rtol=1e-5, atol=1e-6)
    _, tgt = _transform(stats, 0).train_batch(batch, jax.random.key(0))
    assert "object_pos" not in tgt  # no head: no target on the device


def test_datasets_without_it_load_and_the_head_refuses_them():
    rng = np.random.default_rng(1)
    ds = MemoryDataset("evla_sim_noobj", image_size=SIZE)
    for t in LENGTHS:
        ds.add_episode(_episode(rng, t, obj=False))
    stats = ds.statistics()
    it = make_memory_dataset(ds, batch_size=4, chunk=2, seed=0, statistics=stats, prefetch=0)
    batch = next(it)
    it.close()
    assert "object_pos" not in batch
    _transform(stats, 0).train_batch(batch, jax.random.key(0))  # training without the aux loss: as before
    with pytest.raises(KeyError, match="record_object=True"):
        _transform(stats, 3).train_batch(batch, jax.random.key(0))


def test_memory_hash_unchanged_without_object_pos():
    """Datasets collected without object_pos keep their identity (statistics caches, resumes)."""
    rng = np.random.default_rng(2)
    eps = [_episode(rng, t) for t in LENGTHS]
    a, b, c = (MemoryDataset("evla_sim_h", image_size=SIZE) for _ in range(3))
    for ep in eps:
        a.add_episode({k: v for k, v in ep.items() if k != "object_pos"})
        b.add_episode({k: v for k, v in ep.items() if k != "object_pos"})
        c.add_episode(ep)
    assert a.dataset_hash == b.dataset_hash != c.dataset_hash


def test_rlds_roundtrip_and_old_layout(tmp_path):
    pytest.importorskip("tensorflow_datasets")
    rng = np.random.default_rng(3)
    eps = [_episode(rng, t) for t in LENGTHS]
    with EpisodeWriter(str(tmp_path), "evla_sim_objrlds", SIZE, object_pos=True, encoding="png") as w:
        for ep in eps:
            w.add_episode(ep)
    with EpisodeWriter(str(tmp_path), "evla_sim_oldrlds", SIZE, encoding="png") as w:  # without it
        for ep in eps:
            w.add_episode(ep)  # an episode's object_pos is dropped by a writer that does not store it
    with pytest.raises(KeyError, match="record_object"):
        with EpisodeWriter(str(tmp_path), "evla_sim_bad", SIZE, object_pos=True) as w:
            w.add_episode({k: v for k, v in eps[0].items() if k != "object_pos"})
    new = RLDSDataset(get_spec("evla_sim_objrlds"), str(tmp_path))
    old = RLDSDataset(get_spec("evla_sim_oldrlds"), str(tmp_path))
    for i, ep in enumerate(eps):
        np.testing.assert_array_equal(new.episode(i, 2).object_pos, ep["object_pos"])
        assert old.episode(i, 2).object_pos is None
    it = make_dataset("evla_sim_objrlds", str(tmp_path), batch_size=4, chunk=2, seed=0, image_size=SIZE,
                      prefetch=0)
    batch = next(it)
    it.close()
    for e, t, p in zip(batch["episode_id"], batch["step"], batch["object_pos"]):
        np.testing.assert_array_equal(p, eps[e]["object_pos"][t])
    it = make_dataset("evla_sim_oldrlds", str(tmp_path), batch_size=4, chunk=2, seed=0, image_size=SIZE,
                      prefetch=0)
    assert "object_pos" not in next(it)
    it.close()
