"""Episodes held in memory, served by the same loader as RLDS datasets (no TensorFlow).

For runs that collect their data in-process, and for machines without TensorFlow (the GPU image):
the scripted expert's episodes (evla_jax.sim.collect) go into a MemoryDataset instead of an
EpisodeWriter, and training reads them through loader.DataIterator. Everything after storage is
the RLDS path's own code: the same episode checks and defaults (write.check_episode), chunks
(trajectory.standardize), statistics (statistics.statistics_of), sampler and batch layout. The
same episodes therefore give the same batches: bit for bit against a PNG-encoded RLDS dataset,
and up to JPEG's loss against a JPEG one (tests/data/test_memory.py).

  ds = MemoryDataset("evla_sim_real", image_size=112)
  ds.add_episode(steps)            # EpisodeWriter.add_episode's keys, checks and defaults
  stats = ds.statistics()          # DatasetStatistics (OpenVLA's dataset_statistics.json layout)
  it = make_memory_dataset([(ds, 1.0)], batch_size=64, chunk=8, seed=0, image_size=112)

Frames are kept as raw uint8 arrays (one "T S S 3" array per episode): N frames at S px take
N * S * S * 3 bytes (37.6 kB a frame at 112 px). The dataset hash (statistics cache and resume
checks) covers every action, state, joint state and instruction and a 4-pixel grid of every image;
it is an identity, not a checksum of every pixel.
"""

from __future__ import annotations

import hashlib
import json
from typing import Dict, List, Optional, Sequence, Union

import numpy as np

from evla_jax.data.datasets import DatasetSpec, get_spec
from evla_jax.data.loader import DataIterator
from evla_jax.data.statistics import DatasetStatistics, statistics_of
from evla_jax.data.trajectory import Episode, standardize
from evla_jax.data.write import check_episode

FORMAT = "evla_jax.data.memory/1"
_STEP_KEYS = ("action", "reward", "discount", "is_first", "is_last", "is_terminal")


class MemoryDataset:
    """A growing list of episodes in LIBERO's RLDS layout, as EpisodeWriter would store them.

    MemoryDataset(name, image_size, wrist=False, *, joint_dim=7, spec=None)
    name: the dataset name (its DatasetSpec comes from the registry, e.g. any "evla_sim_*");
    spec: read with this DatasetSpec instead (its name must be `name`).
    """

    def __init__(self, name: str, image_size: int, wrist: bool = False, *, joint_dim: int = 7,
                 spec: Optional[DatasetSpec] = None):
        if not name or "/" in name:
            raise ValueError(f"dataset name {name!r} must be a plain name")
        if joint_dim not in (6, 7):
            raise ValueError(f"joint_dim={joint_dim}: use 7 (LIBERO's layout) or 6 (our arm)")
        if not 8 <= int(image_size) <= 1024:
            raise ValueError(f"image_size={image_size}: use 8..1024 pixels (the stored frame size)")
        self.spec = get_spec(name) if spec is None else spec
        if self.spec.name != name:
            raise ValueError(f"spec {self.spec.name!r} given for dataset {name!r}: use spec.renamed({name!r})")
        self.name, self.image_size, self.wrist, self.joint_dim = name, int(image_size), bool(wrist), joint_dim
        self._episodes: List[dict] = []
        self._hash = hashlib.sha256(json.dumps([FORMAT, name, self.image_size, self.wrist, joint_dim]).encode())
        self.num_steps = 0

    # -- writing --------------------------------------------------------------------------------
    def add_episode(self, steps: dict, file_path: Optional[str] = None) -> None:
        """Append one episode (arrays over its T steps, the keys of evla_jax.data.write)."""
        del file_path  # the writer's episode_metadata; nothing here reads it
        e = check_episode(steps, self.image_size, self.wrist, self.joint_dim, len(self._episodes))
        t_len = e["action"].shape[0]
        text = e["language_instruction"].encode("utf-8")
        raw = {f"steps/{k}": e[k] for k in _STEP_KEYS}
        raw["steps/observation/image"] = e["image"]
        raw["steps/observation/state"] = e["state"]
        raw["steps/observation/joint_state"] = e["joint_state"]
        if self.wrist:
            raw["steps/observation/wrist_image"] = e["wrist_image"]
        if "object_pos" in e:  # optional (the simulator's training-only target); hashed below
            raw["steps/observation/object_pos"] = e["object_pos"]
        raw["steps/language_instruction"] = [text] * t_len  # one per step, as RLDS stores it
        h = self._hash
        h.update(np.int64(t_len).tobytes() + text + b"\0")
        for key in ("action", "state", "joint_state", "reward", "discount"):
            h.update(np.ascontiguousarray(e[key]).tobytes())
        if "object_pos" in e:  # only then: datasets without it keep their hash
            h.update(b"object_pos" + np.ascontiguousarray(e["object_pos"]).tobytes())
        for key in ("is_first", "is_last", "is_terminal"):
            h.update(np.packbits(e[key]).tobytes())
        for key in ("image", "wrist_image") if self.wrist else ("image",):
            h.update(np.ascontiguousarray(e[key][:, ::4, ::4]).tobytes())
        self._episodes.append(raw)
        self.num_steps += t_len

    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    @property
    def dataset_hash(self) -> str:
        return self._hash.hexdigest()

    def __len__(self) -> int:
        return self.num_episodes

    # -- reading --------------------------------------------------------------------------------
    def reader(self, spec: Optional[DatasetSpec] = None, wrist: bool = False) -> "MemoryReader":
        """A reader of the episodes added so far (a snapshot), for loader.DataIterator."""
        return MemoryReader(self, self.spec if spec is None else spec, wrist)

    def statistics(self, progress: bool = False) -> DatasetStatistics:
        """Action / proprio statistics of the episodes added so far (statistics.statistics_of)."""
        return statistics_of(self.reader(), progress)


class MemoryReader:
    """The RLDSDataset interface (num_episodes, dataset_hash, episode, numeric, image_shape,
    frames, close) over a snapshot of a MemoryDataset's episodes."""

    def __init__(self, ds: MemoryDataset, spec: DatasetSpec, wrist: bool):
        self.spec, self.wrist, self.path = spec, bool(wrist), f"<memory {ds.name}>"
        self._episodes = list(ds._episodes)
        self.num_episodes = len(self._episodes)
        self.dataset_hash = ds.dataset_hash
        self.image_size = ds.image_size
        stored = {"image", "state", "joint_state"} | ({"wrist_image"} if ds.wrist else set())
        needed = [spec.image_key] + ([spec.state_key] if spec.state_key else [])
        if self.wrist:
            if not spec.wrist_key:
                raise ValueError(f"a wrist image was asked for but DatasetSpec {spec.name!r} has "
                                 f"wrist_key=None: pass wrist=False or give the spec a wrist_key")
            needed.append(spec.wrist_key)
        missing = [f"observation/{k}" for k in needed if k not in stored]
        missing += [k for k in (spec.action_key, spec.language_key) if k not in ("action", "language_instruction")]
        if missing:
            raise KeyError(f"in-memory dataset {ds.name!r} stores observation keys {sorted(stored)} "
                           f"(and action, language_instruction), not {missing} that DatasetSpec "
                           f"{spec.name!r} reads. Make the MemoryDataset with wrist=True to keep a "
                           f"wrist image, or read it with a spec of LIBERO's keys.")

    def episode(self, episode_id: int, chunk: int) -> Episode:
        if not 0 <= episode_id < self.num_episodes:
            raise IndexError(f"episode {episode_id} of {self.num_episodes} in {self.path}")
        return standardize(self.spec, self._episodes[episode_id], chunk, episode_id, self.wrist)

    def numeric(self, episode_id: int) -> dict:
        raw = self._episodes[episode_id]
        keys = [f"steps/{self.spec.action_key}"]
        if self.spec.state_key:
            keys.append(f"steps/observation/{self.spec.state_key}")
        return {k: raw[k] for k in keys}

    def image_shape(self, wrist: bool = False) -> tuple:
        return (self.image_size, self.image_size, 3)

    def frames(self, images: Sequence[np.ndarray], size: Optional[int]) -> np.ndarray:
        """Stored frames -> "N S S 3" uint8; resized with the loader's resize (lanczos3,
        antialiased, rounded: augment.resize_like_loader) only when `size` differs."""
        x = np.stack(images)
        if size is None or size == self.image_size:
            return x
        from evla_jax.data import augment

        return np.asarray(augment.resize_like_loader(x, int(size)))

    def close(self) -> None:
        pass


def make_memory_dataset(
    datasets_with_weights,
    *,
    batch_size: int,
    chunk: int = 8,
    seed: int = 0,
    image_size: Optional[int] = None,
    shuffle_buffer: int = 10_000,
    host_index: int = 0,
    host_count: int = 1,
    resume_from: Optional[dict] = None,
    wrist: bool = False,
    shuffle: bool = True,
    num_epochs: Optional[int] = None,
    prefetch: int = 2,
    statistics: Union[None, DatasetStatistics, Sequence[DatasetStatistics], Dict] = None,
    head_repeat: int = 1,
    head_frames: int = 1,
) -> DataIterator:
    """Batches from a weighted mixture of MemoryDatasets: loader.make_dataset's stream, options and
    batch layout (see its docstring), with datasets in memory instead of RLDS folders.

    datasets_with_weights: a MemoryDataset or [(MemoryDataset, weight), ...].
    image_size: model image size S; None keeps the stored size.
    """
    if isinstance(datasets_with_weights, MemoryDataset):
        datasets_with_weights = [(datasets_with_weights, 1.0)]
    pairs = []
    for item in datasets_with_weights:
        ds, w = (item, 1.0) if isinstance(item, MemoryDataset) else item
        if not isinstance(ds, MemoryDataset):
            raise TypeError(f"make_memory_dataset takes MemoryDatasets (or (dataset, weight) pairs), "
                            f"got {type(ds).__name__}; for RLDS folders use loader.make_dataset")
        if ds.num_episodes == 0:
            raise ValueError(f"in-memory dataset {ds.name!r} holds no episodes: collect some first")
        pairs.append((ds, float(w)))
    by_name = {ds.name: ds for ds, _ in pairs}
    if len(by_name) != len(pairs):
        raise ValueError(f"dataset listed twice in the mixture: {[ds.name for ds, _ in pairs]}")

    def open_dataset(spec: DatasetSpec, wrist: bool) -> MemoryReader:
        return by_name[spec.name].reader(spec, wrist)

    return DataIterator([(ds.spec, w) for ds, w in pairs], open_dataset, "train", batch_size, chunk,
                        seed, image_size, shuffle_buffer, host_index, host_count, resume_from, wrist,
                        shuffle, num_epochs, prefetch, statistics, head_repeat, head_frames)
