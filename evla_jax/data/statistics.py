"""Per-dataset action / proprio statistics, in OpenVLA's dataset_statistics.json layout.

  {dataset_name: {"action":  {"mean", "std", "max", "min", "q01", "q99", "mask"},
                  "proprio": {"mean", "std", "max", "min", "q01", "q99", "mask"},
                  "num_transitions": int, "num_trajectories": int}}

The same file serves both ecosystems: OpenVLA(-OFT) reads "action"/"proprio" and ignores the one
extra key we add per dataset ("evla_dataset_hash", which identifies the data the numbers came
from). Statistics are of the STANDARDIZED actions (after the gripper transform), as OpenVLA's are.
q01/q99 are np.quantile (linear), std is the population std (ddof=0).

`DatasetStatistics` itself is NumPy + JSON only, so deploy can load it without TensorFlow; computing
statistics of an RLDS dataset reads it (TensorFlow, imported only inside those functions);
`statistics_of` computes them the same way for any opened dataset (in-memory ones too).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
from typing import Dict, Optional, Sequence, Union

import numpy as np

from evla_jax.data.datasets import DatasetSpec, get_spec

_KEYS = ("mean", "std", "max", "min", "q01", "q99")
HASH_KEY = "evla_dataset_hash"


@dataclasses.dataclass(frozen=True, eq=False)
class ArrayStats:
    mean: np.ndarray
    std: np.ndarray
    min: np.ndarray
    max: np.ndarray
    q01: np.ndarray
    q99: np.ndarray
    mask: np.ndarray  # which dims BOUNDS_Q99 normalizes

    @classmethod
    def of(cls, x: np.ndarray, mask) -> "ArrayStats":
        x = np.asarray(x, dtype=np.float32)
        if x.ndim != 2 or x.shape[0] == 0:
            raise ValueError(f"statistics need a non-empty 'N D' array, got shape {x.shape}")
        f = lambda v: np.asarray(v, dtype=np.float32)  # noqa: E731
        return cls(
            mean=f(x.mean(0)), std=f(x.std(0)), min=f(x.min(0)), max=f(x.max(0)),
            q01=f(np.quantile(x, 0.01, axis=0)), q99=f(np.quantile(x, 0.99, axis=0)),
            mask=np.asarray(mask, dtype=bool),
        )

    @property
    def dim(self) -> int:
        return int(self.q01.shape[0])

    def to_json(self) -> dict:
        d = {k: [float(v) for v in getattr(self, k)] for k in _KEYS}
        d["mask"] = [bool(v) for v in self.mask]
        return d

    @classmethod
    def from_json(cls, d: dict, where: str) -> "ArrayStats":
        missing = [k for k in ("q01", "q99") if k not in d]
        if missing:
            raise KeyError(f"{where} lacks {missing}; is this an OpenVLA dataset_statistics.json?")
        q01 = np.asarray(d["q01"], dtype=np.float32)
        get = lambda k, default: np.asarray(d.get(k, default), dtype=np.float32)  # noqa: E731
        mask = d.get("mask")
        if mask is None:
            mask = np.ones_like(q01, dtype=bool)
        return cls(
            mean=get("mean", q01 * np.nan), std=get("std", q01 * np.nan),
            min=get("min", q01 * np.nan), max=get("max", q01 * np.nan),
            q01=q01, q99=np.asarray(d["q99"], dtype=np.float32), mask=np.asarray(mask, dtype=bool),
        )


@dataclasses.dataclass(frozen=True, eq=False)
class DatasetStatistics:
    name: str
    action: ArrayStats
    proprio: ArrayStats
    num_transitions: int
    num_trajectories: int
    dataset_hash: Optional[str] = None

    def entry(self) -> dict:
        d = {
            "action": self.action.to_json(),
            "proprio": self.proprio.to_json(),
            "num_transitions": int(self.num_transitions),
            "num_trajectories": int(self.num_trajectories),
        }
        if self.dataset_hash:
            d[HASH_KEY] = self.dataset_hash
        return d

    def to_json(self) -> dict:
        return {self.name: self.entry()}

    @classmethod
    def from_json(cls, obj: Union[dict, str], name: Optional[str] = None) -> "DatasetStatistics":
        """From a dataset_statistics.json (path or parsed dict); `name` picks one of several."""
        table = load_statistics(obj)
        if name is None:
            if len(table) != 1:
                raise ValueError(f"the statistics hold datasets {sorted(table)}: pass name=")
            name = next(iter(table))
        if name not in table:
            raise KeyError(
                f"no statistics for dataset {name!r}; the file holds {sorted(table)}. Compute them "
                f"with evla_jax.data.load_or_compute_statistics."
            )
        return table[name]

    def save(self, path: str) -> str:
        return save_statistics([self], path)

    def check(self, name: Optional[str] = None, action_dim: Optional[int] = None,
              proprio_dim: Optional[int] = None, dataset_hash: Optional[str] = None) -> None:
        """Raise if these statistics are not the given dataset's (other name, dims or data)."""
        fix = "compute statistics for that dataset (evla_jax.data.load_or_compute_statistics)"
        if name is not None and name != self.name:
            raise ValueError(f"statistics of dataset {self.name!r} were given for dataset {name!r}: {fix}")
        if action_dim is not None and action_dim != self.action.dim:
            raise ValueError(
                f"statistics of {self.name!r} have {self.action.dim} action dims, the data has "
                f"{action_dim}: {fix}"
            )
        if proprio_dim is not None and proprio_dim != self.proprio.dim:
            raise ValueError(
                f"statistics of {self.name!r} have {self.proprio.dim} proprio dims, the data has "
                f"{proprio_dim}: {fix}"
            )
        if dataset_hash and self.dataset_hash and dataset_hash != self.dataset_hash:
            raise ValueError(
                f"statistics of {self.name!r} were computed on other data (hash "
                f"{self.dataset_hash[:12]} != {dataset_hash[:12]}): the dataset or its DatasetSpec "
                f"changed; {fix}"
            )


def load_statistics(obj: Union[dict, str]) -> Dict[str, DatasetStatistics]:
    """Every dataset in a dataset_statistics.json (a path or the parsed dict)."""
    where = "statistics"
    if isinstance(obj, (str, os.PathLike)):
        where = os.fspath(obj)
        if not os.path.isfile(where):
            raise FileNotFoundError(f"no statistics file {where!r}")
        try:
            with open(where) as f:
                obj = json.load(f)
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"{where} is not valid JSON ({e}): a truncated or corrupt statistics file; "
                             f"delete it and compute the statistics again "
                             f"(evla_jax.data.load_or_compute_statistics)") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{where}: statistics must be a JSON object {{dataset name: entry}}, got "
                         f"{type(obj).__name__}; is this an OpenVLA dataset_statistics.json?")
    out = {}
    for name, d in obj.items():
        if not isinstance(d, dict) or "action" not in d:
            raise ValueError(f"{where}: entry {name!r} has no 'action' statistics (OpenVLA layout)")
        action = ArrayStats.from_json(d["action"], f"{where}[{name}][action]")
        if "mask" not in d["action"]:  # OpenVLA's default: normalize all but the gripper
            m = np.ones((action.dim,), bool)
            m[-1] = action.dim != 7
            action = dataclasses.replace(action, mask=m)
        proprio = d.get("proprio")
        proprio = (ArrayStats.from_json(proprio, f"{where}[{name}][proprio]") if proprio
                   else ArrayStats.of(np.zeros((1, 8), np.float32), np.ones(8, bool)))
        out[name] = DatasetStatistics(
            name=name, action=action, proprio=proprio,
            num_transitions=int(d.get("num_transitions", 0)),
            num_trajectories=int(d.get("num_trajectories", 0)),
            dataset_hash=d.get(HASH_KEY),
        )
    return out


def save_statistics(stats: Sequence[DatasetStatistics], path: str) -> str:
    """Write one dataset_statistics.json holding every given dataset (atomically)."""
    table = {}
    for s in stats:
        table.update(s.to_json())
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".dataset_statistics.", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(table, f, indent=2)
    os.replace(tmp, path)
    return path


# --- computing (reads data: TensorFlow) ------------------------------------------------------
def dataset_key(spec: DatasetSpec, data_hash: str) -> str:
    """Identity of (the data, the spec fields that change its statistics): the cache key."""
    h = hashlib.sha256(data_hash.encode())
    fields = [spec.action_key, spec.state_key, spec.gripper_transform, spec.proprio_slices,
              spec.action_norm_mask, spec.action_dim]
    h.update(json.dumps(fields, default=str).encode())
    return h.hexdigest()


def compute_statistics(spec, data_dir: str, split: str = "train", progress: bool = True) -> DatasetStatistics:
    """One pass over every episode of an RLDS dataset (actions and state only; images are never
    decoded)."""
    from evla_jax.data.rlds import RLDSDataset

    ds = RLDSDataset(get_spec(spec), data_dir, split)
    try:
        return statistics_of(ds, progress)
    finally:
        ds.close()


def statistics_of(ds, progress: bool = True) -> DatasetStatistics:
    """Statistics of an opened dataset: anything with spec, num_episodes, dataset_hash and
    numeric(i) -> {"steps/<action_key>": "T D", "steps/observation/<state_key>": "T S"} (an
    rlds.RLDSDataset, a memory.MemoryDataset). The actions go through the same gripper transform
    and the state through the same proprio slices as the loader's (trajectory.py)."""
    from evla_jax.data.trajectory import libero_gripper, proprio_from_state

    spec = ds.spec
    ids = range(ds.num_episodes)
    if progress:
        from tqdm.auto import tqdm

        ids = tqdm(ids, desc=f"statistics of {spec.name}", unit="episode")
    actions, proprios = [], []
    for i in ids:
        raw = ds.numeric(i)
        a = raw[f"steps/{spec.action_key}"].reshape(-1, spec.action_dim)
        if spec.gripper_transform == "libero":
            a = libero_gripper(a)
        actions.append(a)
        state = raw.get(f"steps/observation/{spec.state_key}") if spec.state_key else None
        proprios.append(proprio_from_state(state, a.shape[0], spec.proprio_slices))
    if not actions or sum(len(a) for a in actions) == 0:
        where = getattr(ds, "path", spec.name)
        raise ValueError(f"dataset {where} has no steps; statistics need at least one")
    a, p = np.concatenate(actions), np.concatenate(proprios)
    return DatasetStatistics(
        name=spec.name,
        action=ArrayStats.of(a, spec.action_norm_mask),
        proprio=ArrayStats.of(p, np.ones((p.shape[1],), bool)),
        num_transitions=int(a.shape[0]),
        num_trajectories=int(len(actions)),
        dataset_hash=dataset_key(spec, ds.dataset_hash),
    )


def default_cache_dir() -> str:
    return os.environ.get(
        "EVLA_STATS_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "evla_jax", "statistics")
    )


def load_or_compute_statistics(spec, data_dir: str, split: str = "train", cache_dir: Optional[str] = None,
                               progress: bool = True) -> DatasetStatistics:
    """Statistics from the cache (keyed by a hash of the dataset and its spec), else computed."""
    from evla_jax.data.rlds import RLDSDataset

    spec = get_spec(spec)
    key = dataset_key(spec, RLDSDataset(spec, data_dir, split).dataset_hash)
    path = os.path.join(cache_dir or default_cache_dir(), f"{spec.name}-{split}-{key[:16]}",
                        "dataset_statistics.json")
    if os.path.isfile(path):
        stats = DatasetStatistics.from_json(path, spec.name)
        stats.check(name=spec.name, dataset_hash=key)
        return stats
    stats = compute_statistics(spec, data_dir, split, progress)
    stats.save(path)
    return stats
