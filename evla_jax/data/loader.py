"""The training loader: RLDS datasets (a weighted mixture) -> batches of NumPy arrays. The same
iterator serves episodes held in memory (memory.py: `make_memory_dataset`), with identical batches
for identical episodes.

  it = make_dataset([("libero_spatial_no_noops", 1.0)], data_dir, batch_size=8, chunk=8, seed=0,
                    image_size=224)
  batch = next(it)     # dict, below
  pos = it.state()     # JSON-able; make_dataset(..., resume_from=pos) continues the same stream

Batch (B = batch_size // host_count on each host):
  image        "B S S 3" uint8, decoded and resized to the model size S (NOT augmented: the
               augmentation runs on the accelerator, in evla_jax.transforms.PolicyTransform)
  wrist_image  "B S S 3" uint8, only with wrist=True
  proprio      "B 8" float32 raw; actions "B K 7" float32 RAW units, gripper-transformed
  pad_mask     "B K" bool, True where the chunk's step is a real step of the episode, False where
               the last action was repeated past the episode's end
  waypoint     "B 3" float32: where the gripper next changes, relative to now (proprio units;
               trajectory.waypoint_targets), the auxiliary target of loss.waypoint_weight
  object_pos   "B 6" float32, only when every drawn episode recorded it (the simulator's object
               and its target, m, base frame): the target of loss.object_weight, training only
  instruction  list of B str; dataset_index, episode_id, step: "B" int32

Order: trajectory transforms per episode (gripper, proprio, chunks; trajectory.py), a deterministic
resumable shuffle (sampler.py), then frame transforms (decode + resize; TensorFlow on the host,
hidden from accelerators, for RLDS; in-memory frames are raw already). `prefetch_to_device` moves
batches to the accelerator ahead of use.
"""

from __future__ import annotations

import concurrent.futures as cf
import queue
import threading
from typing import Dict, Iterator, List, Optional, Sequence, Union

import numpy as np

from evla_jax.data.datasets import PROPRIO_DIM, DatasetSpec, get_spec
from evla_jax.data.rlds import RLDSDataset
from evla_jax.data.sampler import DatasetStream, Exhausted, Mixture, host_episodes
from evla_jax.data.statistics import DatasetStatistics, dataset_key

STATE_FORMAT = "evla_jax.data.loader/1"


def _normalize_specs(specs_with_weights):
    if isinstance(specs_with_weights, (str, DatasetSpec)):
        specs_with_weights = [(specs_with_weights, 1.0)]
    out = []
    for item in specs_with_weights:
        spec, w = (item, 1.0) if isinstance(item, (str, DatasetSpec)) else item
        out.append((get_spec(spec), float(w)))
    names = [s.name for s, _ in out]
    if len(set(names)) != len(names):
        raise ValueError(f"dataset listed twice in the mixture: {names}")
    return out


class DataIterator:
    """Iterator of batches with a resumable position; see the module docstring."""

    def __init__(self, specs, open_dataset, split, batch_size, chunk, seed, image_size, shuffle_buffer,
                 host_index, host_count, resume_from, wrist, shuffle, num_epochs, prefetch,
                 statistics, head_repeat: int = 1, head_frames: int = 1):
        """`open_dataset(spec, wrist)` opens one dataset: an RLDSDataset (make_dataset) or a
        memory.MemoryDataset reader (memory.make_memory_dataset). Either gives num_episodes,
        dataset_hash, episode(i, chunk) -> trajectory.Episode, image_shape(wrist),
        frames(stored images, size) -> "N S S 3" uint8 and close()."""
        pairs = _normalize_specs(specs)
        self.specs: List[DatasetSpec] = [s for s, _ in pairs]
        self.weights = [w for _, w in pairs]
        self.names = [s.name for s in self.specs]
        if batch_size % host_count:
            raise ValueError(f"batch_size={batch_size} (global) is not divisible by host_count={host_count}")
        self.batch_size, self.chunk, self.seed = batch_size // host_count, int(chunk), int(seed)
        self.image_size, self.wrist = image_size, bool(wrist)
        self.head_repeat, self.head_frames = int(head_repeat), int(head_frames)
        self.host_index, self.host_count = int(host_index), int(host_count)
        self.datasets = [open_dataset(s, self.wrist) for s in self.specs]
        self.hashes = [dataset_key(s, d.dataset_hash) for s, d in zip(self.specs, self.datasets)]
        if statistics is not None:
            self._check_statistics(statistics)
        self._config = {
            "format": STATE_FORMAT, "names": self.names, "hashes": self.hashes,
            "weights": self.weights, "seed": self.seed, "split": split, "chunk": self.chunk,
            "shuffle_buffer": int(shuffle_buffer), "shuffle": bool(shuffle),
            "host_index": self.host_index, "host_count": self.host_count,
        }
        if head_repeat != 1:  # only then, so streams saved before the option still resume
            self._config["head_repeat"], self._config["head_frames"] = int(head_repeat), int(head_frames)
        state = self._check_resume(resume_from) if resume_from is not None else None
        self._executor = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="evla-data-block")
        # Each dataset's block holds its share of the shuffle buffer (frames are drawn from it at
        # that rate), so the frames held in memory total about shuffle_buffer (x2 with the next
        # block read ahead).
        share = np.asarray(self.weights, np.float64) / max(sum(self.weights), 1e-12)
        streams = []
        for k, ds in enumerate(self.datasets):
            ids = host_episodes(ds.num_episodes, self.host_index, self.host_count, ds.spec.name)
            streams.append(DatasetStream(
                load=lambda i, ds=ds: ds.episode(i, self.chunk), episode_ids=ids, seed=self.seed,
                dataset_index=k, shuffle_buffer=max(1, int(round(shuffle_buffer * share[k]))), shuffle=shuffle,
                num_epochs=num_epochs, state=state["streams"][k] if state else None,
                executor=self._executor, head_repeat=head_repeat,
                head_frames=head_frames))
        self._mixture = Mixture(streams, self.weights, self.seed, state["frames"] if state else 0)
        self._batches = int(state["batches"]) if state else 0
        self._state = self._snapshot()
        stored = [ds.image_shape(wrist=False) for ds in self.datasets]
        if wrist:
            stored += [ds.image_shape(wrist=True) for ds in self.datasets]
        if image_size is None and len(set(stored)) != 1:
            raise ValueError(f"image_size=None keeps the stored sizes, but they differ: {stored}; "
                             f"give image_size")
        # Resizing only where the stored size is not the model's (a fixed size is known up front).
        self._needs_resize = [image_size is not None and shape != (image_size, image_size, 3)
                              for shape in stored]
        self._prefetch = int(prefetch)
        self._queue: Optional[queue.Queue] = None
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None

    # -- checks ---------------------------------------------------------------------------------
    def _check_statistics(self, statistics) -> None:
        if isinstance(statistics, DatasetStatistics):
            statistics = [statistics]
        if isinstance(statistics, dict):
            missing = [n for n in self.names if n not in statistics]
            if missing:
                raise KeyError(f"no statistics for datasets {missing}; the statistics given hold "
                               f"{sorted(statistics)}: compute them for every dataset of the mixture "
                               f"(evla_jax.data.load_or_compute_statistics, as train.py does)")
            statistics = [statistics[n] for n in self.names]
        if len(statistics) != len(self.names):
            raise ValueError(f"{len(statistics)} statistics for {len(self.names)} datasets {self.names}")
        for st, spec, h in zip(statistics, self.specs, self.hashes):
            st.check(name=spec.name, action_dim=spec.action_dim, proprio_dim=PROPRIO_DIM, dataset_hash=h)

    def _check_resume(self, state: dict) -> dict:
        if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
            raise ValueError(f"resume_from is not a loader state ({STATE_FORMAT}): {str(state)[:200]}")
        for key, value in self._config.items():
            if state.get(key) != value:
                raise ValueError(
                    f"cannot resume: the saved stream has {key}={state.get(key)!r}, this call has "
                    f"{value!r}. Resume with the same datasets, seed and settings (or start fresh)."
                )
        return state

    # -- iteration ------------------------------------------------------------------------------
    def _snapshot(self) -> dict:
        return dict(self._config, batches=self._batches, **self._mixture.state())

    def state(self) -> dict:
        """Position after the last batch returned by next(): JSON-able, for checkpoints."""
        return self._state

    def _decode(self, picks, wrist: bool) -> np.ndarray:
        n = len(self.datasets)
        out = [None] * len(picks)
        for k in sorted({k for k, _, _ in picks}):
            rows = [i for i, (kk, _, _) in enumerate(picks) if kk == k]
            blobs = [(picks[i][1].wrist_images if wrist else picks[i][1].images)[picks[i][2]] for i in rows]
            size = self.image_size if self._needs_resize[k + n * wrist] else None
            for i, im in zip(rows, self.datasets[k].frames(blobs, size)):
                out[i] = im
        return np.stack(out)

    def _make_batch(self) -> dict:
        picks = [self._mixture.next() for _ in range(self.batch_size)]
        self._batches += 1
        return self.batch_of(picks)

    def batch_of(self, picks) -> dict:
        """The batch of the frames `picks` [(dataset_index, Episode, step), ...], in the layout of
        the module docstring; data/device.py builds its device-resident frames with it."""
        batch = {
            "image": self._decode(picks, wrist=False),
            "proprio": np.stack([ep.proprio[t] for _, ep, t in picks]),
            "actions": np.stack([ep.chunks[t] for _, ep, t in picks]),
            "pad_mask": np.stack([ep.pad_mask[t] for _, ep, t in picks]),
            "waypoint": np.stack([ep.waypoints[t] if ep.waypoints is not None else np.zeros(3, np.float32)
                                  for _, ep, t in picks]),
            "instruction": [ep.instructions[t].decode("utf-8") for _, ep, t in picks],
            "dataset_index": np.array([k for k, _, _ in picks], np.int32),
            "episode_id": np.array([ep.episode_id for _, ep, _ in picks], np.int32),
            "step": np.array([t for _, _, t in picks], np.int32),
        }
        if self.wrist:
            batch["wrist_image"] = self._decode(picks, wrist=True)
        if all(ep.object_pos is not None for _, ep, _ in picks):  # training only (loss.object_weight)
            batch["object_pos"] = np.stack([ep.object_pos[t] for _, ep, t in picks])
        return batch

    def _produce(self) -> None:
        try:
            while not self._stop.is_set():
                batch = self._make_batch()
                self._queue.put((batch, self._snapshot()))
        except Exhausted:
            self._queue.put(StopIteration())
        except BaseException as e:  # noqa: BLE001  (re-raised in the consumer)
            self._queue.put(e)

    def __iter__(self) -> "DataIterator":
        return self

    def __next__(self) -> dict:
        if self._prefetch <= 0:
            try:
                batch = self._make_batch()
            except Exhausted:
                raise StopIteration from None
            self._state = self._snapshot()
            return batch
        if self._thread is None:
            self._queue = queue.Queue(maxsize=self._prefetch)
            self._thread = threading.Thread(target=self._produce, name="evla-data", daemon=True)
            self._thread.start()
        item = self._queue.get()
        if isinstance(item, BaseException):
            self._queue.put(item)  # later calls see the same end
            raise item
        batch, self._state = item
        return batch

    def close(self) -> None:
        self._stop.set()
        if self._queue is not None:
            while self._thread is not None and self._thread.is_alive():
                try:
                    self._queue.get(timeout=0.1)
                except queue.Empty:
                    pass
        self._executor.shutdown(wait=True, cancel_futures=True)
        for ds in self.datasets:
            ds.close()


def make_dataset(
    specs_with_weights,
    data_dir: Union[str, Dict[str, str]],
    split: str = "train",
    *,
    batch_size: int,
    chunk: int = 8,
    seed: int = 0,
    image_size: Optional[int] = 224,
    shuffle_buffer: int = 10_000,
    host_index: int = 0,
    host_count: int = 1,
    resume_from: Optional[dict] = None,
    wrist: bool = False,
    shuffle: bool = True,
    num_epochs: Optional[int] = None,
    prefetch: int = 2,
    statistics: Union[None, DatasetStatistics, Sequence[DatasetStatistics], dict] = None,
    head_repeat: int = 1,
    head_frames: int = 1,
) -> DataIterator:
    """Batches from a weighted mixture of RLDS datasets; see the module docstring.

    specs_with_weights: a name / DatasetSpec, or [(name or DatasetSpec, weight), ...].
    data_dir: the folder holding <name>/<version>/ (or {name: folder}).
    batch_size: the GLOBAL batch; each host yields batch_size // host_count examples.
    image_size: model image size S; None keeps the stored size (PolicyTransform then resizes).
    shuffle_buffer: frames mixed together (one block of episodes; sampler.py), split over the
        datasets by weight.
    weights are per-frame probabilities. OpenVLA's balance_weights=True is weight x the dataset's
        num_transitions (in its DatasetStatistics).
    statistics: if given, checked against the datasets (name, dims, data hash).
    num_epochs: None repeats forever; n stops when any dataset has been read n times.
    head_repeat, head_frames: r > 1 emits the first head_frames frames of each episode r times an
        epoch (sampler.py); 1 (default) every frame once.
    """
    names = [s.name for s, _ in _normalize_specs(specs_with_weights)]
    dirs = data_dir if isinstance(data_dir, dict) else {n: data_dir for n in names}
    missing = [n for n in names if n not in dirs]
    if missing:
        raise KeyError(f"data_dir has no folder for {missing}; it maps {sorted(dirs)}")

    def open_dataset(spec: DatasetSpec, wrist: bool) -> RLDSDataset:
        return RLDSDataset(spec, dirs[spec.name], split, wrist)

    return DataIterator(specs_with_weights, open_dataset, split, batch_size, chunk, seed, image_size,
                        shuffle_buffer, host_index, host_count, resume_from, wrist, shuffle,
                        num_epochs, prefetch, statistics, head_repeat, head_frames)


def prefetch_to_device(iterator: Iterator[dict], size: int = 2, sharding=None) -> Iterator[dict]:
    """Yield the iterator's batches already on the accelerator (`sharding`: a jax Sharding or
    None for the default device), `size` batches ahead. Lists (instruction) stay on the host."""
    import collections

    import jax

    multihost = sharding is not None and jax.process_count() > 1

    def put_one(v):
        if not isinstance(v, np.ndarray):
            return v
        if multihost:  # each host holds its own rows of the global batch
            return jax.make_array_from_process_local_data(sharding, v)
        return jax.device_put(v, sharding)

    def put(batch):
        return {k: put_one(v) for k, v in batch.items()}

    buf = collections.deque()
    it = iter(iterator)
    for batch in it:
        buf.append(put(batch))
        if len(buf) > size:
            yield buf.popleft()
    while buf:
        yield buf.popleft()
