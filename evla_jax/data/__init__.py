"""RLDS data pipeline: dataset configs, the resumable loader, statistics, the episode writer, and
in-memory datasets (memory.py) that the same loader serves without TensorFlow.

Importing this package imports no TensorFlow; the names below load their module on first use, so
`from evla_jax.data import make_dataset` pulls TensorFlow in (hidden from accelerators) while
`evla_jax.data.augment` / `evla_jax.data.statistics` stay TensorFlow-free for deploy.
"""

import importlib

_LAZY = {
    "DatasetSpec": "datasets",
    "get_spec": "datasets",
    "register": "datasets",
    "make_dataset": "loader",
    "prefetch_to_device": "loader",
    "DatasetStatistics": "statistics",
    "compute_statistics": "statistics",
    "load_or_compute_statistics": "statistics",
    "load_statistics": "statistics",
    "save_statistics": "statistics",
    "EpisodeWriter": "write",
    "MemoryDataset": "memory",
    "make_memory_dataset": "memory",
    "make_fake_libero": "testing",
}

__all__ = sorted(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
