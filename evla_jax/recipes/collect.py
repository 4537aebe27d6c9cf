"""The simulator's training data for a config: its expert episodes collected once into
data_dir/<name> (and <name>_val, held out), or into memory, with the record of the options that
decided them (COLLECT_RECORD), so a run never trains on episodes another config asked for.

Part of the recipes layer (evla_jax.recipes): it wires evla_jax.sim.collect and evla_jax.data
from a config; the simulator and the datasets know nothing of it.
"""

from __future__ import annotations

import json
import os

from evla_jax.recipes.run_status import val_seed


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
    from evla_jax.atomic import write_json_atomic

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
    from evla_jax.sim import collect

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
