"""Open one RLDS dataset written by tensorflow-datasets and read its episodes by index.

Metadata (features, splits, shard files) comes from `tfds.builder_from_directory` on the published
layout data_dir/<name>/<version>/ (e.g. libero_spatial_no_noops/1.0.0/: dataset_info.json,
features.json, <name>-train.tfrecord-00000-of-00016 ...). Episodes are then read by index straight
from the TFRecord shards (a small offset index built by reading record headers): the loader needs
random access to shuffle whole episodes reproducibly and to resume a stream without re-reading it,
and `tfds.data_source` only reads array_record files, not the TFRecords LIBERO is published in.
Images stay encoded bytes in an Episode; the loader decodes only the frames it draws, after the
shuffle, through `RLDSDataset.frames` (TensorFlow's decode + resize).

A missing folder, a feature spec without the keys a DatasetSpec needs, or shards that disagree with
dataset_info.json raise with the path, what was found and the fix.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import re
import struct
import threading
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from evla_jax.data._tf import tf as _tf
from evla_jax.data._tf import tfds as _tfds
from evla_jax.data.datasets import DatasetSpec
from evla_jax.data.trajectory import Episode, standardize

_VERSION_RE = re.compile(r"^\d+\.\d+\.\d+$")


def resolve_path(data_dir: str, spec: DatasetSpec) -> str:
    """data_dir/name/version (the highest version when spec.version is None), with clear errors."""
    if not os.path.isdir(data_dir):
        raise FileNotFoundError(
            f"data_dir {data_dir!r} does not exist: pass the folder that holds the dataset folders "
            f"(e.g. the one containing {spec.name}/1.0.0/)"
        )
    root = os.path.join(data_dir, spec.name)
    if not os.path.isdir(root):
        found = sorted(d for d in os.listdir(data_dir) if not d.startswith("."))
        raise FileNotFoundError(
            f"no dataset folder {root!r}. Folders in {data_dir!r}: {found}. Download or write the "
            f"dataset there (layout {spec.name}/<version>/dataset_info.json), or fix the name."
        )
    if spec.version is not None:
        versions = [spec.version]
    else:
        versions = sorted(
            (v for v in os.listdir(root) if _VERSION_RE.match(v)),
            key=lambda v: tuple(int(x) for x in v.split(".")),
        )
    for v in reversed(versions):
        path = os.path.join(root, v)
        if os.path.isfile(os.path.join(path, "dataset_info.json")):
            return path
    raise FileNotFoundError(
        f"{root!r} holds no finished tfds dataset (no <version>/dataset_info.json among "
        f"{sorted(os.listdir(root))}); a half-written or moved dataset? Rewrite it, or set the "
        f"DatasetSpec's version."
    )


def _flatten(tree, prefix="") -> Dict[str, object]:
    out = {}
    for k, v in tree.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "/"))
        else:
            out[key] = v
    return out


def _index_tfrecord(path: str) -> List[Tuple[int, int]]:
    """(offset, length) of every record of an uncompressed TFRecord file, from its headers only."""
    out = []
    with _open(path) as f:
        pos = 0
        while True:
            head = f.read(12)
            if not head:
                break
            if len(head) < 12:
                raise IOError(f"{path} is truncated at byte {pos}: rewrite or re-download the shard")
            (n,) = struct.unpack("<Q", head[:8])
            out.append((pos + 12, n))
            pos += 12 + n + 4
            f.seek(pos)
    return out


def _open(path: str):
    if "://" in path:
        return _tf().io.gfile.GFile(path, "rb")
    return open(path, "rb")


@functools.lru_cache(maxsize=None)
def _decoder(size: Optional[int]):
    """encoded images -> "N S S 3" uint8 (dlimp's resize_image: lanczos3, antialiased, rounded);
    size None keeps the stored size. One tf.function per size, built once per process."""
    tf = _tf()

    def one(x):
        im = tf.io.decode_image(x, channels=3, expand_animations=False)
        if size is None:
            return im
        r = tf.image.resize(im, (size, size), method="lanczos3", antialias=True)
        return tf.cast(tf.clip_by_value(tf.round(r), 0, 255), tf.uint8)

    spec = tf.TensorSpec([size, size, 3] if size else [None, None, 3], tf.uint8)

    @tf.function(input_signature=[tf.TensorSpec([None], tf.string)])
    def decode(b):
        return tf.map_fn(one, b, fn_output_signature=spec)

    return lambda blobs: decode(tf.constant(blobs)).numpy()


class RLDSDataset:
    """One split of one RLDS dataset: metadata, validation, and episodes by index."""

    def __init__(self, spec: DatasetSpec, data_dir: str, split: str = "train", wrist: bool = False):
        self.spec, self.split, self.wrist = spec, split, wrist
        self.path = resolve_path(data_dir, spec)
        tfds = _tfds()
        self.builder = tfds.builder_from_directory(self.path)
        info = self.builder.info
        if split not in info.splits:
            raise ValueError(f"{self.path} has splits {list(info.splits)}, not {split!r}")
        fmt = str(getattr(info, "file_format", "tfrecord") or "tfrecord").lower()
        if "tfrecord" not in fmt:
            raise NotImplementedError(
                f"{self.path} is stored as {fmt}; this reader handles TFRecord (as LIBERO and "
                f"evla_jax.data.write produce). Convert it with `tfds convert_format`."
            )
        self._layout = self._validate(_flatten(info.features.get_serialized_info()))
        split_info = info.splits[split]
        self.files = [os.fspath(p) for p in split_info.filepaths]
        self.shard_lengths = [int(n) for n in split_info.shard_lengths]
        self.num_episodes = int(sum(self.shard_lengths))
        self._records: Optional[List[Tuple[int, int, int]]] = None  # (file, offset, length)
        self._handles: Dict[int, object] = {}
        self._lock = threading.Lock()  # the loader reads the next block on a background thread
        self.dataset_hash = self._hash(split_info)

    # -- validation -----------------------------------------------------------------------------
    def needed_keys(self) -> List[str]:
        s = self.spec
        keys = [f"steps/observation/{s.image_key}", f"steps/{s.action_key}", f"steps/{s.language_key}"]
        if s.state_key:
            keys.append(f"steps/observation/{s.state_key}")
        if self.wrist:
            if not s.wrist_key:
                raise ValueError(
                    f"a wrist image was asked for but DatasetSpec {s.name!r} has wrist_key=None: "
                    f"pass wrist=False or give the spec a wrist_key"
                )
            keys.append(f"steps/observation/{s.wrist_key}")
        return keys

    def _validate(self, flat: Dict[str, object]) -> Dict[str, Tuple[str, tuple]]:
        needed = self.needed_keys()
        missing = [k for k in needed if k not in flat]
        if missing:
            raise KeyError(
                f"dataset {self.path} has no {missing} in its feature spec. It has "
                f"{sorted(flat)}. Use a DatasetSpec whose keys match (image_key, wrist_key, "
                f"state_key, action_key, language_key), or rewrite the dataset in LIBERO's layout "
                f"(evla_jax.data.write)."
            )
        layout = {}
        tf = _tf()
        for key in needed:
            info = flat[key]
            d = tf.as_dtype(getattr(info, "tf_dtype", None) or info.dtype)
            kind = "bytes" if d == tf.string else ("float" if d.is_floating else "int")
            shape = tuple(info.shape)
            layout[key] = (kind, shape[1:])
        okey = "steps/observation/object_pos"  # optional: the simulator's training-only target
        if okey in flat:
            layout[okey] = ("float", tuple(flat[okey].shape)[1:])
        akey = f"steps/{self.spec.action_key}"
        if layout[akey][0] != "float" or layout[akey][1] != (self.spec.action_dim,):
            raise ValueError(
                f"{self.path}: {akey} is {layout[akey]}, the spec needs float ({self.spec.action_dim},)"
            )
        return layout

    def _hash(self, split_info) -> str:
        h = hashlib.sha256()
        h.update(json.dumps([self.spec.name, os.path.basename(self.path), self.split]).encode())
        with open(os.path.join(self.path, "features.json"), "rb") as f:
            h.update(f.read())
        h.update(json.dumps([self.shard_lengths, int(split_info.num_bytes)]).encode())
        for p in self.files:
            size = os.path.getsize(p) if "://" not in p else _tf().io.gfile.stat(p).length
            h.update(f"{os.path.basename(p)}:{size}".encode())
        return h.hexdigest()

    def image_shape(self, wrist: bool = False) -> tuple:
        """Stored (H, W, 3) of the primary (or wrist) image; None entries when not fixed."""
        key = self.spec.wrist_key if wrist else self.spec.image_key
        feat = self.builder.info.features["steps"]["observation"][key]
        return tuple(feat.shape)

    # -- reading --------------------------------------------------------------------------------
    def _build_index(self) -> None:
        recs = []
        for i, (path, n) in enumerate(zip(self.files, self.shard_lengths)):
            idx = _index_tfrecord(path)
            if len(idx) != n:
                raise IOError(
                    f"{path} holds {len(idx)} records but dataset_info.json says {n}: the shard is "
                    f"incomplete or replaced; rewrite or re-download the dataset"
                )
            recs.extend((i, off, ln) for off, ln in idx)
        self._records = recs

    def read_raw(self, episode_id: int) -> bytes:
        if not 0 <= episode_id < self.num_episodes:
            raise IndexError(f"episode {episode_id} of {self.num_episodes} in {self.path}")
        with self._lock:
            if self._records is None:
                self._build_index()
            fi, off, ln = self._records[episode_id]
            f = self._handles.get(fi)
            if f is None:
                f = self._handles[fi] = _open(self.files[fi])
            f.seek(off)
            return f.read(ln)

    def parse(self, raw: bytes, keys: Optional[Sequence[str]] = None) -> dict:
        """Serialized tf.train.Example -> {flat key: np.ndarray or list of bytes}."""
        ex = _tf().train.Example.FromString(raw)
        feats = ex.features.feature
        out = {}
        for key in keys or self._layout:
            kind, inner = self._layout[key]
            f = feats[key]
            if kind == "bytes":
                out[key] = list(f.bytes_list.value)
            elif kind == "float":
                out[key] = np.asarray(f.float_list.value, dtype=np.float32).reshape((-1,) + inner)
            else:
                out[key] = np.asarray(f.int64_list.value).reshape((-1,) + inner)
        return out

    def episode(self, episode_id: int, chunk: int) -> Episode:
        raw = self.parse(self.read_raw(episode_id))
        return standardize(self.spec, raw, chunk, episode_id, self.wrist)

    def frames(self, blobs: Sequence[bytes], size: Optional[int]) -> np.ndarray:
        """Encoded images of drawn frames -> "N S S 3" uint8, resized to `size` (None: as stored)."""
        return _decoder(size)(list(blobs))

    def numeric(self, episode_id: int) -> dict:
        """Only the action / state arrays of an episode (for statistics)."""
        s = self.spec
        keys = [f"steps/{s.action_key}"] + ([f"steps/observation/{s.state_key}"] if s.state_key else [])
        return self.parse(self.read_raw(episode_id), keys)

    def close(self) -> None:
        for f in self._handles.values():
            f.close()
        self._handles.clear()

