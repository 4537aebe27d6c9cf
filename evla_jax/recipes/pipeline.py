"""train.py's whole job from one config: (collect the sim dataset if missing, to disk or into
memory) -> statistics -> data stream -> shared transform -> train (resumable) -> (evaluate in the
simulator).

The recipes layer sits above every stage: the stages are the library's own (evla_jax.sim.collect
via recipes/collect.py, evla_jax.data, evla_jax.transforms, evla_jax.training.trainer,
evla_jax.evaluation, evla_jax.weights); this file only wires them from the config, and none of them
imports it.
"""

from __future__ import annotations

import json
import os
from typing import Any

import jax

from evla_jax.recipes.collect import (  # noqa: F401  (the collection steps, under their old names too)
    COLLECT_RECORD, _check_collect_record, _collect_options, _collect_tasks, _dataset_names, collect_record,
    collect_to_memory, collect_validation, ensure_sim_dataset, val_dataset_name)
from evla_jax.recipes.run_status import (  # noqa: F401  (the seed streams)
    EVAL_SEED_OFFSET, VAL_SEED_OFFSET, eval_seed, trained_tasks, val_seed)


class TransformSource:
    """Loader batches -> (Observation, targets) through the shared PolicyTransform.

    Augmentation randomness is a function of (seed, batch position), so a resumed stream sees
    the same augmentations as an uninterrupted one."""

    def __init__(self, make_iterator, transform, seed: int, kind: str = "rlds"):
        self.make_iterator, self.transform, self.seed, self.kind = make_iterator, transform, seed, kind
        self.it = make_iterator(None)
        self.position = 0

    def restore(self, pos: dict):
        """Rebuild the loader at a checkpoint's saved stream position (of the same kind of source)."""
        if not pos or pos.get("kind") != self.kind:
            return
        self.it.close()
        self.it = self.make_iterator(pos["loader"])
        self.position = int(pos["position"])

    def __iter__(self):
        return self

    def __next__(self):
        batch = next(self.it)
        rng = jax.random.fold_in(jax.random.PRNGKey(self.seed + 1), self.position)
        self.position += 1
        return self.transform.train_batch(batch, rng)

    def state(self) -> dict:
        return {"kind": self.kind, "position": self.position, "loader": self.it.state()}


def make_validation_hook(config, transform, make_val_iterator, log=print):
    """(every, "val", fn): open-loop errors on every frame of the held-out episodes
    (training.validation), read once through the loader (`make_val_iterator()`: one epoch, in order)."""
    from evla_jax.checkpoints import model_config_from
    from evla_jax.training.validation import OpenLoopValidator

    mcfg = model_config_from(config)
    it = make_val_iterator()
    try:
        batches = list(it)
    finally:
        it.close()
    if not batches:  # fewer held-out frames than one batch: train without open-loop validation
        log("validation: the held-out episodes hold less than one batch; no open-loop validation")
        return None
    log(f"validation: {sum(len(b['actions']) for b in batches)} held-out frames")
    state = {}

    def fn(built, train_state):
        if "v" not in state:
            state["v"] = OpenLoopValidator(built.graphdef, mcfg, transform, batches)
        return state["v"](train_state.trainable, train_state.frozen)

    every = int(config.train.get("val_every", 0)) or max(1, int(config.train.steps) // 10)
    return (every, "val", fn)


def make_closed_loop_hook(config, transform, tokenizer):
    """(every, "closed_loop", fn): success in the twin on fixed VALIDATION seeds (never the final
    evaluation's), the current weights run through the evaluator as a restored policy would be."""
    from evla_jax.evaluation import evaluate
    from evla_jax.evaluation.policy import VLAPolicy
    from evla_jax.training import trainer
    from evla_jax.trained_policy import action_mode_of

    mcfg = trainer.model_config_from(config)
    mode = action_mode_of(_dataset_names(config)[0][0])  # the trained-policy constructor's rules
    crop = transform.eval_crop_scale
    tasks = [t.name for t in _collect_tasks(config)] if config.get("collect") else None
    ev = config.eval

    def fn(built, train_state):
        # the evaluator runs on one device: weights replicated or sharded over a training mesh
        # (several GPUs, or train.host_devices CPU devices) are gathered onto the first one
        weights = jax.device_put((train_state.trainable, train_state.frozen), jax.local_devices()[0])
        policy = VLAPolicy(model_config=mcfg, graphdef=built.graphdef, weights=weights,
                           statistics=transform.statistics[0], tokenizer=tokenizer, crop_scale=crop,
                           action_mode=mode, name="train")
        r = evaluate(policy, ev.suite, ev.ensembler, int(config.train.get("eval_episodes", 2)),
                     int(ev.num_envs), val_seed(config), None, videos=0, progress=False, tasks=tasks,
                     backend=str(ev.get("backend", "auto")))
        return {"success": r["success_rate"], "episodes": sum(c["episodes"] for c in r["per_cell"].values())}

    return (int(config.train.eval_every), "closed_loop", fn)


def plot_learning_curve(workdir: str, out: str | None = None) -> str | None:
    """<workdir>/learning_curve.png: training loss, held-out open-loop L1 against the best constant
    predictor, and closed-loop success on the validation seeds, against steps."""
    from evla_jax.training.trainer import read_metrics

    rows = read_metrics(workdir)
    if not rows:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kind = lambda k: [r for r in rows if r.get("kind", "train") == k]  # noqa: E731
    tr, val, cl = kind("train"), kind("val"), kind("closed_loop")
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    if tr:
        ax[0].plot([r["step"] for r in tr], [r["loss"] for r in tr], lw=1)
    ax[0].set(title="training loss (CE + L1)", xlabel="step")
    if val:
        st = [r["step"] for r in val]
        ax[1].plot(st, [r["val_l1"] for r in val], "o-", label="policy (continuous chunk)")
        ax[1].plot(st, [r["val_disc_l1"] for r in val], "s-", label="policy (discrete chunk)")
        ax[1].plot(st, [r["val_l1_const"] for r in val], "k--", label="best constant action")
        ax[1].legend(fontsize=8)
    ax[1].set(title="held-out open-loop L1 (normalized)", xlabel="step")
    if cl:
        ax[2].plot([r["step"] for r in cl], [100 * r["success"] for r in cl], "o-")
        ax[2].set_ylim(-3, 103)
    ax[2].set(title="closed-loop success, validation seeds (%)", xlabel="step")
    fig.tight_layout()
    out = out or os.path.join(workdir, "learning_curve.png")
    tmp = out + ".tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, out)
    return out


def train_from_config(config, log=print, memory: dict | None = None, progress: bool = True) -> dict[str, Any]:
    """Train as config says. config.data.source: "rlds" (data_dir/<dataset>/<version>, collected
    first if config.collect asks) or "memory" (episodes in RAM: `memory` = {dataset name:
    data.memory.MemoryDataset}, else config.collect's expert episodes collected now). Both feed
    the same loader, statistics and PolicyTransform; only the episode storage differs."""
    from evla_jax import jax_cache
    from evla_jax.actions.tokenizer import check_fits, get_tokenizer
    from evla_jax.training import trainer

    # the persistent XLA cache under the run folder (on accelerators by default; EVLA_JAX_CACHE
    # decides first): a resumed or repeated run compiles nothing it compiled before
    jax_cache.enable(config.workdir)
    from evla_jax.training import aux_object

    aux_object.resolve(config)  # train.aux_object_weight > 0: the object head, its loss, its data
    mcfg = trainer.model_config_from(config)
    tokenizer = get_tokenizer(config.model.get("tokenizer"))
    check_fits(tokenizer, mcfg.first_bin_id, f"model {mcfg.name!r}")
    init_params = None
    if config.get("init_from"):
        from evla_jax.weights import make_init_params

        init_params = make_init_params(config.init_from)

    if config.data.fake:
        result = trainer.run(config, log=log, init_params=init_params, progress=progress)
        return {"train": result}

    from evla_jax.data.statistics import save_statistics
    from evla_jax.transforms import PolicyTransform, proprio_noise_stds

    names = _dataset_names(config)
    kind = config.data.get("source", "rlds")
    loader_kw = dict(batch_size=config.train.batch_size, chunk=mcfg.chunk_len, seed=config.seed,
                     image_size=mcfg.image_size, shuffle_buffer=config.data.shuffle_buffer,
                     host_index=jax.process_index(), host_count=jax.process_count(), wrist=mcfg.use_wrist,
                     head_repeat=int(config.data.get("head_repeat", 1)),
                     head_frames=int(config.data.get("head_frames", 1)))
    if kind == "memory":
        from evla_jax.data.memory import make_memory_dataset

        if memory is None:
            ds, rep = collect_to_memory(config, log)
            memory = {ds.name: ds}
            if rep.get("holdout") is not None:
                memory["__val__"] = rep["holdout"]
        missing = [n for n, _ in names if n not in memory]
        if missing:
            raise KeyError(f"config.data.datasets names {missing}, not among the in-memory datasets "
                           f"{sorted(memory)}")
        stats = [memory[n].statistics() for n, _ in names]

        def make_iterator(resume_from):
            return make_memory_dataset([(memory[n], w) for n, w in names], statistics=stats,
                                       resume_from=resume_from, **loader_kw)
    elif kind == "rlds" and any(str(n).startswith("lerobot:") for n, _ in names):
        from evla_jax.data.mixture import Mixture  # RLDS names and "lerobot:/path" entries side by side

        mix = Mixture(names, config.data.data_dir, config.data.get("lerobot"))
        ensure_sim_dataset(config, log)
        names, stats = mix.names, mix.statistics()

        def make_iterator(resume_from):
            return mix.make_dataset(statistics=stats, resume_from=resume_from, **loader_kw)
    elif kind == "rlds":
        from evla_jax.data import load_or_compute_statistics, make_dataset

        if not config.data.data_dir:
            raise ValueError("config.data.data_dir is not set: pass --config.data.data_dir=FOLDER holding "
                             "<dataset>/<version>/ (or --config.data.fake=True for synthetic batches, or "
                             "--config.data.source=memory to collect the sim dataset in RAM)")
        ensure_sim_dataset(config, log)
        stats = [load_or_compute_statistics(n, config.data.data_dir) for n, _ in names]

        def make_iterator(resume_from):
            return make_dataset(names, config.data.data_dir, statistics=stats, resume_from=resume_from,
                                **loader_kw)
    else:
        raise ValueError(f"config.data.source={kind!r}: use 'rlds' (datasets on disk) or 'memory' "
                         f"(episodes collected in RAM, no TensorFlow)")
    overrides = {} if config.data.augment else {"augment": None}
    overrides["proprio_noise"] = proprio_noise_stds(float(config.data.get("proprio_noise", 0.0)),
                                                    str(config.data.get("proprio_noise_dims", "")))
    transform = PolicyTransform.from_config(mcfg, stats, tokenizer, **overrides)
    transform.check_datasets([n for n, _ in names])
    if config.data.get("device_resident", False):  # every frame on the device, batches drawn in the step
        from evla_jax.data.device import device_source

        source = device_source(config, kind, make_iterator, transform, log)
    else:
        source = TransformSource(make_iterator, transform, config.seed, kind=kind)
    os.makedirs(config.workdir, exist_ok=True)
    stats_path = save_statistics(stats, os.path.join(config.workdir, "dataset_statistics.json"))
    with open(stats_path) as f:
        stats_json = json.load(f)
    hooks = []
    val_kw = dict(loader_kw, seed=val_seed(config), shuffle=False, num_epochs=1, shuffle_buffer=1, head_repeat=1)
    val_path = os.path.join(str(config.data.data_dir), val_dataset_name(names[0][0])) if kind == "rlds" else ""
    if kind == "rlds" and os.path.isdir(val_path) and any(os.scandir(val_path)):
        from evla_jax.data import make_dataset
        from evla_jax.data.datasets import get_spec

        spec = get_spec(names[0][0]).renamed(val_dataset_name(names[0][0]))
        make_val = lambda: make_dataset([(spec, 1.0)], config.data.data_dir, **val_kw)  # noqa: E731
    else:
        val_ds = memory.get("__val__") if memory is not None else None
        if val_ds is None:
            val_ds = collect_validation(config, log)
        make_val = None
        if val_ds is not None:
            from evla_jax.data.memory import make_memory_dataset

            make_val = lambda: make_memory_dataset([(val_ds, 1.0)], **val_kw)  # noqa: E731
    hook = make_validation_hook(config, transform, make_val, log) if make_val is not None else None
    if hook is not None:
        hooks.append(hook)
    if int(config.train.get("eval_every", 0)) > 0 and config.get("collect"):
        hooks.append(make_closed_loop_hook(config, transform, tokenizer))
    result = trainer.run(config, source=source, statistics=stats_json, log=log,
                         init_params=init_params, progress=progress, hooks=tuple(hooks))
    curve = plot_learning_curve(config.workdir)
    out = {"train": result, "statistics": stats_json, "learning_curve": curve}
    if config.eval.enabled:
        from evla_jax.evaluation import evaluate_checkpoint

        out["eval"] = evaluate_checkpoint(config.workdir, suite=config.eval.suite,
                                          ensembler=config.eval.ensembler,
                                          episodes_per_task=config.eval.episodes_per_task,
                                          num_envs=config.eval.num_envs, seed=eval_seed(config),
                                          out_dir=os.path.join(config.workdir, "eval"),
                                          tasks=eval_tasks(config),
                                          backend=str(config.eval.get("backend", "auto")))
    return out


def eval_tasks(config):
    """The task names the final evaluation runs: config.collect.tasks when the config trains on
    part of the suite (the CPU default may), else None (the whole suite)."""
    return trained_tasks(config)
