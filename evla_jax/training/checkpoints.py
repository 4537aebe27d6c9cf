"""Orbax checkpoints with composite items, written atomically by Orbax (tmp dir, then rename).

A `kill -9` at any moment (also inside an asynchronous save) leaves at most an unfinished
temporary step folder, which Orbax never lists as a step; the training run that owns the folder
removes those on start (cleanup_partial), so a rerun resumes from the last complete step.

Each step folder holds:
  state/               the whole TrainState (trainable params, frozen params, optimizer, rng, step)
  config/              the run's config (JSON), so a checkpoint says how to rebuild its model
  dataset_statistics/  OpenVLA's dataset_statistics.json layout (also copied beside the run folder)
  data/                the data stream position, so a resumed run continues the same stream
  example_batch/       the shapes of one model input, to shape-check a restored model

Restoring takes the abstract state WITH target shardings, so a checkpoint written on 8 devices
restores onto 1 (or another mesh). Missing or corrupt checkpoints raise `CheckpointError`.
"""

from __future__ import annotations

import json
import os
import signal
from typing import Any

import jax
import orbax.checkpoint as ocp

ITEMS = ("state", "config", "dataset_statistics", "data", "example_batch")


class CheckpointError(RuntimeError):
    pass


class Checkpointer:
    def __init__(self, directory: str, max_to_keep: int = 3, async_save: bool = True,
                 save_interval_steps: int = 1, cleanup_partial: bool = False):
        """cleanup_partial: remove what a killed run's unfinished saves left (Orbax's temporary
        step folders, our JSON temporaries). Only for the run that owns the folder (training):
        a reader (eval, export) must not, or it would delete a live run's save in flight."""
        self.directory = os.path.abspath(directory)
        if cleanup_partial:
            _remove_stale_json_tmp(self.directory)
        opts = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep, enable_async_checkpointing=async_save,
            save_interval_steps=save_interval_steps, create=True,
            cleanup_tmp_directories=cleanup_partial)
        self.manager = ocp.CheckpointManager(self.directory, options=opts, item_names=ITEMS)

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def all_steps(self):
        return list(self.manager.all_steps())

    def save(self, step: int, state: Any, *, config: dict, dataset_statistics: dict | None = None,
             data_position: dict | None = None, example_batch: dict | None = None,
             force: bool = False) -> bool:
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(state),
            config=ocp.args.JsonSave(config),
            dataset_statistics=ocp.args.JsonSave(dataset_statistics or {}),
            data=ocp.args.JsonSave(data_position or {}),
            example_batch=ocp.args.JsonSave(example_batch or {}),
        )
        saved = self.manager.save(step, args=args, force=force)
        if saved and dataset_statistics:
            _write_json_atomic(os.path.join(self.directory, "dataset_statistics.json"),
                               dataset_statistics)
        return saved

    def wait(self):
        self.manager.wait_until_finished()

    def close(self):
        self.manager.wait_until_finished()
        self.manager.close()

    def restore(self, abstract_state: Any, step: int | None = None) -> dict:
        """Restore every item; `abstract_state` is a pytree of ShapeDtypeStructs with .sharding."""
        step = self._resolve(step)
        args = ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract_state),
            config=ocp.args.JsonRestore(),
            dataset_statistics=ocp.args.JsonRestore(),
            data=ocp.args.JsonRestore(),
            example_batch=ocp.args.JsonRestore(),
        )
        try:
            out = self.manager.restore(step, args=args)
        except Exception as e:  # orbax raises many types for truncated/corrupt files
            raise CheckpointError(
                f"checkpoint step {step} in {self.directory} could not be restored ({type(e).__name__}: "
                f"{e}). It may be corrupt or written by an incompatible model config; delete that step "
                f"folder to fall back to the previous one") from e
        return {k: out[k] for k in ITEMS}

    def restore_metadata(self, step: int | None = None) -> dict:
        """The JSON items only (config, statistics, data position), without the arrays."""
        step = self._resolve(step)
        args = ocp.args.Composite(config=ocp.args.JsonRestore(),
                                  dataset_statistics=ocp.args.JsonRestore(),
                                  data=ocp.args.JsonRestore(), example_batch=ocp.args.JsonRestore())
        try:
            out = self.manager.restore(step, args=args)
        except Exception as e:
            raise CheckpointError(f"checkpoint metadata of step {step} in {self.directory} is "
                                  f"unreadable ({type(e).__name__}: {e})") from e
        return {k: out[k] for k in ("config", "dataset_statistics", "data", "example_batch")}

    def _resolve(self, step):
        steps = self.all_steps()
        if not steps:
            raise CheckpointError(
                f"no checkpoint in {self.directory}: train first (python train.py ...) or point "
                f"--checkpoint at a run folder that holds numbered step folders")
        if step is None:
            return max(steps)
        if step not in steps:
            raise CheckpointError(f"no step {step} in {self.directory}; steps there: {sorted(steps)}")
        return step


def abstract_with_shardings(tree: Any, shardings: Any) -> Any:
    return jax.tree_util.tree_map(
        lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree, shardings)


def _remove_stale_json_tmp(directory: str) -> None:
    """`<name>.tmp-<pid>` files of _write_json_atomic whose process is gone (killed mid-write)."""
    if not os.path.isdir(directory):
        return
    for name in os.listdir(directory):
        head, sep, pid = name.rpartition(".tmp-")
        if not (sep and head and pid.isdigit()) or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            os.remove(os.path.join(directory, name))
        except PermissionError:
            pass


def _write_json_atomic(path: str, obj: Any) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2)
    os.replace(tmp, path)


class StopSignal:
    """Sets `.stop` on SIGTERM/SIGINT so the loop can save a checkpoint and exit cleanly."""

    def __init__(self):
        self.stop = False
        self._old = {}

    def __enter__(self):
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread
                pass
        return self

    def _handle(self, signum, frame):
        self.stop = True

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
