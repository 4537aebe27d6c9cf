"""Lazy safetensors reading and streaming safetensors writing, in NumPy (bf16 through ml_dtypes).

The file format (https://huggingface.co/docs/safetensors): 8 bytes little-endian header length N,
N bytes of JSON {name: {"dtype", "shape", "data_offsets": [begin, end]}, "__metadata__": {...}},
then the raw little-endian tensor bytes (offsets relative to the end of the header).

    reader = open_checkpoint(hf_dir)          # one file, or shards + model.safetensors.index.json
    reader.keys(); reader.shape(k); reader.dtype(k)
    x = reader.get(k)                         # np.memmap view: nothing is read until used
    write_sharded(out_dir, items, max_shard_bytes=5 << 30)   # items: (name, shape, dtype, fn)

Reading maps the files (np.memmap), so a 15 GB checkpoint never sits in memory at once; writing
calls each item's producer only when its bytes are due, so a 7B export holds one tensor at a time.
Files are written atomically (temp name in the same folder, then os.replace).
This file knows nothing of models or key layouts.
"""

from __future__ import annotations

import json
import os
import struct
from typing import Callable, Iterable, Iterator, NamedTuple, Sequence

import ml_dtypes
import numpy as np

from evla_jax.atomic import write_json_atomic

_DTYPES = {
    "F64": np.dtype(np.float64), "F32": np.dtype(np.float32), "F16": np.dtype(np.float16),
    "BF16": np.dtype(ml_dtypes.bfloat16), "I64": np.dtype(np.int64), "I32": np.dtype(np.int32),
    "I16": np.dtype(np.int16), "I8": np.dtype(np.int8), "U8": np.dtype(np.uint8),
    "BOOL": np.dtype(np.bool_), "F8_E4M3": np.dtype(ml_dtypes.float8_e4m3fn),
    "F8_E5M2": np.dtype(ml_dtypes.float8_e5m2),
}
_CODES = {v: k for k, v in _DTYPES.items()}
INDEX_NAME = "model.safetensors.index.json"
SINGLE_NAME = "model.safetensors"
_MAX_HEADER = 100 << 20


class SafetensorsError(ValueError):
    pass


def dtype_code(dtype) -> str:
    dt = np.dtype(dtype)
    if dt not in _CODES:
        raise SafetensorsError(f"dtype {dt} has no safetensors code; use one of {sorted(map(str, _CODES))}")
    return _CODES[dt]


class _Entry(NamedTuple):
    path: str
    dtype: np.dtype
    shape: tuple
    begin: int  # absolute byte offset in the file
    nbytes: int


def read_header(path: str) -> tuple[dict, int]:
    """(header dict, byte offset where the data starts)."""
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) != 8:
            raise SafetensorsError(f"{path} is not a safetensors file (shorter than 8 bytes)")
        (n,) = struct.unpack("<Q", head)
        if n > _MAX_HEADER:
            raise SafetensorsError(f"{path}: header length {n} is implausible; the file is corrupt or not safetensors")
        raw = f.read(n)
    try:
        header = json.loads(raw)
    except json.JSONDecodeError as e:
        raise SafetensorsError(f"{path}: header is not JSON ({e}); the file is corrupt") from e
    return header, 8 + n


class SafetensorsReader:
    """Lazy view of one or more safetensors files (keys must be unique across files)."""

    def __init__(self, files: Sequence[str]):
        self.files = list(files)
        self._entries: dict[str, _Entry] = {}
        self.metadata: dict = {}
        for path in self.files:
            header, start = read_header(path)
            size = os.path.getsize(path)
            self.metadata.update(header.pop("__metadata__", None) or {})
            for name, info in header.items():
                if name in self._entries:
                    raise SafetensorsError(f"tensor {name!r} is in both {self._entries[name].path} and {path}")
                code = info.get("dtype")
                if code not in _DTYPES:
                    raise SafetensorsError(f"{path}: tensor {name!r} has unsupported dtype {code!r}")
                dt, shape = _DTYPES[code], tuple(int(s) for s in info["shape"])
                b, e = (int(o) for o in info["data_offsets"])
                if e - b != dt.itemsize * int(np.prod(shape, dtype=np.int64)) or start + e > size:
                    raise SafetensorsError(f"{path}: tensor {name!r} offsets {b}..{e} do not match shape "
                                           f"{shape} {code} or run past the end of the file (truncated?)")
                self._entries[name] = _Entry(path, dt, shape, start + b, e - b)

    def keys(self) -> list[str]:
        return list(self._entries)

    def __contains__(self, name) -> bool:
        return name in self._entries

    def __len__(self) -> int:
        return len(self._entries)

    def shape(self, name: str) -> tuple:
        return self._entry(name).shape

    def dtype(self, name: str) -> np.dtype:
        return self._entry(name).dtype

    def nbytes(self, name: str) -> int:
        return self._entry(name).nbytes

    def get(self, name: str) -> np.ndarray:
        """A read-only memory-mapped array (bytes are read on first use)."""
        e = self._entry(name)
        if e.nbytes == 0:
            return np.zeros(e.shape, e.dtype)
        return np.memmap(e.path, dtype=e.dtype, mode="r", offset=e.begin, shape=e.shape)

    def _entry(self, name: str) -> _Entry:
        try:
            return self._entries[name]
        except KeyError:
            raise KeyError(f"no tensor {name!r} in {self.files}") from None


def open_checkpoint(path: str) -> SafetensorsReader:
    """A safetensors file, or a folder with model.safetensors or shards + model.safetensors.index.json."""
    if os.path.isfile(path):
        return SafetensorsReader([path])
    if not os.path.isdir(path):
        raise FileNotFoundError(f"no safetensors file or folder at {path!r}")
    index = os.path.join(path, INDEX_NAME)
    if os.path.isfile(index):
        with open(index) as f:
            weight_map = json.load(f).get("weight_map")
        if not isinstance(weight_map, dict) or not weight_map:
            raise SafetensorsError(f"{index} has no 'weight_map'; it is not a Hugging Face shard index")
        files = sorted(set(weight_map.values()))
        missing = [s for s in files if not os.path.isfile(os.path.join(path, s))]
        if missing:
            raise FileNotFoundError(f"{index} names shards that are not in {path}: {missing} (incomplete download?)")
        reader = SafetensorsReader([os.path.join(path, s) for s in files])
        listed, found = set(weight_map), set(reader.keys())
        if listed != found:
            raise SafetensorsError(f"{index} and the shards disagree: only in index {sorted(listed - found)[:5]}, "
                                   f"only in shards {sorted(found - listed)[:5]}")
        return reader
    single = os.path.join(path, SINGLE_NAME)
    if os.path.isfile(single):
        return SafetensorsReader([single])
    shards = sorted(f for f in os.listdir(path) if f.endswith(".safetensors") and f.startswith("model"))
    if shards:
        return SafetensorsReader([os.path.join(path, s) for s in shards])
    raise FileNotFoundError(f"{path!r} holds neither {SINGLE_NAME}, {INDEX_NAME} nor model-*.safetensors shards")


# ---------------------------------------------------------------- writing
class Item(NamedTuple):
    """One tensor to write: its producer is called only when its bytes are written."""

    name: str
    shape: tuple
    dtype: np.dtype
    produce: Callable[[], np.ndarray]


def _nbytes(item: Item) -> int:
    return np.dtype(item.dtype).itemsize * int(np.prod(item.shape, dtype=np.int64))


def write_file(path: str, items: Sequence[Item], metadata: dict | None = None) -> None:
    """Write one safetensors file, streaming tensor by tensor, atomically."""
    header, off = {}, 0
    for it in items:
        if it.name in header:
            raise SafetensorsError(f"tensor {it.name!r} listed twice")
        n = _nbytes(it)
        header[it.name] = {"dtype": dtype_code(it.dtype), "shape": [int(s) for s in it.shape],
                           "data_offsets": [off, off + n]}
        off += n
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    raw = json.dumps(header, separators=(",", ":")).encode()
    raw += b" " * (-len(raw) % 8)  # the data section starts 8-byte aligned
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            f.write(struct.pack("<Q", len(raw)))
            f.write(raw)
            for it in items:
                arr = np.ascontiguousarray(it.produce())
                if arr.shape != tuple(it.shape) or arr.dtype != np.dtype(it.dtype):
                    raise SafetensorsError(f"tensor {it.name!r}: producer gave {arr.shape} {arr.dtype}, "
                                           f"declared {tuple(it.shape)} {np.dtype(it.dtype)}")
                f.write(arr.astype(arr.dtype.newbyteorder("<"), copy=False).tobytes())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def shard_plan(items: Sequence[Item], max_shard_bytes: int) -> list[list[Item]]:
    """Greedy split in order; a tensor larger than the limit gets a shard of its own."""
    shards, cur, size = [], [], 0
    for it in items:
        n = _nbytes(it)
        if cur and size + n > max_shard_bytes:
            shards.append(cur)
            cur, size = [], 0
        cur.append(it)
        size += n
    if cur:
        shards.append(cur)
    return shards


def write_sharded(out_dir: str, items: Iterable[Item], max_shard_bytes: int = 5 << 30,
                  metadata: dict | None = None) -> list[str]:
    """HF layout: model.safetensors, or model-0000i-of-0000n.safetensors + index. Returns file names."""
    items = list(items)
    os.makedirs(out_dir, exist_ok=True)
    shards = shard_plan(items, max_shard_bytes)
    meta = {"format": "pt", **(metadata or {})}
    if len(shards) <= 1:
        write_file(os.path.join(out_dir, SINGLE_NAME), shards[0] if shards else [], meta)
        return [SINGLE_NAME]
    names = [f"model-{i + 1:05d}-of-{len(shards):05d}.safetensors" for i in range(len(shards))]
    weight_map = {}
    for name, shard in zip(names, shards):
        write_file(os.path.join(out_dir, name), shard, meta)
        weight_map.update({it.name: name for it in shard})
    index = {"metadata": {"total_size": sum(_nbytes(it) for it in items)}, "weight_map": weight_map}
    write_json_atomic(os.path.join(out_dir, INDEX_NAME), index)
    return names


def iter_items(reader: SafetensorsReader) -> Iterator[Item]:
    """Re-emit a reader's tensors as writer items (copying a checkpoint lazily)."""
    for k in reader.keys():
        yield Item(k, reader.shape(k), reader.dtype(k), lambda k=k: np.asarray(reader.get(k)))
