"""A training mixture that holds RLDS and LeRobot datasets side by side (config.data.datasets).

  mix = Mixture([("evla_sim_real", 1.0), ("lerobot:/data/so101_pick", 2.0)], data_dir="data/sim",
                lerobot=dict(image="observation.images.front", action_mode="absolute"))
  stats = mix.statistics()                  # one DatasetStatistics per entry, in order
  it = mix.make_dataset(batch_size=8, chunk=8, seed=0, image_size=224, statistics=stats)

An entry is an RLDS dataset name (read from data_dir/<name>/<version>, rlds.py) or "lerobot:" and
a LeRobotDataset root (lerobot.py). Both kinds go through one loader.DataIterator: the same
chunks, mixture weights (per-frame probabilities), resumable order and batch layout; statistics
are statistics.statistics_of over each (RLDS ones from the cache, load_or_compute_statistics).
A LeRobot entry's dataset name (in batches, statistics and checkpoints) is its spec's `name`,
by default "lerobot_<folder name>". `lerobot` declares the LeRobot spec fields (lerobot.SPEC_FIELDS):
one dict for every LeRobot entry, or {root or folder name: dict} per entry; an entry without one
uses its meta/evla_spec.json, else what lerobot.lerobot_spec infers. Reads no data at import.
"""

from __future__ import annotations

import os
from typing import List, Optional, Tuple

from evla_jax.data.datasets import DatasetSpec, get_spec
from evla_jax.data.lerobot import PREFIX, SPEC_FIELDS, LeRobotSource, is_lerobot


def _plain(d):
    return d.to_dict() if hasattr(d, "to_dict") else dict(d)


def lerobot_fields(lerobot, root: str) -> Optional[dict]:
    """The declared spec fields for one LeRobot root (see the module docstring), or None."""
    if not lerobot:
        return None
    d = _plain(lerobot)
    if set(d) <= set(SPEC_FIELDS):
        return d
    for key in (root, os.path.abspath(root), os.path.basename(os.path.normpath(root))):
        if key in d:
            return _plain(d[key])
    return None


class Mixture:
    """Entries [(RLDS name | DatasetSpec | "lerobot:/root", weight), ...]; see the module docstring."""

    def __init__(self, entries, data_dir: Optional[str] = None, lerobot=None, split: str = "train"):
        self.data_dir, self.split = data_dir, split
        self.items: List[Tuple[DatasetSpec, float, Optional[str]]] = []  # (spec, weight, LeRobot root)
        for item in entries:
            entry, w = (item, 1.0) if isinstance(item, (str, DatasetSpec)) else item
            if isinstance(entry, str) and is_lerobot(entry):
                root = entry[len(PREFIX):]
                if not root:
                    raise ValueError(f"dataset entry {entry!r} names no folder: write 'lerobot:/path/to/dataset'")
                src = LeRobotSource(root, lerobot_fields(lerobot, root))
                self.items.append((src.spec, float(w), src.root))
                src.close()
            else:
                self.items.append((get_spec(entry), float(w), None))
        names = [s.name for s, _, _ in self.items]
        if len(set(names)) != len(names):
            raise ValueError(f"two datasets of the mixture share a name: {names}; give a LeRobot entry its "
                             f"own name (config.data.lerobot = {{folder: dict(name=...)}})")
        if any(root is None for _, _, root in self.items) and not data_dir:
            raise ValueError("the mixture names RLDS datasets but data_dir is not set: pass the folder holding "
                             "<dataset>/<version>/ (--config.data.data_dir=...)")

    @property
    def names(self) -> List[Tuple[str, float]]:
        return [(s.name, w) for s, w, _ in self.items]

    def open(self, spec: DatasetSpec, wrist: bool = False):
        for s, _, root in self.items:
            if s.name == spec.name:
                if root is not None:
                    return LeRobotSource(root, s, wrist)
                from evla_jax.data.rlds import RLDSDataset

                return RLDSDataset(s, self.data_dir, self.split, wrist)
        raise KeyError(f"{spec.name!r} is not in the mixture {[n for n, _ in self.names]}")

    def statistics(self, progress: bool = False) -> list:
        from evla_jax.data.statistics import load_or_compute_statistics, statistics_of

        out = []
        for spec, _, root in self.items:
            if root is None:
                out.append(load_or_compute_statistics(spec, self.data_dir, self.split, progress=progress))
            else:
                src = LeRobotSource(root, spec)
                try:
                    out.append(statistics_of(src, progress))
                finally:
                    src.close()
        return out

    def make_dataset(self, *, batch_size: int, chunk: int = 8, seed: int = 0, image_size: Optional[int] = 224,
                     shuffle_buffer: int = 10_000, host_index: int = 0, host_count: int = 1,
                     resume_from: Optional[dict] = None, wrist: bool = False, shuffle: bool = True,
                     num_epochs: Optional[int] = None, prefetch: int = 2, statistics=None,
                     head_repeat: int = 1, head_frames: int = 1):
        """loader.make_dataset's stream and batch layout over this mixture (see its docstring)."""
        from evla_jax.data.loader import DataIterator

        return DataIterator([(s, w) for s, w, _ in self.items], self.open, self.split, batch_size, chunk, seed,
                            image_size, shuffle_buffer, host_index, host_count, resume_from, wrist, shuffle,
                            num_epochs, prefetch, statistics, head_repeat, head_frames)


def make_lerobot_dataset(roots_with_weights, spec=None, **loader_kw):
    """Batches from LeRobot datasets only: [("/root", weight), ...] or one root; `spec` the declared
    fields (Mixture's `lerobot`). loader_kw: Mixture.make_dataset's options."""
    if isinstance(roots_with_weights, (str, os.PathLike)):
        roots_with_weights = [(roots_with_weights, 1.0)]
    entries = [(PREFIX + os.fspath(r), w) for r, w in roots_with_weights]
    return Mixture(entries, lerobot=spec).make_dataset(**loader_kw)
