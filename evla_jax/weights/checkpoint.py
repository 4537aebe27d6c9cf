"""The imported-weights checkpoint: params-only Orbax trees + everything needed to use them.

    CKPT_DIR/params/gNNNN/            Orbax (StandardCheckpointer) trees of the model's nnx.Param arrays,
                                      <= 1 GiB each, so neither writing nor reading holds the model twice
    CKPT_DIR/params/index.json        array path -> (group, shape, dtype)
    CKPT_DIR/model_config.json        the ModelConfig the arrays belong to (lora_rank 0: no adapters)
    CKPT_DIR/dataset_statistics.json  OpenVLA's action/proprio statistics (when the source had them)
    CKPT_DIR/tokenizer.model          the Llama SentencePiece model (when the source had it)
    CKPT_DIR/hf_extra/                other HF side files (tokenizer/processor configs), for export
    CKPT_DIR/unused_tensors.safetensors  tensors OpenVLA stores but the VLA never runs, for export
    CKPT_DIR/import_manifest.json     source files, coverage counts, notes

    state = load_imported(ckpt_dir, model_config_or_state, shardings=None)   # -> nnx.State (Params)
    init_params = make_init_params(ckpt_dir)   # trainer hook: (trainable, frozen) -> (trainable, frozen)

Loading matches parameters by path, casts to the target dtype, restores straight onto the given
shardings, and converts between stacked (scan_layers=True) and per-layer LLM layouts. LoRA
parameters are never in the checkpoint and keep their init; the action head / proprio projector
keep theirs when the checkpoint lacks them; any other missing parameter is an error.
The folder is written under a temporary name and renamed into place.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from evla_jax import atomic
from evla_jax.weights.hf_config import load_model_config, model_config_to_dict
from evla_jax.atomic import write_json_atomic

PARAMS = "params"
INDEX = "index.json"
GROUP_BYTES = 1 << 30  # arrays per Orbax tree: bounds the host memory of an import
MODEL_CONFIG = "model_config.json"
STATS = "dataset_statistics.json"
TOKENIZER = "tokenizer.model"
HF_EXTRA = "hf_extra"
UNUSED = "unused_tensors.safetensors"
MANIFEST = "import_manifest.json"
NEW_MODULES = ("action_head", "proprio_projector")  # may be absent from a checkpoint: stay at init


class ImportedCheckpointError(RuntimeError):
    pass


# ---------------------------------------------------------------- flat <-> nested
def param_leaves(state: nnx.State) -> dict:
    """{path tuple: Variable} for the plain nnx.Param leaves (LoRA factors excluded)."""
    return {tuple(p): v for p, v in nnx.to_flat_state(state)
            if isinstance(v, nnx.Param) and not isinstance(v, nnx.LoRAParam)}


def _nest(flat: dict) -> dict:
    out: dict = {}
    for path, x in flat.items():
        d = out
        for k in path[:-1]:
            d = d.setdefault(str(k), {})
        d[str(path[-1])] = x
    return out


def _flatten(tree, prefix=()) -> dict:
    out = {}
    for k, v in tree.items():
        key = prefix + (int(k) if isinstance(k, str) and k.isdigit() else k,)
        if isinstance(v, dict):
            out.update(_flatten(v, key))
        else:
            out[key] = v
    return out


@functools.lru_cache(maxsize=8)
def _abstract_params(cfg) -> tuple:
    model = nnx.eval_shape(lambda: cfg.create(jax.random.key(0)))
    return tuple((p, tuple(v.get_value().shape), np.dtype(v.get_value().dtype))
                 for p, v in param_leaves(nnx.state(model)).items())


def abstract_params(cfg) -> dict:
    """{path: (shape, dtype)} of a ModelConfig's non-LoRA Params (traced, never materialised; cached)."""
    return {p: (s, d) for p, s, d in _abstract_params(cfg)}


# ---------------------------------------------------------------- save
class Lazy(NamedTuple):
    """An array produced only when its group is written (import converts tensors this way)."""

    shape: tuple
    dtype: np.dtype
    produce: Callable[[], np.ndarray]


def _name(path: tuple) -> str:
    return ".".join(str(k) for k in path)


def _key(name: str) -> tuple:
    return tuple(int(k) if k.isdigit() else k for k in name.split("."))


def _groups(params: dict, group_bytes: int) -> list[list]:
    groups, cur, size = [], [], 0
    for path, x in params.items():
        n = int(np.prod(x.shape, dtype=np.int64)) * np.dtype(x.dtype).itemsize
        if cur and size + n > group_bytes:
            groups.append(cur)
            cur, size = [], 0
        cur.append(path)
        size += n
    return groups + ([cur] if cur else [])


def write_params(params_dir: str, params: dict, group_bytes: int = GROUP_BYTES) -> dict:
    """params {path: array | Lazy} -> Orbax trees params/gNNNN (<= group_bytes each) + params/index.json.

    One group is materialised at a time, so writing a 7B model never holds it all in host memory.
    """
    import orbax.checkpoint as ocp

    os.makedirs(params_dir, exist_ok=True)
    index = {"format": 1, "groups": [], "arrays": {}}
    ckptr = ocp.StandardCheckpointer()
    for g, paths in enumerate(_groups(params, group_bytes)):
        name = f"g{g:04d}"
        tree = {}
        for p in paths:
            x = params[p]
            x = x.produce() if isinstance(x, Lazy) else x
            if tuple(x.shape) != tuple(params[p].shape) or np.dtype(x.dtype) != np.dtype(params[p].dtype):
                raise ImportedCheckpointError(f"{_name(p)}: produced {x.shape} {x.dtype}, declared "
                                              f"{params[p].shape} {params[p].dtype}")
            tree[p] = x
            index["arrays"][_name(p)] = {"group": name, "shape": [int(d) for d in x.shape],
                                         "dtype": np.dtype(x.dtype).name}
        ckptr.save(os.path.join(params_dir, name), _nest(tree))
        ckptr.wait_until_finished()
        index["groups"].append(name)
        del tree
    write_json_atomic(os.path.join(params_dir, INDEX), index)
    return index


def is_imported(folder: str) -> bool:
    """A folder save_imported wrote (its manifest and model config): what --overwrite may replace."""
    return os.path.isfile(os.path.join(folder, MANIFEST)) and os.path.isfile(os.path.join(folder, MODEL_CONFIG))


def check_out(out_dir: str, overwrite: bool) -> None:
    """Before any work: --out is new, or (--overwrite) an imported checkpoint or an empty folder."""
    try:
        atomic.check_replace(out_dir, overwrite, is_imported, what="imported checkpoint")
    except FileExistsError as e:
        raise ImportedCheckpointError(str(e)) from None


def save_imported(out_dir: str, params: dict, model_config, *, dataset_statistics: Optional[dict] = None,
                  tokenizer: Optional[str] = None, hf_extra: Optional[list] = None,
                  unused_writer: Optional[Callable[[str], None]] = None, manifest: Optional[dict] = None,
                  overwrite: bool = False, group_bytes: int = GROUP_BYTES) -> str:
    """Write `params` {path tuple: np.ndarray | jax.Array | Lazy} and the side files; returns out_dir."""
    out_dir = os.path.abspath(out_dir)
    check_out(out_dir, overwrite)
    with atomic.new_folder(out_dir, is_imported, what="imported checkpoint") as tmp:
        write_params(os.path.join(tmp, PARAMS), params, group_bytes)
        write_json_atomic(os.path.join(tmp, MODEL_CONFIG), model_config_to_dict(model_config))
        if dataset_statistics:
            write_json_atomic(os.path.join(tmp, STATS), dataset_statistics)
        if tokenizer:
            shutil.copyfile(tokenizer, os.path.join(tmp, TOKENIZER))
        for f in hf_extra or []:
            os.makedirs(os.path.join(tmp, HF_EXTRA), exist_ok=True)
            shutil.copyfile(f, os.path.join(tmp, HF_EXTRA, os.path.basename(f)))
        if unused_writer is not None:
            unused_writer(os.path.join(tmp, UNUSED))
        write_json_atomic(os.path.join(tmp, MANIFEST), manifest or {})
    return out_dir


# ---------------------------------------------------------------- load
def _check_dir(ckpt_dir: str):
    if not os.path.isfile(os.path.join(ckpt_dir, PARAMS, INDEX)):
        raise ImportedCheckpointError(
            f"{ckpt_dir!r} is not an imported checkpoint (no {PARAMS}/{INDEX}): create one with "
            f"python -m evla_jax.weights.import_openvla --src=HF_DIR --out={ckpt_dir}")


def checkpoint_metadata(ckpt_dir: str) -> dict:
    """{path tuple: (shape, dtype, group)} of the stored arrays, without reading them."""
    _check_dir(ckpt_dir)
    with open(os.path.join(ckpt_dir, PARAMS, INDEX)) as f:
        index = json.load(f)
    if index.get("format") != 1:
        raise ImportedCheckpointError(f"{ckpt_dir}: params index format {index.get('format')} is not known here")
    return {_key(n): (tuple(m["shape"]), np.dtype(m["dtype"]), m["group"]) for n, m in index["arrays"].items()}


def load_config(ckpt_dir: str):
    return load_model_config(os.path.join(ckpt_dir, MODEL_CONFIG))


def _match(stored: dict, target: dict) -> dict:
    """target path -> ("direct", stored path) | ("stack", [stored paths]) | ("unstack", stored path, i)."""
    plan, used = {}, set()
    for p in target:
        if p in stored:
            plan[p] = ("direct", p)
            used.add(p)
        elif p[:2] == ("language_model", "layers") and len(p) > 2 and isinstance(p[2], int):
            q = p[:2] + p[3:]  # target per-layer, stored stacked
            if q in stored:
                plan[p] = ("unstack", q, p[2])
                used.add(q)
        elif p[:2] == ("language_model", "layers"):
            n = target[p][0][0]
            qs = [p[:2] + (i,) + p[2:] for i in range(n)]  # target stacked, stored per layer
            if all(q in stored for q in qs):
                plan[p] = ("stack", qs)
                used.update(qs)
    return plan, used


def _resolve_sharding(shardings, path, shape):
    if shardings is None:
        return None
    if isinstance(shardings, jax.sharding.Sharding):
        return shardings
    if callable(shardings):
        return shardings(path, shape)
    if isinstance(shardings, dict):
        s = shardings.get(path)
        return s
    raise TypeError(f"shardings must be None, a Sharding, a callable (path, shape) -> Sharding or a dict; "
                    f"got {type(shardings).__name__}")


def _left_at_init(ckpt_dir: str) -> tuple:
    try:
        with open(os.path.join(ckpt_dir, MANIFEST)) as f:
            return tuple(json.load(f).get("left_at_init", ()))
    except (OSError, ValueError):
        return ()


def read_params(ckpt_dir: str, want: dict, shardings=None, strict: bool = True) -> dict:
    """{target path: jax.Array} for every target parameter the checkpoint holds (see module doc).

    `want`: {path tuple: (shape, dtype)} of the target's non-LoRA Params.
    """
    import orbax.checkpoint as ocp

    ckpt_dir = os.path.abspath(ckpt_dir)
    stored = checkpoint_metadata(ckpt_dir)
    optional = NEW_MODULES + _left_at_init(ckpt_dir)
    plan, used = _match(stored, want)
    extra = sorted(".".join(map(str, p)) for p in stored if p not in used)
    if extra and strict:
        raise ImportedCheckpointError(
            f"{ckpt_dir} holds {len(extra)} arrays the target model lacks ({extra[:6]}): the model config differs "
            f"from {MODEL_CONFIG} there (e.g. use_proprio, chunk/action dims); build the model from that config")
    missing = sorted(".".join(map(str, p)) for p in want
                     if p not in plan and not ".".join(map(str, p)).startswith(optional))
    if missing:
        raise ImportedCheckpointError(f"{ckpt_dir} lacks {len(missing)} parameters of the target model: {missing[:6]}")
    for p, how in plan.items():
        shape, _ = want[p]
        if how[0] == "direct":
            got = stored[how[1]][0]
        elif how[0] == "unstack":
            got = stored[how[1]][0][1:]
        else:
            got = (len(how[1]),) + stored[how[1][0]][0]
        if tuple(got) != tuple(shape):
            raise ImportedCheckpointError(f"parameter {'.'.join(map(str, p))}: checkpoint shape {tuple(got)} != "
                                          f"model shape {tuple(shape)}; the model config does not match the checkpoint")

    # restore: direct leaves straight onto their shardings, converted ones via the default device
    restore_tgt = {}
    for p, how in plan.items():
        if how[0] == "direct":
            sh = _resolve_sharding(shardings, p, want[p][0])
            restore_tgt[how[1]] = jax.ShapeDtypeStruct(want[p][0], want[p][1], sharding=sh)
    for p, how in plan.items():
        for q in ([how[1]] if how[0] != "stack" else how[1]):
            if q not in restore_tgt:
                restore_tgt[q] = jax.ShapeDtypeStruct(stored[q][0], want[p][1])
    by_group: dict = {}
    for q in stored:  # orbax restores whole trees: unused leaves at their stored dtype (strict=False only)
        restore_tgt.setdefault(q, jax.ShapeDtypeStruct(stored[q][0], stored[q][1]))
        by_group.setdefault(stored[q][2], {})[q] = restore_tgt[q]
    restored = {}
    ckptr = ocp.StandardCheckpointer()
    try:
        for g, tgt in by_group.items():  # one group's arrays at a time
            restored.update(_flatten(ckptr.restore(os.path.join(ckpt_dir, PARAMS, g), _nest(tgt))))
    except Exception as e:
        raise ImportedCheckpointError(f"could not restore {ckpt_dir}/{PARAMS} ({type(e).__name__}: {e}); the folder may "
                                      f"be incomplete: re-run the import") from e
    out = {}
    for p, how in plan.items():
        if how[0] == "direct":
            out[p] = restored[how[1]]
            continue
        if how[0] == "unstack":
            x = restored[how[1]][how[2]]
        else:
            x = jnp.stack([restored[q] for q in how[1]])
        sh = _resolve_sharding(shardings, p, want[p][0])
        out[p] = jax.device_put(x, sh) if sh is not None else x
    return out


def load_imported(ckpt_dir: str, model_config=None, shardings=None, strict: bool = True) -> nnx.State:
    """nnx.State of the checkpoint's Params for `model_config` (default: the stored model_config.json).

    `model_config` may also be an nnx.State / nnx.Module (abstract or concrete) whose Params define
    the target paths, shapes and dtypes. `shardings`: None, one Sharding, a dict {path: Sharding},
    or a callable (path, shape) -> Sharding; arrays are restored straight onto them.
    """
    target = model_config if model_config is not None else load_config(ckpt_dir)
    if hasattr(target, "create") and hasattr(target, "llm_depth"):
        want = abstract_params(target)
        arrays = read_params(ckpt_dir, want, shardings, strict)
        return nnx.from_flat_state({p: nnx.Param(a) for p, a in arrays.items()})
    if isinstance(target, nnx.Module):
        target = nnx.state(target)
    leaves = param_leaves(target)
    want = {p: (tuple(v.get_value().shape), np.dtype(v.get_value().dtype)) for p, v in leaves.items()}
    arrays = read_params(ckpt_dir, want, shardings, strict)
    return nnx.from_flat_state({p: leaves[p].replace(a) for p, a in arrays.items()})


# ---------------------------------------------------------------- trainer hook
_HOST_CACHE: dict = {}


def _is_tracer(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def make_init_params(ckpt_dir: str, max_constant_bytes: int = 1 << 28) -> Callable:
    """`init_params(trainable, frozen) -> (trainable, frozen)` filling every non-LoRA Param from the checkpoint.

    Call it with concrete (sharded) states, e.g. right after the trainer's jitted random init: arrays
    are restored onto the shardings the incoming arrays already have. Called under jit (traced
    states), the weights become compile-time constants; that is only allowed up to
    `max_constant_bytes` (debug/small models), since a 7B model must not be baked into a program.
    """
    ckpt_dir = os.path.abspath(ckpt_dir)
    _check_dir(ckpt_dir)

    def init_params(trainable, frozen):
        leaves = {**param_leaves(trainable), **param_leaves(frozen)}
        want = {p: (tuple(v.get_value().shape), np.dtype(v.get_value().dtype)) for p, v in leaves.items()}
        traced = any(_is_tracer(v.get_value()) for v in leaves.values())
        if not traced:
            sh = {p: getattr(v.get_value(), "sharding", None) for p, v in leaves.items()}
            arrays = read_params(ckpt_dir, want, sh)
        else:
            total = sum(int(np.prod(s)) * d.itemsize for s, d in want.values())
            if total > max_constant_bytes:
                raise ImportedCheckpointError(
                    f"init_params was called inside jit for a {total / 2**30:.1f} GiB model: the imported weights "
                    f"would be baked into the program. Call it on the concrete state after the jitted init "
                    f"(see evla_jax/weights/MODEL_REQUESTS.md)")
            key = (ckpt_dir, tuple(sorted((p, s, str(d)) for p, (s, d) in want.items())))
            if key not in _HOST_CACHE:
                _HOST_CACHE[key] = {p: np.asarray(a) for p, a in read_params(ckpt_dir, want).items()}
            arrays = {p: jnp.asarray(a) for p, a in _HOST_CACHE[key].items()}

        def fill(state):
            flat = dict(nnx.to_flat_state(state))
            for p, v in flat.items():
                if p in arrays and isinstance(v, nnx.Param) and not isinstance(v, nnx.LoRAParam):
                    flat[p] = v.replace(arrays[p])
            return nnx.from_flat_state(flat)

        return fill(trainable), fill(frozen)

    return init_params
