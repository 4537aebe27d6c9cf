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


def _dataset_names(config) -> list[tuple[str, float]]:
    return [(str(n), float(w)) for n, w in config.data.datasets]


def ensure_sim_dataset(config, log=print) -> None:
    """Generate the simulator dataset with the scripted expert when it is missing."""
    if not config.get("collect") or not config.collect.get("enabled", False):
        return
    from evla_jax.sim import collect

    name = config.data.datasets[0][0]
    path = os.path.join(config.data.data_dir, name)
    if os.path.isdir(path) and any(os.scandir(path)):
        return
    c = config.collect
    log(f"dataset {path} is missing: collecting {c.episodes} expert episodes per task of suite "
        f"{c.suite!r} (once)")
    collect.main([f"--suite={c.suite}", f"--episodes={int(c.episodes)}", f"--out={config.data.data_dir}",
                  f"--name={name}", f"--image_size={int(c.image_size)}", f"--seed={int(config.seed)}",
                  f"--num_envs={int(c.get('num_envs', 16))}"] + ([f"--tasks={c.tasks}"] if c.get("tasks") else []))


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
    envs = int(num_envs or c.get("num_envs", 16))
    tasks = sim_tasks.suite(c.suite)
    only = c.get("tasks") or ()
    if only:
        only = only.split(",") if isinstance(only, str) else list(only)
        tasks = tuple(sim_tasks.get_task(f"{c.suite}/{n}") for n in only)
    log(f"collecting {c.episodes} expert episodes per task of {len(tasks)} tasks of suite {c.suite!r} "
        f"into memory ({envs} envs per batch, {int(c.image_size)} px)")
    report = collect.collect(tasks, int(c.episodes), ds, image_size=int(c.image_size),
                             wrist=ds.wrist, num_envs=envs, seed=int(config.seed),
                             order="round" if budget_s is not None else "task", budget_s=budget_s,
                             nthread=nthread or os.cpu_count(), progress=progress, parallel_compile=True,
                             log=log)
    if ds.num_episodes == 0:
        raise RuntimeError(f"the expert succeeded on no episode ({report['tasks']}); nothing to train on")
    return ds, report


def train_from_config(config, log=print, memory: dict | None = None, progress: bool = True) -> dict[str, Any]:
    """Train as config says. config.data.source: "rlds" (data_dir/<dataset>/<version>, collected
    first if config.collect asks) or "memory" (episodes in RAM: `memory` = {dataset name:
    data.memory.MemoryDataset}, else config.collect's expert episodes collected now). Both feed
    the same loader, statistics and PolicyTransform; only the episode storage differs."""
    from evla_jax.actions.tokenizer import get_tokenizer
    from evla_jax.training import trainer

    mcfg = trainer.model_config_from(config)
    tokenizer = get_tokenizer(config.model.get("tokenizer"))
    init_params = None
    if config.get("init_from"):
        from evla_jax.weights import make_init_params

        init_params = make_init_params(config.init_from)

    if config.data.fake:
        result = trainer.run(config, log=log, init_params=init_params, progress=progress)
        return {"train": result}

    from evla_jax.data.statistics import save_statistics
    from evla_jax.transforms import PolicyTransform

    names = _dataset_names(config)
    kind = config.data.get("source", "rlds")
    loader_kw = dict(batch_size=config.train.batch_size, chunk=mcfg.chunk_len, seed=config.seed,
                     image_size=mcfg.image_size, shuffle_buffer=config.data.shuffle_buffer,
                     host_index=jax.process_index(), host_count=jax.process_count(), wrist=mcfg.use_wrist)
    if kind == "memory":
        from evla_jax.data.memory import make_memory_dataset

        if memory is None:
            ds, _ = collect_to_memory(config, log)
            memory = {ds.name: ds}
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
    transform = PolicyTransform.from_config(mcfg, stats, tokenizer, **overrides)
    transform.check_datasets([n for n, _ in names])
    source = TransformSource(make_iterator, transform, config.seed, kind=kind)
    os.makedirs(config.workdir, exist_ok=True)
    stats_path = save_statistics(stats, os.path.join(config.workdir, "dataset_statistics.json"))
    with open(stats_path) as f:
        stats_json = json.load(f)
    result = trainer.run(config, source=source, statistics=stats_json, log=log,
                         init_params=init_params, progress=progress)
    out = {"train": result, "statistics": stats_json}
    if config.eval.enabled:
        from evla_jax.evaluation import evaluate_checkpoint

        out["eval"] = evaluate_checkpoint(config.workdir, suite=config.eval.suite,
                                          ensembler=config.eval.ensembler,
                                          episodes_per_task=config.eval.episodes_per_task,
                                          num_envs=config.eval.num_envs, seed=config.seed,
                                          out_dir=os.path.join(config.workdir, "eval"))
    return out
