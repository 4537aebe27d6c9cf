"""Export a trained policy as a portable folder: a `jax.export` artifact plus its weights.

    python -m evla_jax.export --checkpoint=runs/sim/checkpoints --out=exports/sim
    python -m evla_jax.export --checkpoint=DIR --out=DIR --ensembler=act_temporal --dataset=NAME

The folder (written atomically: a temporary sibling folder, then one rename; a killed export's
folder is removed by the next export to the same --out):
  policy_step.jaxexport   StableHLO of  preprocessing -> policy forward -> unnormalization ->
                          ensembler step, for platforms cpu and cuda, symbolic batch "b";
                          the weights are its first argument, never baked in
  policy_init.jaxexport   the ensembler's initial state for a batch
  params.safetensors      the weights, one tensor per leaf, named by their pytree path
  dataset_statistics.json the dataset's statistics (OpenVLA's layout) the actions are unnormalized with
  tokenizer.model         the SentencePiece model (absent for the built-in byte tokenizer)
  manifest.json           shapes, dtypes, conventions, versions and sha256 of every file

Calling convention of policy_step (what evla_jax/export_runtime.py does):
  (params: list, ens_state: list, inputs: dict) -> (ens_state: list, outputs: dict)
  inputs:  image "b S S 3" uint8 (S = manifest policy.input_image_size), tokens "b L" int32,
           token_mask "b L" bool, action_start "b" int32, query "b" bool (a fresh prediction is
           used), reset "b" bool (episode start: reset the ensembler first), new_task "b" bool,
           [wrist_image "b S S 3" uint8], [proprio "b P" float32, UNnormalized]
  outputs: actions "b K D" (execute actions[:horizon]), horizon "b" int32, mad "b K",
           cont / disc "b K D" (unnormalized chunks of both heads), confidence "b K D"
All actions are in the dataset's units (unnormalized); the gripper is 1 = open .. 0 = closed.

Serving layout (--serving-layout, default "auto"): the weights and program of the layout the
artifact serves (models/inference.py: fused = LoRA merged, layers unrolled, q|k|v and gate|up fused,
bf16; int8 / int4 = fused + weight-only int8 / int4 decoder GEMMs; fp8 = fused + e4m3 decoder GEMMs;
as_trained = the training layout). "auto" applies evla_jax/serving.py's rule: the fastest layout of
the measured table (evla_jax/serving_layouts.json, package data, or --serving-table) whose accuracy
against PyTorch bf16 meets the bar (KL over bins <= 1e-3, discrete ids equal, continuous rel. error
<= 3e-2), for this model size; with no table, or no row for the size, or none within the bar:
"fused". The manifest records the layout, the rule and the row it came from (model.serving_layout,
model.serving_choice). int4 and fp8 weights are stored encoded in params.safetensors (it has no such
dtypes; export_runtime.decode_param restores them, manifest params.encoding names them).

`export_policy(...)` is the core the CLI wraps; tests call it with a model built in the test.
Loading needs jax only (export_runtime.py); this file imports the model and, for --checkpoint,
trained_policy.create_trained_policy (the one constructor evaluation uses too: weights only, the
same dataset, crop and action-mode rules, the transform of transforms.py traced into the program).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import shutil
import sys
from typing import Any, Mapping, Optional

if __name__ == "__main__":  # run as `python -m evla_jax.export`: quiet start-up first
    from evla_jax import cli

    cli.quiet()

import jax  # noqa: E402
import jax.numpy as jnp
import numpy as np

from evla_jax import atomic, serving
from evla_jax.actions import tokenizer as tok_lib
from evla_jax.export_runtime import sha256_file
from evla_jax.trained_policy import select_statistics

FORMAT_VERSION = 1
STEP_FILE = "policy_step.jaxexport"
INIT_FILE = "policy_init.jaxexport"
PARAMS_FILE = "params.safetensors"
STATS_FILE = "dataset_statistics.json"
TOKENIZER_FILE = "tokenizer.model"
MANIFEST_FILE = "manifest.json"
PLATFORMS = ("cpu", "cuda")


# ----------------------------------------------------------------------------- statistics


def _stat_arrays(entry: dict, key: str, dim: int, default_mask) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    s = entry[key]
    q01 = np.asarray(s["q01"], np.float32)
    q99 = np.asarray(s["q99"], np.float32)
    mask = np.asarray(s.get("mask", default_mask), bool)
    if q01.shape != (dim,) or q99.shape != (dim,) or mask.shape != (dim,):
        raise ValueError(f"{key} statistics have shapes q01 {q01.shape}, q99 {q99.shape}, mask "
                         f"{mask.shape}; the model needs {dim} dims: were they computed on another dataset?")
    return q01, q99, mask


# ----------------------------------------------------------------------------- the traced policy


def _flatten_params(params) -> tuple[list[str], list, Any]:
    flat, treedef = jax.tree_util.tree_flatten_with_path(params)
    names = [jax.tree_util.keystr(p) for p, _ in flat]
    if len(set(names)) != len(names):
        raise ValueError("two parameters share one pytree path name; cannot name them in the file")
    return names, [leaf for _, leaf in flat], treedef


SERVING_LAYOUTS = ("auto",) + serving.EXPORTABLE


def _existing_layout(cfg) -> str | None:
    """The serving layout a config already is (None: a training layout)."""
    if cfg.weight_quant:
        return cfg.weight_quant
    return "fused" if cfg.fused_projections else None


def build_policy_fns(graphdef, params, model_config, entry: dict, ensembler, input_image_size: int,
                     center_crop_scale: float, serving_layout: str = "fused"):
    """(step, init, names, leaves, cfg): the two functions that get exported, the weights, and the
    model config of the layout they serve.

    serving_layout: one of serving.EXPORTABLE (not "auto": export_policy resolves it), applied with
    models/inference.py:to_serving_layout; a model already in an inference layout is kept as is."""
    from flax import nnx

    from evla_jax.actions.ensemblers import ChunkPrediction
    from evla_jax.actions.normalize import default_mask
    from evla_jax.models import inference, vla
    from evla_jax.transforms import inference_observation

    if serving_layout not in serving.EXPORTABLE:
        raise ValueError(f"serving_layout={serving_layout!r}; use one of {SERVING_LAYOUTS}")
    if isinstance(params, (tuple, list)):  # (trainable, frozen) of a 3-way split: re-split 2-way
        graphdef, params = nnx.split(nnx.merge(graphdef, *params))
    cfg = model_config
    have = _existing_layout(cfg)
    if have is not None and have != serving_layout:
        raise ValueError(f"the model is already in the {have!r} serving layout; export it with "
                         f"serving_layout={have!r} or pass its trained-layout state")
    if have is None and serving_layout != "as_trained":
        cfg, graphdef, params = inference.to_serving_layout(cfg, params, serving_layout)
    names, leaves, treedef = _flatten_params(params)
    a_q01, a_q99, a_mask = _stat_arrays(entry, "action", cfg.action_dim, default_mask(cfg.action_dim))
    stats = {}
    if cfg.use_proprio:
        if "proprio" not in entry:
            raise KeyError("the model uses proprio but the statistics have no 'proprio' entry")
        stats["p_q01"], stats["p_q99"], stats["p_mask"] = _stat_arrays(entry, "proprio", cfg.proprio_dim,
                                                                       np.ones(cfg.proprio_dim, bool))
    ens_treedef = jax.tree_util.tree_structure(ensembler.init(1))

    def step(param_leaves, ens_leaves, inputs):
        state = jax.tree_util.tree_unflatten(treedef, param_leaves)
        ens_state = jax.tree_util.tree_unflatten(ens_treedef, ens_leaves)
        ens_state = ensembler.reset_task(ens_state, inputs["new_task"])
        ens_state = ensembler.reset(ens_state, inputs["reset"] | inputs["new_task"])
        obs = inference_observation(  # the evaluator's transform (transforms.py), traced into the artifact
            inputs, (inputs["tokens"], inputs["token_mask"], inputs["action_start"]), stats,
            image_size=cfg.image_size, crop_scale=center_crop_scale, use_proprio=cfg.use_proprio,
            use_wrist=cfg.use_wrist)
        out = vla.predict(graphdef, state, obs)
        pred = ChunkPrediction.from_policy_output(out, a_q01, a_q99, a_mask)
        pred = dataclasses.replace(pred, confidence=pred.confidence.astype(jnp.float32))
        ens_state, eo = ensembler.step(ens_state, pred, inputs["query"])
        outputs = dict(actions=eo.actions.astype(jnp.float32), horizon=eo.horizon.astype(jnp.int32),
                       mad=eo.mad.astype(jnp.float32), cont=pred.cont, disc=pred.disc,
                       confidence=pred.confidence)
        return jax.tree_util.tree_leaves(ens_state), outputs

    def init(query):
        return jax.tree_util.tree_leaves(ensembler.init(query.shape[0]))

    return step, init, names, leaves, cfg


def input_specs(model_config, input_image_size: int, batch) -> dict:
    cfg, S, L = model_config, input_image_size, model_config.max_tokens
    sds = jax.ShapeDtypeStruct
    spec = dict(image=sds((batch, S, S, 3), jnp.uint8), tokens=sds((batch, L), jnp.int32),
                token_mask=sds((batch, L), jnp.bool_), action_start=sds((batch,), jnp.int32),
                query=sds((batch,), jnp.bool_), reset=sds((batch,), jnp.bool_),
                new_task=sds((batch,), jnp.bool_))
    if cfg.use_wrist:
        spec["wrist_image"] = sds((batch, S, S, 3), jnp.uint8)
    if cfg.use_proprio:
        spec["proprio"] = sds((batch, cfg.proprio_dim), jnp.float32)
    return spec


def _aval_json(tree) -> dict:
    def one(a):
        return {"shape": [d if isinstance(d, int) else str(d) for d in a.shape], "dtype": str(a.dtype)}

    return {k: one(v) for k, v in tree.items()} if isinstance(tree, dict) else [one(v) for v in tree]


# ----------------------------------------------------------------------------- files


def _versions() -> dict:
    import flax
    import jaxlib

    return {"jax": jax.__version__, "jaxlib": jaxlib.__version__, "flax": flax.__version__,
            "numpy": np.__version__, "python": sys.version.split()[0]}


def is_export(folder: str) -> bool:
    """Whether `folder` is an exported policy this module wrote (its manifest.json names a format,
    its files and a policy): the only kind of folder --overwrite replaces."""
    try:
        with open(os.path.join(folder, MANIFEST_FILE), encoding="utf-8") as f:
            m = json.load(f)
    except (OSError, ValueError):
        return False
    return isinstance(m, dict) and {"format", "files", "policy"} <= set(m)


def check_out(out_dir: str, overwrite: bool) -> None:
    """--out may be new, or (with --overwrite) an earlier export or an empty folder; anything else
    (a user's folder, a file) is refused before any work, and nothing is deleted."""
    atomic.check_replace(out_dir, overwrite, is_export, what="policy export", flag="--out")


def parse_ensembler_config(text: str) -> dict:
    """--ensembler-config's JSON object, or ValueError naming the flag and the fix."""
    try:
        value = json.loads(text)
    except ValueError as e:
        raise ValueError(f"--ensembler-config={text!r} is not valid JSON ({e}): pass a JSON object, "
                         f"e.g. --ensembler-config='{{\"threshold\": 0.03}}'") from None
    if not isinstance(value, dict):
        raise ValueError(f"--ensembler-config={text!r} is a JSON {type(value).__name__}, not an object: pass "
                         f"e.g. --ensembler-config='{{\"threshold\": 0.03}}'")
    return value


def export_policy(graphdef, params, model_config, statistics: Mapping, tokenizer_path: Optional[str],
                  out_dir: str, *, ensembler: str = "adahorizon", ensembler_config: Optional[dict] = None,
                  dataset: Optional[str] = None, action_mode: Optional[str] = None,
                  input_image_size: Optional[int] = None, center_crop_scale: float = 0.9,
                  platforms=PLATFORMS, overwrite: bool = False, source: Optional[dict] = None,
                  serving_layout: str = "auto", serving_table: Optional[str] = None) -> str:
    """Write the portable policy folder `out_dir`; returns its path.

    params: the model's nnx.State (or (trainable, frozen) of a 3-way split with `graphdef`).
    statistics: OpenVLA's dataset_statistics dict; `dataset` picks an entry when it holds several.
    action_mode: "delta" | "absolute"; None = read from the dataset's DatasetSpec.
    input_image_size: the side of the square frames the artifact takes (default: the model's
    image size); frames are resized to the model's size as the data loader does, then
    center-cropped to `center_crop_scale` of the area (1.0: no crop), as evaluation does.
    serving_layout: "auto" (default: the rule in the module docstring, reading `serving_table`
    or serving.default_table_path()), or one of serving.EXPORTABLE.
    """
    from jax import export as jexport
    from safetensors.numpy import save_file

    from evla_jax.actions import registry

    out_dir = os.path.abspath(out_dir)
    check_out(out_dir, overwrite)  # before any work; --overwrite replaces only an export
    if not 0.0 < center_crop_scale <= 1.0:
        raise ValueError(f"center_crop_scale={center_crop_scale} must be in (0, 1] (0.9: OpenVLA's eval crop)")
    from evla_jax.trained_policy import action_mode_of

    dataset, entry = select_statistics(statistics, dataset)
    action_mode = action_mode_of(dataset, action_mode)  # the trained-policy constructor's rule
    # any registered ensembler by name (actions/registry.py); the variants that judge the heads in
    # normalized units get this dataset's q01 / q99, and the manifest keeps the full config
    # (statistics and calibrated thresholds included), from which registry.build rebuilds it
    a_q01, a_q99, _ = _stat_arrays(entry, "action", model_config.action_dim,
                                   [True] * (model_config.action_dim - 1) + [False])
    make = registry.factory(model_config.chunk_len, model_config.action_dim, a_q01, a_q99)
    ens, ens_cfg = make({**(ensembler_config or {}), "name": ensembler})
    ens_cfg = {k: (list(v) if isinstance(v, tuple) else v) for k, v in ens_cfg.items() if k != "name"}
    S = int(input_image_size or model_config.image_size)
    if serving_layout == "auto" and _existing_layout(model_config):
        layout, why = _existing_layout(model_config), {"rule": "the model was already in this layout"}
    else:
        layout, why = serving.resolve(serving_layout, model_config.name, serving_table)
    step, init, names, leaves, serve_cfg = build_policy_fns(graphdef, params, model_config, entry, ens, S,
                                                            center_crop_scale, layout)

    (b,) = jexport.symbolic_shape("b")
    p_spec = [jax.ShapeDtypeStruct(np.shape(x), x.dtype) for x in leaves]
    e_spec = jax.eval_shape(init, jax.ShapeDtypeStruct((b,), jnp.bool_))
    in_spec = input_specs(model_config, S, b)
    _, out_spec = jax.eval_shape(step, p_spec, e_spec, in_spec)
    step_exp = jexport.export(jax.jit(step), platforms=list(platforms))(p_spec, e_spec, in_spec)
    init_exp = jexport.export(jax.jit(init), platforms=list(platforms))(jax.ShapeDtypeStruct((b,), jnp.bool_))

    with atomic.new_folder(out_dir, is_export, what="policy export") as tmp:  # overwrite: only an export
        with open(os.path.join(tmp, STEP_FILE), "wb") as f:
            f.write(step_exp.serialize())
        with open(os.path.join(tmp, INIT_FILE), "wb") as f:
            f.write(init_exp.serialize())
        from evla_jax.export_runtime import encode_param
        from evla_jax.models.inference import weight_bytes

        stored, encoding = {}, {}
        for n, x in zip(names, leaves):
            stored[n], kind = encode_param(x)
            if kind:
                encoding[n] = kind
        save_file(stored, os.path.join(tmp, PARAMS_FILE))
        with open(os.path.join(tmp, STATS_FILE), "w") as f:
            json.dump({dataset: entry}, f, indent=2)
        tok = {"kind": "byte", "file": None}
        if tokenizer_path is not None and tok_lib.is_builtin(tokenizer_path):
            tok = {"kind": "builtin", "name": tokenizer_path, "file": None}
        elif tokenizer_path is not None:
            src = os.path.join(tokenizer_path, TOKENIZER_FILE) if os.path.isdir(tokenizer_path) else tokenizer_path
            if not os.path.isfile(src):
                raise FileNotFoundError(f"no tokenizer model at {tokenizer_path!r}; pass the checkpoint's "
                                        f"tokenizer.model, or None for the byte tokenizer")
            shutil.copyfile(src, os.path.join(tmp, TOKENIZER_FILE))
            tok = {"kind": "sentencepiece", "file": TOKENIZER_FILE}
        cfg = model_config
        manifest = {
            "format": FORMAT_VERSION,
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "versions": _versions(),
            "platforms": list(platforms),
            "model": {"name": cfg.name, "image_size": cfg.image_size, "max_tokens": cfg.max_tokens,
                      "prompt": cfg.prompt,
                      "chunk_len": cfg.chunk_len, "action_dim": cfg.action_dim,
                      "vocab_size": cfg.vocab_size, "use_proprio": cfg.use_proprio,
                      "proprio_dim": cfg.proprio_dim, "use_wrist": cfg.use_wrist,
                      "dtype": cfg.dtype, "param_dtype": cfg.param_dtype,
                      "serving_layout": layout, "serving_choice": why,
                      "weight_quant": serve_cfg.weight_quant,
                      "quant_group_size": serve_cfg.quant_group_size if serve_cfg.weight_quant == "int4" else None},
            "policy": {"dataset": dataset, "action_mode": action_mode, "gripper": "1 = open, 0 = closed",
                       "input_image_size": S, "center_crop_scale": float(center_crop_scale),
                       "ensembler": ensembler, "ensembler_config": ens_cfg},
            "tokenizer": tok,
            "inputs": _aval_json(in_spec),
            "outputs": _aval_json(out_spec),
            "params": {"file": PARAMS_FILE, "names": names, "encoding": encoding,
                       "count": int(sum(int(np.prod(np.shape(x))) for x in leaves)),
                       "device_bytes": weight_bytes(leaves)},
            "ensembler_state": _aval_json(list(e_spec)),
            "source": source or {},
            "files": {},
        }
        for fname in sorted(os.listdir(tmp)):
            p = os.path.join(tmp, fname)
            manifest["files"][fname] = {"sha256": sha256_file(p), "bytes": os.path.getsize(p)}
        with open(os.path.join(tmp, MANIFEST_FILE), "w") as f:
            json.dump(manifest, f, indent=2)
    return out_dir


# ----------------------------------------------------------------------------- the CLI (--checkpoint)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="export a trained EverydayVLA checkpoint as a portable policy")
    p.add_argument("--checkpoint", required=True, help="a run workdir or its checkpoints/ folder")
    p.add_argument("--out", required=True)
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
    p.add_argument("--ensembler", default=None,
                   help="default: the one the run was evaluated with (its config's eval.ensembler), else adahorizon")
    p.add_argument("--ensembler-config", default="{}", help='JSON options, e.g. \'{"threshold": 0.03}\'')
    p.add_argument("--dataset", default=None, help="which dataset's statistics (OpenVLA's unnorm_key)")
    p.add_argument("--action-mode", choices=("delta", "absolute"), default=None)
    p.add_argument("--input-size", type=int, default=None, help="side of the frames the policy takes")
    p.add_argument("--center-crop", type=float, default=None,
                   help="eval crop area (default 0.9 if the run trained with crop augmentation, else 1)")
    p.add_argument("--tokenizer", default=None, help="tokenizer.model (default: the run's config)")
    p.add_argument("--platforms", default=",".join(PLATFORMS))
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--serving-layout", choices=SERVING_LAYOUTS, default="auto",
                   help="auto (default): the fastest measured layout within the accuracy bar, else fused "
                        "(see the module docstring); fused (bf16), int8 / int4 (weight-only decoder, "
                        "for small cards), fp8, as_trained")
    p.add_argument("--serving-table", default=None,
                   help="the measured table 'auto' reads (default: evla_jax/serving_layouts.json, package data)")
    p.add_argument("--debug", action="store_true", help="tracebacks instead of one-line errors (or EVLA_DEBUG=1)")
    a = p.parse_args(argv)
    ens_cfg = parse_ensembler_config(a.ensembler_config)  # bad input said before the restore
    check_out(a.out, a.overwrite)
    if not os.path.isdir(a.checkpoint):
        raise ValueError(f"--checkpoint={a.checkpoint}: no such folder; pass a run's workdir (train.py's "
                         f"--config.workdir, e.g. runs/sim_cpu) or its checkpoints/ folder")
    from evla_jax.trained_policy import create_trained_policy

    tp = create_trained_policy(a.checkpoint, a.step, dataset=a.dataset)  # weights only, one device
    out = export_policy(tp.graphdef, tp.params, tp.model_config, tp.statistics_table, a.tokenizer or tp.tokenizer_name,
                        a.out, ensembler=a.ensembler or tp.default_ensembler(), ensembler_config=ens_cfg,
                        dataset=tp.dataset, action_mode=a.action_mode, input_image_size=a.input_size,
                        center_crop_scale=tp.crop_scale if a.center_crop is None else a.center_crop,
                        platforms=tuple(a.platforms.split(",")), overwrite=a.overwrite,
                        serving_layout=a.serving_layout, serving_table=a.serving_table, source=tp.source)
    layout = ""
    if os.path.isfile(os.path.join(out, MANIFEST_FILE)):
        with open(os.path.join(out, MANIFEST_FILE)) as f:
            m = json.load(f)["model"]
        layout = f" (serving layout {m['serving_layout']}: {m['serving_choice'].get('reason', 'chosen')})"
    print(f"exported step {tp.step} of {tp.directory} to {out}{layout}")
    return 0


if __name__ == "__main__":
    cli.run(main, "evla_jax.export")
