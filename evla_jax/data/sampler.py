"""Deterministic, resumable frame order over one dataset and over a weighted mixture of datasets.

The stream is a pure function of (seed, data, position), so a checkpoint can store the position as
a few integers (`state()`, JSON-able) and a resumed run continues with exactly the frames it would
have seen. How:

- Each epoch, a dataset's episodes (this host's share) are permuted with a key (seed, dataset,
  epoch). The permuted list is cut into blocks: consecutive episodes until the block holds at
  least `shuffle_buffer` frames.
- A block's frames are emitted in a random permutation keyed by (seed, dataset, epoch, block
  start). This stands in for tf.data's shuffle buffer (it mixes about as many frames), but its
  position is (epoch, block_start, emitted) instead of the buffer's contents.
- `head_repeat` r > 1 emits the first `head_frames` frames of every episode r times per epoch
  instead of once (at the reset the arm's pose is the same in every layout, so only the image tells
  where to go: docs/learning.md 2.5); the copies are shuffled with the rest of the block.
- A mixture draws each frame's dataset from the weights with a key (seed, frame // 1024).
- Per-host sharding: host h of n reads the episodes with index % n == h of every dataset.

The next block is read on a background thread while the current one is emitted. Pure NumPy; the
episode loader is passed in (rlds.RLDSDataset.episode), so this file knows nothing of TensorFlow.
"""

from __future__ import annotations

import concurrent.futures as cf
from typing import Callable, List, Optional, Sequence, Tuple

import numpy as np

from evla_jax.data.trajectory import Episode

_MIX_CHUNK = 1024
_TAG_EPOCH, _TAG_BLOCK, _TAG_MIX = 0x45504F, 0x424C4B, 0x4D4958


class Exhausted(Exception):
    """A dataset ran out of epochs (num_epochs was set)."""


class DatasetStream:
    """Frames (episode, step) of one dataset in the order described in the module docstring."""

    def __init__(
        self,
        load: Callable[[int], Episode],
        episode_ids: Sequence[int],
        seed: int,
        dataset_index: int,
        shuffle_buffer: int,
        shuffle: bool = True,
        num_epochs: Optional[int] = None,
        state: Optional[dict] = None,
        executor: Optional[cf.Executor] = None,
        head_repeat: int = 1,
        head_frames: int = 1,
    ):
        if len(episode_ids) == 0:
            raise ValueError(f"dataset {dataset_index} has no episodes for this host")
        self.load, self.ids = load, np.asarray(episode_ids, dtype=np.int64)
        self.seed, self.k = int(seed), int(dataset_index)
        self.buffer = max(1, int(shuffle_buffer))
        self.shuffle, self.num_epochs = shuffle, num_epochs
        for name, v in (("head_repeat", head_repeat), ("head_frames", head_frames)):
            if int(v) != v or v < 1:
                raise ValueError(f"{name}={v!r}: use an integer >= 1")
        self.head_repeat, self.head_frames = int(head_repeat), int(head_frames)
        self.epoch, self.block_start, self.emitted = 0, 0, 0
        if state is not None:
            self.epoch, self.block_start = int(state["epoch"]), int(state["block_start"])
            self.emitted = int(state["emitted"])
        self._executor = executor
        self._order_epoch, self._order = -1, None
        self._block = None  # (episodes, frames, next_start)
        self._pending = None  # (epoch, start, future)

    def state(self) -> dict:
        return {"epoch": self.epoch, "block_start": self.block_start, "emitted": self.emitted}

    def _epoch_order(self, epoch: int) -> np.ndarray:
        if self._order_epoch != epoch:
            ids = self.ids
            if self.shuffle:
                rng = np.random.default_rng([self.seed, _TAG_EPOCH, self.k, epoch])
                ids = ids[rng.permutation(len(ids))]
            self._order_epoch, self._order = epoch, ids
        return self._order

    def _build(self, epoch: int, start: int):
        order = self._epoch_order(epoch)
        episodes, n = [], 0
        i = start
        while i < len(order) and n < self.buffer:
            ep = self.load(int(order[i]))
            episodes.append(ep)
            n += len(ep)
            i += 1
        frames = np.concatenate(
            [np.stack([np.full(len(e), j), np.arange(len(e))], 1) for j, e in enumerate(episodes)]
        ) if n else np.zeros((0, 2), np.int64)
        if self.head_repeat > 1 and n:
            heads = [min(self.head_frames, len(e)) for e in episodes]
            extra = np.concatenate([np.stack([np.full(m, j), np.arange(m)], 1) for j, m in enumerate(heads)])
            frames = np.concatenate([frames] + [extra] * (self.head_repeat - 1))
        if self.shuffle:
            rng = np.random.default_rng([self.seed, _TAG_BLOCK, self.k, epoch, start])
            frames = frames[rng.permutation(len(frames))]
        return episodes, frames, i

    def _next_position(self, epoch: int, next_start: int) -> Tuple[int, int]:
        if next_start >= len(self.ids):
            return epoch + 1, 0
        return epoch, next_start

    def _prefetch(self, epoch: int, start: int) -> None:
        if self._executor is None or (self.num_epochs is not None and epoch >= self.num_epochs):
            return
        self._pending = (epoch, start, self._executor.submit(self._build, epoch, start))

    def _current(self):
        if self._block is None:
            if self.num_epochs is not None and self.epoch >= self.num_epochs:
                raise Exhausted(self.k)
            p = self._pending
            if p is not None and p[0] == self.epoch and p[1] == self.block_start:
                self._block = p[2].result()
            else:
                self._block = self._build(self.epoch, self.block_start)
            self._pending = None
            self._prefetch(*self._next_position(self.epoch, self._block[2]))
        return self._block

    def next(self) -> Tuple[Episode, int]:
        empty_blocks = 0
        while True:
            episodes, frames, next_start = self._current()
            if self.emitted < len(frames):
                j, t = frames[self.emitted]
                self.emitted += 1
                return episodes[int(j)], int(t)
            empty_blocks = empty_blocks + 1 if len(frames) == 0 else 0
            if empty_blocks > len(self.ids):
                raise ValueError(f"dataset {self.k}: every episode of this host has zero steps")
            self.epoch, self.block_start = self._next_position(self.epoch, next_start)
            self.emitted, self._block = 0, None


class Mixture:
    """Weighted mixture of DatasetStreams; frame n's dataset is a pure function of (seed, n)."""

    def __init__(self, streams: List[DatasetStream], weights: Sequence[float], seed: int, frames: int = 0):
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (len(streams),) or np.any(w < 0) or not np.any(w > 0):
            raise ValueError(f"weights {list(weights)} must be one non-negative number per dataset, not all 0")
        self.streams, self.p, self.seed = streams, w / w.sum(), int(seed)
        self.frames = int(frames)
        self._chunk_id, self._chunk = -1, None

    def choice(self, n: int) -> int:
        if len(self.streams) == 1:
            return 0
        c = n // _MIX_CHUNK
        if c != self._chunk_id:
            rng = np.random.default_rng([self.seed, _TAG_MIX, c])
            self._chunk_id, self._chunk = c, rng.choice(len(self.streams), _MIX_CHUNK, p=self.p)
        return int(self._chunk[n % _MIX_CHUNK])

    def next(self) -> Tuple[int, Episode, int]:
        k = self.choice(self.frames)
        ep, t = self.streams[k].next()
        self.frames += 1
        return k, ep, t

    def state(self) -> dict:
        return {"frames": self.frames, "streams": [s.state() for s in self.streams]}


def host_episodes(num_episodes: int, host_index: int, host_count: int, name: str = "") -> np.ndarray:
    """The episode ids host `host_index` of `host_count` reads (index % host_count == host_index)."""
    if not 0 <= host_index < host_count:
        raise ValueError(f"host_index={host_index} is outside 0..host_count-1={host_count - 1}")
    if num_episodes < host_count:  # raised on every host alike, not only on the empty ones
        raise ValueError(
            f"dataset {name!r} has {num_episodes} episodes, fewer than host_count={host_count}: "
            f"every host needs at least one; use fewer hosts for this dataset or drop it"
        )
    return np.arange(host_index, num_episodes, host_count)
