"""Training data held on the accelerator: every frame of in-memory datasets placed there once, each
batch drawn and gathered inside the jitted train step (config.data.device_resident; issue 41).

  frames = DeviceFrames.from_loader(iterator, transform.tokenize)   # the host loader's own batches
  source = DeviceSource(frames, transform, seed=0, batch_size=64)   # trainer.run fuses source.batch
                                                                    # into its step (device_step_fn)

What lives on the device (`DeviceSource.place`: one copy, replicated over the mesh):
  frames   every array field of the host loader's batch (loader.DataIterator.batch_of, so the same
           chunks, pad masks, waypoints, resized uint8 images and any field added there later), one
           row per frame of this host's episodes; the instruction strings become `instruction_id`
           "N" int32 rows of
  prompts  tokens "U L" int32, token_mask "U L" bool, action_start "U" int32: the U distinct
           instructions through the transform's own tokenize (the host path's call)
  table    "M" int32 frame ids, each frame as often as the host sampler emits it an epoch
           (head_repeat times the first head_frames of an episode, sampler.py), grouped by dataset
           (ds_start, ds_count "K" int32); log_w "K" float32, the mixture's log weights
Sampling (`sample_indices`): dataset k ~ Categorical(weights), u ~ Uniform{0 .. ds_count[k] - 1},
frame = table[ds_start[k] + u]: i.i.d. draws (with replacement) whose per-frame probability is the
host stream's (weight_k x multiplicity / dataset k's total), not its epochs: a frame is not
guaranteed to come once an epoch. The draw's key is fold_in(key(seed, tag), step), so a resumed
run draws what an uninterrupted one would; the transform's key is TransformSource's.

Then the SAME PolicyTransform.train_batch as the host path, traced into the step (augmentation,
normalization, proprio noise, bins). Must not: copy a batch from the host per step, or apply any
transform of its own.
"""

from __future__ import annotations

from typing import Callable, Dict, List, Optional

import numpy as np

from evla_jax.data.sampler import host_episodes

_TAG_DRAW = 0x44524157  # the draw's key: its own stream beside the transform's (seed + 1)
PROMPT_KEYS = ("tokens", "token_mask", "action_start")
_FIX = ("raise the budget if the device has room, collect fewer episodes or smaller images, or train "
        "from the host loader (config.data.device_resident=False)")


def sampling_table(episode_lengths: List[np.ndarray], head_repeat: int, head_frames: int):
    """(table "M" int32, ds_start "K", ds_count "K"): per dataset k, the flat frame ids of its
    episodes (lengths `episode_lengths[k]`, frames numbered across all datasets in order), the first
    min(head_frames, T) of each episode repeated head_repeat times (sampler.DatasetStream's epoch)."""
    rows, start, count, base = [], [], [], 0
    for lengths in episode_lengths:
        ids = []
        for t_len in np.asarray(lengths, np.int64):
            frame = base + np.arange(t_len)
            ids.append(frame)
            if head_repeat > 1:
                ids += [frame[:min(head_frames, t_len)]] * (head_repeat - 1)
            base += int(t_len)
        ids = np.concatenate(ids) if ids else np.zeros((0,), np.int64)
        start.append(sum(len(r) for r in rows))
        count.append(len(ids))
        rows.append(ids)
    table = np.concatenate(rows) if rows else np.zeros((0,), np.int64)
    if base >= 2**31:
        raise ValueError(f"{base} frames do not fit int32 ids: train from the host loader")
    return table.astype(np.int32), np.asarray(start, np.int32), np.asarray(count, np.int32)


def sample_indices(arrays: dict, key, batch_size: int):
    """"B" int32 frame ids drawn as the module docstring says (jittable)."""
    import jax

    k_ds, k_u = jax.random.split(key)
    ds = jax.random.categorical(k_ds, arrays["log_w"], shape=(batch_size,))
    u = jax.random.randint(k_u, (batch_size,), 0, arrays["ds_count"][ds])
    return arrays["table"][arrays["ds_start"][ds] + u]


def gather(arrays: dict, idx) -> dict:
    """The loader-layout batch of frames `idx` (jittable): every frame field, the instruction as
    its tokens (PROMPT_KEYS), which PolicyTransform.train_batch takes in place of the strings."""
    frames = arrays["frames"]
    batch = {k: v[idx] for k, v in frames.items() if k != "instruction_id"}
    tid = frames["instruction_id"][idx]
    batch.update({k: v[tid] for k, v in arrays["prompts"].items()})
    return batch


class DeviceFrames:
    """Host arrays of every frame (see the module docstring), before placement; `nbytes` is what
    the device will hold."""

    def __init__(self, frames: Dict[str, np.ndarray], prompts: Dict[str, np.ndarray],
                 instructions: List[str], table, ds_start, ds_count, weights, names):
        self.frames, self.prompts, self.instructions = frames, prompts, instructions
        self.table, self.ds_start, self.ds_count = table, ds_start, ds_count
        self.weights = np.asarray(weights, np.float64)
        self.names = list(names)
        self.num_frames = int(frames["actions"].shape[0]) if frames else 0
        arrays = list(frames.values()) + list(prompts.values()) + [table]
        self.nbytes = int(sum(a.nbytes for a in arrays))  # what the device will hold
        self._index = None

    @classmethod
    def from_loader(cls, it, tokenize: Callable, budget_bytes: Optional[float] = None) -> "DeviceFrames":
        """Every frame of this host's episodes of loader.DataIterator `it` (not iterated: its
        datasets, episode ids, head_repeat / head_frames and batch_of are read), instructions
        through `tokenize(list of str) -> (tokens, token_mask, action_start)`; raises as soon as
        the frames read pass `budget_bytes` (before the host holds them all)."""
        parts: Dict[str, list] = {}
        text_id: Dict[str, int] = {}
        lengths, held = [], 0
        for k, ds in enumerate(it.datasets):
            ls = []
            for e in host_episodes(ds.num_episodes, it.host_index, it.host_count, it.names[k]):  # the loader's
                ep = ds.episode(int(e), it.chunk)
                ls.append(len(ep))
                if not len(ep):
                    continue
                b = it.batch_of([(k, ep, t) for t in range(len(ep))])
                for key, v in b.items():
                    if v is None:  # an optional field this dataset does not have: absent on both paths
                        continue
                    if key == "instruction":
                        ids = [text_id.setdefault(s, len(text_id)) for s in v]
                        v = np.asarray(ids, np.int32)
                        key = "instruction_id"
                    elif not (isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == len(ep)):
                        raise TypeError(
                            f"loader batch field {key!r} is {type(v).__name__} "
                            f"{getattr(v, 'shape', '')}, not an array with one row per frame: the "
                            f"device-resident path carries those (and the instruction strings); "
                            f"make it an array or train with config.data.device_resident=False")
                    parts.setdefault(key, []).append(v)
                    held += v.nbytes
                if budget_bytes is not None and held > budget_bytes:
                    raise ValueError(
                        f"the device-resident data pass config.data.device_budget_gib="
                        f"{budget_bytes / 2**30:.2f} after {sum(map(len, parts.get('actions', [])))} "
                        f"frames of {it.names[k]!r}: {_FIX}")
            lengths.append(np.asarray(ls, np.int64))
        instructions = list(text_id)
        frames = {}
        for key in list(parts):
            frames[key] = np.concatenate(parts.pop(key))  # one field at a time: the host holds 2 copies at most
        n = sum(int(ls.sum()) for ls in lengths)
        ragged = {k: len(v) for k, v in frames.items() if len(v) != n}
        if ragged:
            raise ValueError(f"loader batch fields {ragged} have rows for only some of the {n} frames (a field "
                             f"present in some datasets only): give every dataset the field, or train with "
                             f"config.data.device_resident=False")
        tokens, mask, start = (np.asarray(x) for x in tokenize(instructions))
        prompts = {"tokens": tokens.astype(np.int32), "token_mask": mask.astype(bool),
                   "action_start": start.astype(np.int32)}
        table, ds_start, ds_count = sampling_table(lengths, it.head_repeat, it.head_frames)
        bad = [n for n, c, w in zip(it.names, ds_count, it.weights) if c == 0 and w > 0]
        if bad:
            raise ValueError(f"datasets {bad} have no frames on this host: drop them from the mixture")
        return cls(frames, prompts, instructions, table, ds_start, ds_count, it.weights, it.names)

    def describe(self) -> str:
        by = {k: v.nbytes for k, v in (self.frames or {}).items()}
        top = ", ".join(f"{k} {v / 2**20:.1f} MiB" for k, v in sorted(by.items(), key=lambda x: -x[1])[:3])
        return (f"{self.num_frames} frames of {len(self.names)} dataset(s), {len(self.instructions)} "
                f"instructions, {self.nbytes / 2**30:.3f} GiB on the device ({top})")

    def check_budget(self, budget_bytes: float, device=None) -> None:
        """Raise unless the arrays fit `budget_bytes` and half the device's memory where it says."""
        n = self.nbytes
        if n > budget_bytes:
            raise ValueError(
                f"the device-resident data need {n / 2**30:.2f} GiB ({self.describe()}), over "
                f"config.data.device_budget_gib={budget_bytes / 2**30:.2f}: {_FIX}")
        limit = None
        try:
            limit = (device.memory_stats() or {}).get("bytes_limit") if device is not None else None
        except Exception:  # noqa: BLE001 (CPU devices have no memory stats)
            limit = None
        if limit and n > 0.5 * limit:
            raise ValueError(
                f"the device-resident data need {n / 2**30:.2f} GiB, over half of {device}'s "
                f"{limit / 2**30:.1f} GiB (the model, its optimizer and activations need the rest): "
                f"collect fewer episodes or smaller images, or config.data.device_resident=False")

    def index_of(self, dataset_index: int, episode_id: int, step: int) -> int:
        """The flat frame id of (dataset, episode, step) (tests: the host batch's frames)."""
        if self._index is None:
            f = self.frames
            self._index = {(int(k), int(e), int(t)): i for i, (k, e, t) in
                           enumerate(zip(f["dataset_index"], f["episode_id"], f["step"]))}
        return self._index[(int(dataset_index), int(episode_id), int(step))]

    def host_arrays(self) -> dict:
        w = self.weights / self.weights.sum()
        with np.errstate(divide="ignore"):
            log_w = np.log(w).astype(np.float32)
        return {"frames": dict(self.frames), "prompts": dict(self.prompts), "table": self.table,
                "ds_start": self.ds_start, "ds_count": self.ds_count, "log_w": log_w}


class DeviceSource:
    """A trainer source whose batches are drawn on the device: trainer.run sees `batch` and builds
    one jitted program of draw + gather + transform + train step (trainer.device_step_fn), fed
    `advance()`'s arrays (placed once) every step. state() / restore() as TransformSource's."""

    kind = "device"

    def __init__(self, frames: DeviceFrames, transform, seed: int, batch_size: int, position: int = 0):
        import jax

        transform.check_datasets(frames.names)
        self.frames, self.transform, self.seed = frames, transform, int(seed)
        self.batch_size, self.position = int(batch_size), int(position)
        self.draw_key = jax.random.fold_in(jax.random.PRNGKey(self.seed), _TAG_DRAW)
        self.transform_key = jax.random.PRNGKey(self.seed + 1)  # TransformSource's
        self.arrays: Optional[dict] = None

    # -- on the device (traced inside the train step) -------------------------------------------
    def indices(self, arrays: dict, step):
        import jax

        return sample_indices(arrays, jax.random.fold_in(self.draw_key, step), self.batch_size)

    def batch_at(self, arrays: dict, idx, step):
        """(Observation, targets) of frames `idx`, through the host path's transform and key."""
        import jax

        return self.transform.train_batch(gather(arrays, idx), jax.random.fold_in(self.transform_key, step))

    def batch(self, arrays: dict, step):
        return self.batch_at(arrays, self.indices(arrays, step), step)

    # -- on the host ----------------------------------------------------------------------------
    def place(self, mesh=None, keep_host: bool = False) -> dict:
        """The arrays on the device (replicated over `mesh`, else the default device), once; the
        host copies are dropped unless `keep_host` (tests read them)."""
        if self.arrays is None:
            import jax

            host = self.frames.host_arrays()
            if mesh is not None:
                from jax.sharding import NamedSharding, PartitionSpec

                n = int(np.prod([mesh.shape[a] for a in mesh.axis_names]))
                if self.batch_size % n:
                    raise ValueError(f"batch size {self.batch_size} is not divisible by the {n} devices of the mesh")
                self.arrays = jax.device_put(host, NamedSharding(mesh, PartitionSpec()))
            else:
                self.arrays = jax.device_put(host)
            jax.block_until_ready(self.arrays)
            if not keep_host:
                self.frames.frames = self.frames.prompts = None
        return self.arrays

    def advance(self) -> dict:
        self.position += 1
        return self.place()

    def state(self) -> dict:
        return {"kind": self.kind, "position": self.position}

    def restore(self, pos: dict) -> None:
        if pos and "position" in pos:
            self.position = int(pos["position"])

    def __iter__(self):
        return self

    def __next__(self):
        raise TypeError("DeviceSource batches are drawn inside the train step (trainer.device_step_fn), "
                        "not by next(): pass it to trainer.run")


def device_source(config, kind: str, make_iterator: Callable, transform, log=print) -> DeviceSource:
    """config.data.device_resident's source (recipes/pipeline.py): the frames of the loader that
    `make_iterator(None)` opens, checked against config.data.device_budget_gib and the device."""
    import jax

    if kind != "memory":
        raise ValueError(f"config.data.device_resident=True places in-memory datasets on the device, but "
                         f"config.data.source={kind!r}: use source='memory' (episodes collected in RAM or "
                         f"passed to train_from_config(memory=...)), or device_resident=False")
    if jax.process_count() > 1:
        raise ValueError(f"config.data.device_resident=True runs on one host, this run has "
                         f"{jax.process_count()}: use device_resident=False")
    budget = float(config.data.get("device_budget_gib", 16.0)) * 2**30
    it = make_iterator(None)
    try:
        frames = DeviceFrames.from_loader(it, transform.tokenize, budget)
    finally:
        it.close()
    frames.check_budget(budget, jax.local_devices()[0])
    log(f"device-resident data: {frames.describe()}")
    return DeviceSource(frames, transform, int(config.seed), int(config.train.batch_size))
