"""Are the labels learnable? Replay the scripted expert's RECORDED actions open-loop, from the same
reset, and count successes: if the expert's own labels, as training teaches them, do not solve
the task, no policy trained on them can.

  python -m evla_jax.evaluation.labels --suite=real --episodes=16 --backend=cpu --out=FILE.json
      [--tasks=pick_block_away,open_drawer] [--num_envs=16] [--seed=0] [--name=evla_sim_real]
      [--stats=dataset|task]

Recording is collection's own code and keys: on the MuJoCo C path `sim.collect.run_batch` on the
key `collect.batch_key(seed, task_index, batch)` (what `collect.collect` gives a sink); on MJX the
same expert, keys and stored-action convention in one jitted scan (sim/env.py). Only the episodes
the expert solved are kept (collection keeps only those) and replayed, each variant from the
same reset (the batch's keys), in a fresh environment:

  raw          the stored action with collection's gripper map undone (the env action itself)
  gripper      the dataset spec's gripper transform only (data/trajectory.py libero_gripper)
  clip         BOUNDS_Q99 normalize -> unnormalize of the env action (the q01/q99 clip only)
  taught_cont  what training teaches the continuous head, as the evaluator would execute it:
               stored -> the dataset's episode view (MemoryDataset reader: libero_gripper) ->
               normalize with the statistics of these episodes (by default of every task's
               episodes together, one dataset as training has) -> unnormalize
  taught_bins  the same through the 256 action bins (bins.encode / decode), as AdaHorizon's
               discrete chunk is executed

"raw" must reproduce every recorded proprio exactly (MuJoCo C) and succeed in every episode;
the others show what the data pipeline costs. The report also gives, per task, the share of
action values the q01/q99 bounds clip and the largest change each variant makes per dimension.
Only delta actions (collection's default, the evla_sim_* datasets) are replayed.
This file trains nothing and writes only the --out report.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import time
from typing import Dict, List, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from evla_jax.actions import bins
from evla_jax.actions.normalize import normalize, unnormalize
from evla_jax.data.trajectory import libero_gripper
from evla_jax.sim import collect, cpu_env, tasks as sim_tasks

VARIANTS = ("raw", "gripper", "clip", "taught_cont", "taught_bins")
_VOCAB = bins.N_BINS  # the bins are the same for any vocabulary: only the last 256 ids matter
_DUMMY_PX = 8  # labels need no pixels; the in-memory dataset wants an image per step


def from_libero_gripper(stored):
    """Inverse of collect.to_libero_gripper on the last dim: LIBERO raw (-1 open .. +1 close) ->
    env gripper (1 open .. 0 closed)."""
    a = np.array(stored, np.float32, copy=True)
    a[..., -1] = (1.0 - a[..., -1]) / 2.0
    return a


# ----------------------------------------------------------------------------- recording

def record_cpu(task, num_envs: int, key) -> tuple[np.ndarray, List[dict]]:
    """One collection batch on MuJoCo C exactly as collect.collect runs it (no rendering)."""
    env = cpu_env.CpuEnv(task, num_envs, render=False, nthread=min(2, num_envs))
    try:
        return collect.run_batch(env, key, "delta", record=True)
    finally:
        env.close()


@functools.lru_cache(maxsize=None)
def _mjx_program(task):
    """One jitted scan per task: the expert (use_expert) or given actions "N T 7" from the reset of
    `reset_keys`; returns (executed actions "N T 7", proprio before each step "N T 8",
    alive before each step "N T", success "N")."""
    from evla_jax.sim import env as mjx_env

    cfg = mjx_env.EnvConfig(render=False)

    @jax.jit
    def run(reset_keys, expert_keys, actions, use_expert):
        state, obs = mjx_env.reset(reset_keys, task, cfg)
        es = mjx_env.expert_init(expert_keys, state, task)

        def body(carry, a_given):
            state, es, prop = carry
            a_exp, es = mjx_env.expert_act(es, state, task)
            a = jnp.where(use_expert, a_exp, a_given)
            alive = ~state.done
            state, obs, _, _ = mjx_env.step(state, a, task, cfg)
            return (state, es, obs["proprio"]), (a, prop, alive)

        (state, _, _), (acts, props, alive) = jax.lax.scan(
            body, (state, es, obs["proprio"]), jnp.swapaxes(actions, 0, 1))
        return (jnp.swapaxes(acts, 0, 1), jnp.swapaxes(props, 0, 1), jnp.swapaxes(alive, 0, 1),
                state.success)

    return run


def _batch_keys(key, n):
    k_reset, k_exp = jax.random.split(key)  # collect.run_batch's split
    return jax.random.split(k_reset, n), jax.random.split(k_exp, n)


def record_mjx(task, num_envs: int, key) -> tuple[np.ndarray, List[dict]]:
    """The same batch on MJX: the expert's actions stored as collection stores them."""
    rk, ek = _batch_keys(key, num_envs)
    zeros = jnp.zeros((num_envs, task.max_steps, 7), jnp.float32)
    acts, props, alive, succ = jax.device_get(_mjx_program(task)(rk, ek, zeros, True))
    episodes = []
    for i in range(num_envs):
        T = int(alive[i].sum())
        stored = np.array(acts[i, :T], np.float32)
        stored[:, 6] = collect.to_libero_gripper(stored[:, 6])
        episodes.append({"action": stored, "state": np.asarray(props[i, :T], np.float32)})
    return np.asarray(succ), episodes


# ----------------------------------------------------------------------------- replay

def replay_cpu(task, key, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Env actions "N T 7" (zero-padded past each episode's end) from the reset of batch `key`.
    Returns (success "N", proprio before each step "N T 8")."""
    n = actions.shape[0]
    rk, _ = _batch_keys(key, n)
    env = cpu_env.CpuEnv(task, n, render=False, nthread=min(2, n))
    try:
        obs = env.reset(rk)
        props = np.zeros((n, actions.shape[1], 8), np.float32)
        for t in range(actions.shape[1]):
            props[:, t] = obs["proprio"]
            obs, done, _ = env.step(actions[:, t])
            if done.all():
                break
        return env.success.copy(), props
    finally:
        env.close()


def replay_mjx(task, key, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = actions.shape[0]
    rk, ek = _batch_keys(key, n)
    _, props, _, succ = jax.device_get(_mjx_program(task)(rk, ek, jnp.asarray(actions), False))
    return np.asarray(succ), np.asarray(props)


# ----------------------------------------------------------------------------- what training teaches

def _memory_dataset(episodes: Sequence[dict], name: str):
    """The episodes in the training data path (data.memory.MemoryDataset: check_episode, the
    spec's gripper transform, statistics_of)."""
    from evla_jax.data.memory import MemoryDataset

    ds = MemoryDataset(name, image_size=_DUMMY_PX)
    for ep in episodes:
        T = len(ep["action"])
        ds.add_episode({"image": np.zeros((T, _DUMMY_PX, _DUMMY_PX, 3), np.uint8), "state": ep["state"],
                        "action": ep["action"], "language_instruction": "labels"})
    if ds.spec.action_mode != "delta":
        raise ValueError(f"dataset {name!r} holds {ds.spec.action_mode} actions: labels replays delta actions")
    return ds


def action_statistics(episodes: Sequence[dict], name: str = "evla_sim_real"):
    """The action statistics (ArrayStats) training computes for a dataset of these episodes."""
    return _memory_dataset(episodes, name).statistics().action


def taught_actions(episodes: Sequence[dict], name: str = "evla_sim_real", stats=None) -> Dict[str, List[np.ndarray]]:
    """Per variant (VARIANTS), the env actions "T 7" of each stored episode as the evaluator would
    execute a perfect prediction of the training target. The episodes go through the training
    data path (the MemoryDataset reader's episode view); `stats` (ArrayStats) normalizes them
    (None: the statistics of these episodes). out["_stats"] is the statistics used."""
    ds = _memory_dataset(episodes, name)
    st = ds.statistics().action if stats is None else stats
    q01, q99, mask = st.q01, st.q99, st.mask
    reader = ds.reader()
    out = {v: [] for v in VARIANTS}
    for i, ep in enumerate(episodes):
        raw = from_libero_gripper(ep["action"])
        view = reader.episode(i, 1).actions  # the training view: libero_gripper applied
        norm = np.asarray(normalize(view, q01, q99, mask))
        out["raw"].append(raw)
        out["gripper"].append(libero_gripper(ep["action"]))
        out["clip"].append(np.asarray(unnormalize(normalize(raw, q01, q99, mask), q01, q99, mask)))
        out["taught_cont"].append(np.asarray(unnormalize(norm, q01, q99, mask)))
        disc = np.asarray(bins.decode(bins.encode(norm, _VOCAB), _VOCAB))
        out["taught_bins"].append(np.asarray(unnormalize(disc, q01, q99, mask)))
    out["_stats"] = st
    return out


def _pad(seqs: Sequence[np.ndarray], T: int) -> np.ndarray:
    out = np.zeros((len(seqs), T, 7), np.float32)
    for i, s in enumerate(seqs):
        out[i, :len(s)] = s
    return out


def _check_backend(backend):
    if backend not in ("cpu", "mjx"):
        raise ValueError(f"backend {backend!r}: use 'cpu' (MuJoCo C) or 'mjx'")


def record_task(task, task_index: int, episodes: int, num_envs: int, seed: int, backend: str) -> dict:
    """`episodes` expert episodes of one task in collection's batches and keys. Returns
    {"batches": [(key, episodes, kept indices)], "kept": solved episodes, "expert": counts}."""
    _check_backend(backend)
    record = record_cpu if backend == "cpu" else record_mjx
    n = min(num_envs, episodes)
    batches, tried = [], 0
    for b in range(-(-episodes // n)):
        key = collect.batch_key(seed, task_index, b)
        succ, eps = record(task, n, key)
        take = min(n, episodes - tried)
        tried += take
        batches.append((key, eps, [i for i in range(take) if succ[i]]))
    kept = [eps[i] for _, eps, keep in batches for i in keep]
    return {"task": task, "n": n, "batches": batches, "kept": kept,
            "expert": {"success": len(kept), "episodes": tried}}


def replay_task(rec: dict, backend: str, name: str = "evla_sim_real", stats=None) -> dict:
    """Replay a record_task's solved episodes under every variant; success per variant."""
    _check_backend(backend)
    replay = replay_cpu if backend == "cpu" else replay_mjx
    task, n, kept = rec["task"], rec["n"], rec["kept"]
    res = {"task": task.name, "expert": rec["expert"], "kept": len(kept), "variants": {}}
    if not kept:
        return res
    taught = taught_actions(kept, name, stats)
    st = taught.pop("_stats")
    allv = np.concatenate([from_libero_gripper(e["action"]) for e in kept])
    res["q01"], res["q99"] = [float(x) for x in st.q01], [float(x) for x in st.q99]
    clipped = ((allv < st.q01) | (allv > st.q99)) & st.mask
    res["clipped_share"] = [float(x) for x in clipped.mean(0)]
    res["max_change"] = {}
    state_err = 0.0
    for v in VARIANTS:
        succ_v, j, failed = 0, 0, []
        for bi, (key, eps, keep) in enumerate(rec["batches"]):
            if not keep:
                continue
            acts = [np.zeros((0, 7), np.float32)] * n
            for i in keep:
                acts[i] = taught[v][j]
                j += 1
            s, props = replay(task, key, _pad(acts, task.max_steps))
            succ_v += int(s[keep].sum())
            failed += [[bi, int(i)] for i in keep if not s[i]]
            if v == "raw":
                for i in keep:
                    r = eps[i]["state"]
                    state_err = max(state_err, float(np.abs(props[i, :len(r)] - r).max()))
        res["variants"][v] = {"success": succ_v, "episodes": len(kept), "rate": succ_v / len(kept),
                              "failed": failed}  # [batch, env] of the episodes the variant lost
        ch = np.concatenate([np.abs(a - r) for a, r in zip(taught[v], taught["raw"])])
        res["max_change"][v] = [float(x) for x in ch.max(0)]
    res["raw_state_max_err"] = state_err
    return res


def measure_task(task, task_index: int, episodes: int, num_envs: int, seed: int, backend: str,
                 name: str = "evla_sim_real", stats=None) -> dict:
    """record_task + replay_task for one task (statistics of its own episodes unless `stats`)."""
    return replay_task(record_task(task, task_index, episodes, num_envs, seed, backend), backend, name, stats)


def measure(suite: str, episodes: int, backend: str = "cpu", num_envs: int = 16, seed: int = 0,
            tasks: Sequence[str] | None = None, name: str | None = None, stats: str = "dataset",
            log=print) -> dict:
    """Every task of the suite (or of `tasks`, indexed as collect indexes them). stats="dataset"
    normalizes with the statistics of ALL the tasks' solved episodes together (one dataset, as
    training does); "task" with each task's own."""
    if stats not in ("dataset", "task"):
        raise ValueError(f"stats={stats!r}: use 'dataset' (as training) or 'task'")
    all_tasks = sim_tasks.suite(suite)
    if tasks:
        all_tasks = tuple(sim_tasks.get_task(f"{suite}/{t}") for t in tasks)
    name = name or f"evla_sim_{suite}"
    out = {"suite": suite, "backend": backend, "episodes_per_task": episodes, "seed": seed, "stats": stats,
           "num_envs": num_envs, "jax_backend": jax.default_backend(), "tasks": {}}
    t0 = time.monotonic()
    recs = [record_task(task, ti, episodes, num_envs, seed, backend) for ti, task in enumerate(all_tasks)]
    shared = None
    if stats == "dataset":
        every = [e for r in recs for e in r["kept"]]
        shared = action_statistics(every, name) if every else None
        if shared is not None:
            out["dataset_q01"] = [float(x) for x in shared.q01]
            out["dataset_q99"] = [float(x) for x in shared.q99]
    for rec in recs:
        t1 = time.monotonic()
        r = replay_task(rec, backend, name, shared)
        r["seconds"] = round(time.monotonic() - t1, 1)
        out["tasks"][rec["task"].name] = r
        if log:
            log(format_row(r))
    out["seconds"] = round(time.monotonic() - t0, 1)
    return out


def format_row(r: dict) -> str:
    e = r["expert"]
    cells = " ".join(f"{v}={r['variants'][v]['success']}/{r['variants'][v]['episodes']}"
                     for v in VARIANTS if v in r.get("variants", {}))
    return f"{r['task']:24s} expert {e['success']}/{e['episodes']}  {cells}"


def markdown(report: dict) -> str:
    """A table: task, expert success, replay success per variant (and the raw replay's state error)."""
    head = "| task | expert | " + " | ".join(VARIANTS) + " | raw proprio err |"
    lines = [head, "|" + "---|" * (len(VARIANTS) + 3)]
    for name, r in report["tasks"].items():
        cell = lambda v: (f"{r['variants'][v]['success']}/{r['variants'][v]['episodes']}"  # noqa: E731
                          if v in r.get("variants", {}) else "-")
        lines.append(f"| {name} | {r['expert']['success']}/{r['expert']['episodes']} | "
                     + " | ".join(cell(v) for v in VARIANTS) + f" | {r.get('raw_state_max_err', float('nan')):.1e} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="real", choices=sim_tasks.SUITES)
    ap.add_argument("--tasks", default="", help="comma-separated task names of the suite (default: all)")
    ap.add_argument("--episodes", type=int, default=16, help="expert episodes recorded per task")
    ap.add_argument("--backend", default="cpu", choices=("cpu", "mjx"))
    ap.add_argument("--num_envs", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0, help="collection seed (collect.batch_key)")
    ap.add_argument("--name", default="", help="dataset name whose spec applies (default evla_sim_<suite>)")
    ap.add_argument("--stats", default="dataset", choices=("dataset", "task"),
                    help="normalize with the statistics of all tasks together (as training) or per task")
    ap.add_argument("--out", default="", help="write the report to this JSON file")
    args = ap.parse_args(argv)
    if args.episodes < 1 or args.num_envs < 1:
        ap.error(f"--episodes={args.episodes}, --num_envs={args.num_envs}: both must be >= 1")
    rep = measure(args.suite, args.episodes, args.backend, args.num_envs, args.seed,
                  [t for t in args.tasks.split(",") if t] or None, args.name or None, args.stats)
    print(markdown(rep))
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        tmp = args.out + ".tmp"
        with open(tmp, "w") as f:
            json.dump(rep, f, indent=1)
        os.replace(tmp, args.out)
    return rep


if __name__ == "__main__":
    main()
