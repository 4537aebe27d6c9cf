"""train.py's whole job from one config: (collect the sim dataset if missing, to disk or into
memory) -> statistics -> data stream -> shared transform -> train (resumable) -> (evaluate in the
simulator).

The stages are the library's own (evla_jax.sim.collect, evla_jax.data, evla_jax.transforms,
evla_jax.training.trainer, evla_jax.evaluation); this file only wires them from the config.
"""

from __future__ import annotations

import json
import os
from typing import Any

import jax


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


# Episode layouts come from three disjoint seed streams (tests/training/test_seeds.py checks it):
# training data from config.seed; held-out validation (open-loop episodes and the closed-loop
# curve) from config.seed + VAL_SEED_OFFSET; the final evaluation from config.eval.seed
# (configs/common.py: config.seed + EVAL_SEED_OFFSET). Recipes are chosen on validation only.
VAL_SEED_OFFSET = 100_000
EVAL_SEED_OFFSET = 200_000


def val_seed(config) -> int:
    return int(config.seed) + VAL_SEED_OFFSET


def eval_seed(config) -> int:
    ev = config.get("eval", {})
    seed = ev.get("seed", None) if hasattr(ev, "get") else None
    return int(seed) if seed is not None else int(config.seed) + EVAL_SEED_OFFSET


def _dataset_names(config) -> list[tuple[str, float]]:
    return [(str(n), float(w)) for n, w in config.data.datasets]


def val_dataset_name(name: str) -> str:
    """The held-out validation episodes of dataset `name` (collected with it, never trained on)."""
    return f"{name}_val"


def ensure_sim_dataset(config, log=print) -> None:
    """Generate the simulator dataset with the scripted expert when it is missing: config.collect
    .episodes per task into data_dir/<name>, and config.collect.val_episodes more per task into
    data_dir/<name>_val (one collection pass: HoldoutSink). Both are written atomically."""
    if not config.get("collect") or not config.collect.get("enabled", False):
        return
    from evla_jax.data.write import EpisodeWriter
    from evla_jax.sim import collect

    name = config.data.datasets[0][0]
    path = os.path.join(config.data.data_dir, name)
    wanted = collect_record(config)
    if os.path.isdir(path) and any(os.scandir(path)):
        _check_collect_record(path, wanted)
        return
    c = config.collect
    n_val = int(c.get("val_episodes", 0))
    size, wrist = int(c.image_size), bool(c.get("wrist", False))
    log(f"dataset {path} is missing: collecting {c.episodes} expert episodes per task of suite "
        f"{c.suite!r}" + (f" (+{n_val} held out for validation)" if n_val else "") + " (once)")
    obj = {"object_pos": True} if c.get("record_object", False) else {}  # object_pos with every frame
    writer = EpisodeWriter(config.data.data_dir, name, size, wrist=wrist, **obj)
    val_writer = EpisodeWriter(config.data.data_dir, val_dataset_name(name), size, wrist=wrist, **obj) if n_val else None
    sink = collect.HoldoutSink(writer, val_writer, int(c.episodes)) if n_val else writer
    try:
        report = collect.collect(_collect_tasks(config), int(c.episodes) + n_val, sink, image_size=size,
                                 wrist=wrist, num_envs=int(c.get("num_envs", 16)), seed=int(config.seed),
                                 nthread=os.cpu_count(), parallel_compile=True, log=log,
                                 **_collect_options(c))
    except BaseException:
        writer.abort()
        if val_writer is not None:
            val_writer.abort()
        raise
    if val_writer is not None:
        val_writer.close()
    writer.close()  # the training dataset last: its folder is what marks the collection complete
    from evla_jax.training.checkpoints import write_json_atomic

    write_json_atomic(os.path.join(path, COLLECT_RECORD), wanted)
    log(f"collected in {report['seconds']:.0f} s: " + ", ".join(
        f"{k} {v['success']}/{v['episodes']}" for k, v in report["tasks"].items()))


def collect_to_memory(config, log=print, budget_s: float | None = None, num_envs: int | None = None,
                      nthread: int | None = None, progress: bool = True):
    """config.collect's expert episodes, collected in this process into a data.memory.MemoryDataset
    named after config.data.datasets[0] (what ensure_sim_dataset writes to disk, held in RAM);
    config.collect.tasks (optional, names) restricts the suite. `budget_s` collects in rounds over
    the tasks until the budget is spent (sim.collect.collect); num_envs defaults to
    config.collect.num_envs, else 16. Returns (dataset, collect report)."""
    from evla_jax.data.memory import MemoryDataset
    from evla_jax.sim import collect, tasks as sim_tasks

    c = config.get("collect")
    if not c or not c.get("enabled", False):
        raise ValueError("config.data.source='memory' collects the simulator's expert episodes in-process, "
                         "but the config has no enabled `collect` section (configs/sim.py has one); pass "
                         "the datasets in (train_from_config(..., memory={name: MemoryDataset}))")
    names = _dataset_names(config)
    if len(names) != 1:
        raise ValueError(f"in-process collection makes one dataset, the config mixes {[n for n, _ in names]}: "
                         f"pass the datasets in (train_from_config(..., memory=...))")
    ds = MemoryDataset(names[0][0], image_size=int(c.image_size), wrist=bool(c.get("wrist", False)))
    n_val = int(c.get("val_episodes", 0))
    val = MemoryDataset(names[0][0], image_size=ds.image_size, wrist=ds.wrist) if n_val else None
    envs = int(num_envs or c.get("num_envs", 16))
    tasks = _collect_tasks(config)
    log(f"collecting {c.episodes} expert episodes per task of {len(tasks)} tasks of suite {c.suite!r} "
        f"into memory ({envs} envs per batch, {int(c.image_size)} px)"
        + (f", +{n_val} per task held out for validation" if n_val else ""))
    sink = collect.HoldoutSink(ds, val, int(c.episodes)) if n_val else ds
    report = collect.collect(tasks, int(c.episodes) + n_val, sink, image_size=int(c.image_size),
                             wrist=ds.wrist, num_envs=envs, seed=int(config.seed),
                             order="round" if budget_s is not None else "task", budget_s=budget_s,
                             nthread=nthread or os.cpu_count(), progress=progress, parallel_compile=True,
                             log=log, **_collect_options(c))
    if ds.num_episodes == 0:
        raise RuntimeError(f"the expert succeeded on no episode ({report['tasks']}); nothing to train on")
    report["holdout"] = val if val is not None and val.num_episodes else None
    return ds, report


def collect_validation(config, log=print, progress: bool = False):
    """Held-out validation episodes collected on their own (seed stream val_seed), in memory under
    the training dataset's name: for datasets collected without val_episodes. None when the config
    asks for none."""
    from evla_jax.data.memory import MemoryDataset
    from evla_jax.sim import collect

    c = config.get("collect")
    n = int(c.get("val_episodes", 0)) if c and c.get("enabled", False) else 0
    if n <= 0:
        return None
    name = _dataset_names(config)[0][0]
    ds = MemoryDataset(name, image_size=int(c.image_size), wrist=bool(c.get("wrist", False)))
    tasks = _collect_tasks(config)
    log(f"collecting {n} held-out validation episodes per task ({len(tasks)} tasks, seed {val_seed(config)})")
    collect.collect(tasks, n, ds, image_size=int(c.image_size), wrist=ds.wrist,
                    num_envs=int(c.get("num_envs", 16)), seed=val_seed(config), nthread=os.cpu_count(),
                    progress=progress, pad_batches=True, **_collect_options(c))
    return ds if ds.num_episodes else None


COLLECT_RECORD = "collect_options.json"  # beside the version folder of a collected dataset


def collect_record(config) -> dict:
    """What decides the episodes of a collected dataset: kept beside it (COLLECT_RECORD), so a run
    whose config asks for other episodes does not silently train on these."""
    from evla_jax.sim import expert

    c = config.collect
    look = str(c.get("appearance", "default"))
    return dict(suite=str(c.suite), tasks=str(c.get("tasks") or ""), episodes=int(c.episodes),
                val_episodes=int(c.get("val_episodes", 0)), image_size=int(c.image_size),
                wrist=bool(c.get("wrist", False)), seed=int(config.seed), expert=expert.VERSION,
                **_collect_options(c), **({"appearance": look} if look != "default" else {}))


def _check_collect_record(path: str, wanted: dict) -> None:
    """Raise when the dataset at `path` was collected with other options than the config's (datasets
    from before the record was kept have none and are taken as they are)."""
    f = os.path.join(path, COLLECT_RECORD)
    if not os.path.exists(f):
        return
    with open(f) as fh:
        had = json.load(fh)
    diff = {k: (had.get(k), v) for k, v in wanted.items() if had.get(k) != v}
    if diff:
        raise ValueError(
            f"dataset {path} was collected with other options than this config's: "
            + ", ".join(f"{k} {a!r} there, {b!r} in the config" for k, (a, b) in diff.items())
            + ". Name another dataset (config.data.datasets) for these options, or delete the folder to "
              "collect it again.")


def _collect_options(c) -> dict:
    """config.collect's options of how the expert's episodes are run (sim.collect.collect), the same
    for the training, held-out and validation collections; absent keys (older configs): off."""
    opts = dict(start_jitter=float(c.get("start_jitter", 0.0)), exec_noise=float(c.get("exec_noise", 0.0)))
    if c.get("record_object", False):  # only then: the records of datasets without it stay as they were
        opts["record_object"] = True  # object_pos with every frame (train.aux_object_weight)
    return opts


def _collect_tasks(config):
    """The tasks the expert collects: config.collect's suite (or its named tasks), with the look
    config.collect.appearance asks for ("default"; "train": every episode under the training
    randomization, disjoint from ood_env's ranges; "train_half": half of them; sim/layout.py)."""
    import dataclasses

    from evla_jax.sim import tasks as sim_tasks

    c = config.collect
    tasks = sim_tasks.suite(c.suite)
    only = c.get("tasks") or ()
    if only:
        only = only.split(",") if isinstance(only, str) else list(only)
        tasks = tuple(sim_tasks.get_task(f"{c.suite}/{n}") for n in only)
    look = str(c.get("appearance", "default"))
    if look not in ("default", "train", "train_half"):
        raise ValueError(f"config.collect.appearance={look!r}: use default, train or train_half "
                         "(ood_env's randomization is the held-out suite and is never trained on)")
    if look != "default":
        mode = sim_tasks.APPEARANCE_MODES.index(look)
        tasks = tuple(dataclasses.replace(t, appearance=mode) for t in tasks)
    return tasks


def make_validation_hook(config, transform, make_val_iterator, log=print):
    """(every, "val", fn): open-loop errors on every frame of the held-out episodes
    (training.validation), read once through the loader (`make_val_iterator()`: one epoch, in order)."""
    from evla_jax.training.checkpoints import model_config_from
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
    from evla_jax.data.augment import AugmentConfig
    from evla_jax.data.datasets import get_spec
    from evla_jax.evaluation import evaluate
    from evla_jax.evaluation.policy import VLAPolicy
    from evla_jax.training import trainer

    mcfg = trainer.model_config_from(config)
    name = _dataset_names(config)[0][0]
    try:
        mode = get_spec(name).action_mode
    except (KeyError, ValueError):
        mode = "delta"
    crop = AugmentConfig().crop_scale if config.data.augment else 1.0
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
    from evla_jax.training.run_status import trained_tasks

    return trained_tasks(config)
