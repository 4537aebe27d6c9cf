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

A step whose files were damaged after it was written (a truncated copy, a full disk) is skipped by
`restore()` with the default step: it restores the newest step that reads, says in one line on
stderr which step was skipped and why, and (for the run that owns the folder) renames the damaged
one to `<step>.unreadable-<time>` (kept, never deleted, and no longer a step, so training can save
that step again). Its error messages hold the first line of Orbax's error, not its TensorStore spec.

Restoring takes the abstract state WITH target shardings, so a checkpoint written on 8 devices
restores onto 1 (or another mesh). Missing or corrupt checkpoints raise `CheckpointError`.

`restore_policy(dir)` is the one way to get a trained policy's weights back (evaluation, export,
the Hugging Face export): Orbax's partial restore of state/trainable and state/frozen only, so
the optimizer state is neither built nor read. It needs the model code, never optax or evla_jax.training:
this module sits below training, evaluation, export and weights (all of them use it), and imports
none of them.
"""

from __future__ import annotations

import json
import os
import sys
import time
from typing import Any

import jax
import orbax.checkpoint as ocp

from evla_jax.atomic import write_json_atomic  # noqa: F401  (also for callers of the old name here)

ITEMS = ("state", "config", "dataset_statistics", "data", "example_batch")


class CheckpointError(RuntimeError):
    pass


class Checkpointer:
    def __init__(self, directory: str, max_to_keep: int = 3, async_save: bool = True,
                 save_interval_steps: int = 1, cleanup_partial: bool = False):
        """cleanup_partial: remove what a killed run's unfinished saves left (Orbax's temporary
        step folders, our JSON temporaries). Only for the run that owns the folder (training):
        a reader (eval, export) must not, or it would delete a live run's save in flight."""
        _quiet_closed_loop_callbacks()  # before any read: a failed one prints them while it fails
        self.directory = os.path.abspath(directory)
        self._owner = cleanup_partial  # the run that writes here may move a damaged step aside
        if cleanup_partial:
            _remove_stale_json_tmp(self.directory)
            _remove_partial_steps(self.directory)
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
            write_json_atomic(os.path.join(self.directory, "dataset_statistics.json"),
                               dataset_statistics)
        return saved

    def wait(self):
        self.manager.wait_until_finished()

    def close(self):
        self.manager.wait_until_finished()
        self.manager.close()

    def restore(self, abstract_state: Any, step: int | None = None) -> dict:
        """Restore every item; `abstract_state` is a pytree of ShapeDtypeStructs with .sharding.
        step None: the newest step that reads (a damaged newer one is skipped, see the docstring)."""
        return self._newest_readable(lambda s: self._restore_step(abstract_state, s), step)

    def _newest_readable(self, fn, step):
        if step is not None:
            return fn(self._resolve(step))
        steps = sorted(self.all_steps(), reverse=True)
        if not steps:
            self._resolve(None)  # raises: no checkpoint
        skipped = []
        for i, s in enumerate(steps):
            try:
                out = fn(s)
            except CheckpointError as e:
                if i == len(steps) - 1:
                    if skipped:
                        raise CheckpointError(f"no checkpoint in {self.directory} can be restored: steps "
                                              f"{steps} are all unreadable (step {s}: {e.__cause__ or e})") from e
                    raise
                skipped.append((s, e))
                continue
            for bad, e in skipped:
                self._set_aside(bad, s, e)
            return out

    def _set_aside(self, bad: int, used: int, e: Exception) -> None:
        why = short_error(e.__cause__ or e)
        moved = ""
        if self._owner:
            dest = os.path.join(self.directory, f"{bad}.unreadable-{time.strftime('%Y%m%d-%H%M%S')}")
            try:
                os.rename(os.path.join(self.directory, str(bad)), dest)
                self.manager.reload()
                moved = f"; it was moved to {dest} (delete it once you no longer need it)"
            except OSError:
                pass
        print(f"checkpoint step {bad} in {self.directory} is unreadable ({why}): skipped, using step "
              f"{used}, the newest complete one{moved}", file=sys.stderr, flush=True)

    def _restore_step(self, abstract_state: Any, step: int) -> dict:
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
            _quiet_closed_loop_callbacks()
            raise CheckpointError(
                f"checkpoint step {step} in {self.directory} could not be restored ({short_error(e)}). It "
                f"may be corrupt or written by an incompatible model config; move that step folder away "
                f"to fall back to the previous one") from e
        return {k: out[k] for k in ITEMS}

    def restore_metadata(self, step: int | None = None) -> dict:
        """The JSON items only (config, statistics, data position), without the arrays
        (step None: of the newest step whose JSON items read)."""
        return self._newest_readable(self._metadata_step, step)

    def _metadata_step(self, step: int) -> dict:
        args = ocp.args.Composite(config=ocp.args.JsonRestore(),
                                  dataset_statistics=ocp.args.JsonRestore(),
                                  data=ocp.args.JsonRestore(), example_batch=ocp.args.JsonRestore())
        try:
            out = self.manager.restore(step, args=args)
        except Exception as e:
            _quiet_closed_loop_callbacks()
            raise CheckpointError(f"checkpoint metadata of step {step} in {self.directory} is "
                                  f"unreadable ({short_error(e)})") from e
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


def _quiet_closed_loop_callbacks() -> None:
    """After a failed Orbax read, TensorStore's pending callbacks call into the asyncio loop Orbax
    has closed; each prints a "RuntimeError: Event loop is closed" traceback as an unraisable
    exception (hundreds of lines after the one-line error). Drop exactly those (idempotent)."""
    old = sys.unraisablehook
    if getattr(old, "_evla_quiet", False):
        return

    def hook(u):
        if isinstance(u.exc_value, RuntimeError) and str(u.exc_value) == "Event loop is closed":
            return
        old(u)

    hook._evla_quiet = True
    sys.unraisablehook = hook


def short_error(e: BaseException, limit: int = 200) -> str:
    """`Type: first line` of an error, at most `limit` characters (Orbax's messages carry whole
    TensorStore specs)."""
    text = next((ln.strip() for ln in str(e).splitlines() if ln.strip()), "")
    text = text if len(text) <= limit else text[:limit].rstrip() + " ..."
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def abstract_with_shardings(tree: Any, shardings: Any) -> Any:
    return jax.tree_util.tree_map(
        lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree, shardings)


def _remove_partial_steps(directory: str) -> None:
    """Orbax's `<step>.orbax-checkpoint-tmp-<t>` folders: a save that never finished (killed)."""
    import re
    import shutil

    if not os.path.isdir(directory):
        return
    for name in os.listdir(directory):
        if re.fullmatch(r"\d+\.orbax-checkpoint-tmp.*", name):
            shutil.rmtree(os.path.join(directory, name), ignore_errors=True)


def _remove_stale_json_tmp(directory: str) -> None:
    """`<name>.tmp-<pid>` files of write_json_atomic whose process is gone (killed mid-write)."""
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


# ----------------------------------------------------------------------------- a policy's weights

PARAM_ITEMS = ("trainable", "frozen")  # the subtrees of the saved TrainState that hold the weights


def checkpoint_dir(path: str) -> str:
    """The folder of numbered step folders: `path` itself, or `path`/checkpoints (a run's workdir)."""
    path = os.path.abspath(os.path.expanduser(os.fspath(path)))
    if not os.path.isdir(path):
        raise FileNotFoundError(f"checkpoint {path!r} is not a folder: pass a run's workdir or its "
                                f"checkpoints/ folder")
    sub = os.path.join(path, "checkpoints")
    return sub if os.path.isdir(sub) else path


def model_config_from(config) -> Any:
    """The ModelConfig a run's config (ConfigDict or its saved JSON dict) describes."""
    from evla_jax.models.config import get_model_config

    model = config.get("model") or {}
    if not model.get("size"):
        raise CheckpointError("the checkpoint's config has no model.size: it was not written by "
                              "train.py (which saves the run's config beside the weights)")
    overrides = model.get("overrides") or {}
    return get_model_config(model["size"], **dict(overrides))


def _leaf_sharding(sharding):
    """(model path, ShapeDtypeStruct) -> Sharding, from restore_policy's `sharding` argument."""
    if sharding is None:
        dev = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        return lambda path, x: dev
    if isinstance(sharding, jax.sharding.Mesh):
        sharding = jax.sharding.NamedSharding(sharding, jax.sharding.PartitionSpec())
    if isinstance(sharding, jax.sharding.Sharding):
        return lambda path, x: sharding
    if callable(sharding):
        return sharding
    raise TypeError(f"sharding={sharding!r}: pass None (the first device), a Mesh (replicated on it), "
                    f"a jax.sharding.Sharding, or a function (path, ShapeDtypeStruct) -> Sharding")


def path_key(path) -> tuple[str, ...]:
    """A pytree key path as its names, e.g. ('language_model', 'embed_tokens', 'value')."""
    out = []
    for k in path:
        for attr in ("key", "name", "idx"):
            if hasattr(k, attr):
                out.append(str(getattr(k, attr)))
                break
        else:
            out.append(str(k))
    return tuple(out)


def _saved_weight_paths(state_dir: str) -> set[tuple[str, ...]] | None:
    """Key paths under trainable/ and frozen/ from Orbax's tree metadata file (JSON; no array is
    opened: Orbax's own metadata() opens every array, the optimizer's included). None if unreadable."""
    try:
        with open(os.path.join(state_dir, "_METADATA")) as f:
            tree = json.load(f)["tree_metadata"]
        paths = {tuple(str(k["key"]) for k in v["key_metadata"]) for v in tree.values()}
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return {p for p in paths if len(p) > 1 and p[0] in PARAM_ITEMS}  # ('frozen',): an empty State


def _check_against_saved(item: dict, state_dir: str) -> None:
    """Every weight the model needs is in the checkpoint and nothing else is: partial restore would
    otherwise skip saved weights the model lacks. Shapes are checked by Orbax on restore."""
    have = _saved_weight_paths(state_dir)
    if have is None:
        return
    want = {path_key(p) for p, _ in jax.tree_util.tree_flatten_with_path(item)[0]}
    missing, extra = sorted(want - have), sorted(have - want)
    if missing or extra:
        fmt = lambda ks: ", ".join("/".join(k) for k in ks[:4]) + (" ..." if len(ks) > 4 else "")  # noqa: E731
        parts = ([f"it lacks {len(missing)} weights the model has ({fmt(missing)})"] if missing else []) + \
                ([f"it holds {len(extra)} weights the model lacks ({fmt(extra)})"] if extra else [])
        raise CheckpointError(f"{state_dir} does not match the model its config describes: {'; '.join(parts)}. "
                              f"Restore it with the evla_jax version that wrote it")


def restore_policy(directory: str, step: int | None = None, *, sharding=None):
    """A trained policy's weights: (model_config, graphdef, params, metadata).

    directory: a run's workdir or its checkpoints/ folder; step: default the latest.
    Only state/trainable and state/frozen are read (Orbax partial restore): no optimizer is
    built and no optimizer state, rng or step is read. `nnx.merge(graphdef, params)` is the model
    in its training layout (models/inference.py:prepare_inference gives the serving one).
    sharding: where the weights go: None = the first device; a Mesh (replicated on it); a
    jax.sharding.Sharding for every weight; or a function (path, ShapeDtypeStruct) -> Sharding,
    path being the weight's key path in the model, e.g. ('language_model', 'embed_tokens', 'value').
    The saved layout does not matter: a checkpoint written on 8 devices restores onto 1.
    metadata: {"config", "dataset_statistics", "data", "example_batch"} as saved (JSON), plus
    "step" (the step folder restored) and "directory" (the checkpoints folder).
    """
    from flax import nnx

    from evla_jax.models.lora import trainable_filter

    leaf_sharding = _leaf_sharding(sharding)
    ckpt = Checkpointer(checkpoint_dir(directory), async_save=False)
    try:
        step = ckpt._resolve(step)
        meta = ckpt.restore_metadata(step)
        if not meta["config"]:
            raise CheckpointError(f"checkpoint step {step} in {ckpt.directory} holds no config: it was "
                                  f"not written by train.py, which saves the run's config with the weights")
        mcfg = model_config_from(meta["config"])
        abstract_model = nnx.eval_shape(lambda: mcfg.create(jax.random.PRNGKey(0)))
        graphdef3, trainable, frozen = nnx.split(abstract_model, trainable_filter(mcfg), ...)
        item = {"trainable": trainable, "frozen": frozen}
        item = jax.tree_util.tree_map_with_path(
            lambda p, x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=leaf_sharding(path_key(p)[1:], x)),
            item)
        state_dir = os.path.join(ckpt.directory, str(step), "state")
        if os.path.isdir(state_dir):
            _check_against_saved(item, state_dir)
        args = ocp.args.Composite(state=ocp.args.PyTreeRestore(
            item=item, restore_args=ocp.checkpoint_utils.construct_restore_args(item), partial_restore=True))
        try:
            restored = ckpt.manager.restore(step, args=args)["state"]
        except Exception as e:  # orbax raises many types for truncated/corrupt files
            _quiet_closed_loop_callbacks()
            older = [s for s in ckpt.all_steps() if s < step]
            fix = (f"pass --step={max(older)} (the previous checkpoint) or move the step folder away" if older
                   else "train it again")
            raise CheckpointError(
                f"the weights of checkpoint step {step} in {ckpt.directory} could not be restored "
                f"({short_error(e)}); the step may be corrupt or truncated: {fix}") from e
    finally:
        ckpt.close()
    unfilled = [p for p, x in jax.tree_util.tree_flatten_with_path(restored)[0] if not isinstance(x, jax.Array)]
    if unfilled:
        raise CheckpointError(f"checkpoint step {step} in {ckpt.directory} lacks "
                              f"{'/'.join(path_key(unfilled[0]))} (and {len(unfilled) - 1} more)")
    graphdef, params = nnx.split(nnx.merge(graphdef3, restored["trainable"], restored["frozen"]))
    meta = dict(meta, step=int(step), directory=ckpt.directory)
    return mcfg, graphdef, params, meta
