"""Sync against async inference in the arm's twin, at modelled policy latencies.

  python benchmarks/async_sweep.py --policy random --episodes 2 --tasks pick_ball_away --max_steps 20   # rehearsal
  python benchmarks/async_sweep.py --platform gpu --checkpoint runs/sim --episodes 108          # the real one

For each latency (default 0 50 100 200 400 ms, as control ticks at --hz: ceil(ms * hz / 1000))
and each mode (sync: ask when the queue is empty and hold while waiting; async: ask when the
actions left cover the latency, evla_jax/actions/async_queue.py), every episode of every task of
the suite runs in the same batch layout: all cells side by side in ONE control.Group whose
per-env latency / mode rows select the cell, so each task compiles one program and the cells
see the same episode keys (paired seeds). Latency 0 is one cell (sync and async are the same
queue there). --episodes is per cell over the whole suite (split evenly over its tasks).

Per cell: success with a 95% Wilson interval, the fraction of active ticks with no new target,
the mean episode duration (ticks and seconds, all episodes and successful ones), and for async
the paired comparison with sync at the same latency (episodes only one of them solved). Prints
a table, writes a PNG (default docs/async_latency.png) and appends a record (card, command,
date, rows) to benchmarks/results/async_sweep_<platform>.json; both written atomically.
Measures only; asserts nothing.
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import platform as py_platform
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--platform", choices=["cpu", "gpu"], default="cpu")
    p.add_argument("--checkpoint", default=None, help="a trained policy (train.py's workdir)")
    p.add_argument("--policy", choices=["random", "expert"], default="random",
                   help="without --checkpoint: the debug VLA with random weights, or the expert's replay")
    p.add_argument("--size", default="debug", help="model size of --policy random")
    p.add_argument("--suite", default="in_distribution")
    p.add_argument("--tasks", nargs="+", default=None, help="task names (default: the run's trained tasks, else every task of the suite)")
    p.add_argument("--latencies_ms", type=float, nargs="+", default=[0, 50, 100, 200, 400])
    p.add_argument("--hz", type=float, default=10.0, help="the control rate the ticks are counted at")
    p.add_argument("--episodes", type=int, default=108, help="per cell, over all tasks (>= 100 for the issue)")
    p.add_argument("--num_envs", type=int, default=1024, help="largest batch of envs per program call")
    p.add_argument("--ensembler", default="adahorizon")
    p.add_argument("--fade_steps", type=int, default=2)
    p.add_argument("--max_age_ticks", type=int, default=16)
    p.add_argument("--seed", type=int, default=None,
                   help="episode seed (default: the run's evaluation seed, config.seed + 200000, disjoint "
                        "from its training and validation episodes; 200007 without --checkpoint)")
    p.add_argument("--max_steps", type=int, default=0, help="cap every episode (0: the task's own)")
    p.add_argument("--backend", choices=["auto", "cpu", "mjx"], default="auto")
    p.add_argument("--plot", default=os.path.join(ROOT, "docs", "async_latency.png"))
    p.add_argument("--out", default=None)
    p.add_argument("--no-write", action="store_true")
    a = p.parse_args(argv)
    if a.episodes < 1 or a.num_envs < 1 or a.hz <= 0 or min(a.latencies_ms) < 0:
        p.error("--episodes, --num_envs and --hz must be > 0, latencies >= 0")
    return a


def make_cells(latencies_ms, hz):
    """[(mode, ms, ticks)]: one sync cell at latency 0, then sync and async at every other."""
    from evla_jax.actions.async_queue import ticks_of_ms

    cells = []
    for ms in sorted(set(float(x) for x in latencies_ms)):
        modes = ("sync",) if ticks_of_ms(ms, hz) == 0 else ("sync", "async")
        cells += [(m, ms, ticks_of_ms(ms, hz)) for m in modes]
    return cells


def load(a):
    if a.checkpoint:
        from evla_jax.evaluation.policy import load_policy

        return load_policy(a.checkpoint)
    if a.policy == "expert":
        from evla_jax.evaluation.policy import ExpertPolicy

        return ExpertPolicy()
    from benchmarks.eval import random_policy

    return random_policy(a.size)


def run(a, policy):
    import dataclasses

    import numpy as np

    from evla_jax.actions.registry import ensembler_from_config
    from evla_jax.evaluation import control, rollout
    from evla_jax.sim import tasks as sim_tasks

    from evla_jax.recipes.run_status import eval_seed, trained_tasks

    cfg = getattr(policy, "run_config", None)  # a checkpoint's saved config (None: a test policy)
    if a.tasks is None:
        a.tasks = trained_tasks(cfg)
    if a.seed is None:
        a.seed = eval_seed(cfg)
    sim_suite = rollout.resolve_suite(a.suite)
    names = [t.name for t in sim_tasks.suite(sim_suite)]
    tasks = [t for t in sim_tasks.suite(sim_suite) if not a.tasks or t.name in a.tasks]
    if not tasks:
        raise SystemExit(f"no task of suite {a.suite!r} matches {a.tasks}; it has {names}")
    if a.max_steps:
        tasks = [dataclasses.replace(t, max_steps=min(t.max_steps, a.max_steps)) for t in tasks]
    cells = make_cells(a.latencies_ms, a.hz)
    per_task = math.ceil(a.episodes / len(tasks))
    per_round = max(1, min(per_task, a.num_envs // len(cells)))
    rounds = math.ceil(per_task / per_round)
    ens = ensembler_from_config({"name": a.ensembler})
    lat = tuple(c[2] for c in cells for _ in range(per_round))
    asy = tuple(c[0] == "async" for c in cells for _ in range(per_round))
    group = control.Group(ens, len(cells) * per_round, latency_ticks=lat, asynchronous=asy,
                          fade_steps=a.fade_steps, max_age_ticks=a.max_age_ticks)
    backend = rollout.default_backend() if a.backend == "auto" else a.backend
    policy.bind([t.instruction for t in tasks])
    records, t0 = [], time.monotonic()
    for task_id, task in enumerate(tasks):
        for r in range(rounds):
            ep = np.tile(np.arange(r * per_round, (r + 1) * per_round), len(cells))
            keys = rollout.episode_keys(a.seed, sim_suite, names.index(task.name), ep)
            res = rollout.run_batch(backend, policy, [group], task, task_id, keys,
                                    render_size=policy.image_size or 64, render=policy.needs_images)
            for row, e in enumerate(ep):
                if e >= per_task:
                    continue  # padding of the last round
                mode, ms, ticks = cells[row // per_round]
                records.append({"task": task.name, "episode": int(e), "mode": mode, "latency_ms": ms,
                                "latency_ticks": ticks, "success": bool(res.success[row]),
                                "ticks": int(res.length[row]), "no_target": int(res.idle[row]),
                                "queries": int(res.queries[row])})
        print(f"{task.name}: {time.monotonic() - t0:.0f}s", flush=True)
    return cells, records, {"backend": backend, "per_task": per_task, "tasks": [t.name for t in tasks],
                            "seconds": round(time.monotonic() - t0, 1)}


def summarize(cells, records, hz):
    from evla_jax.evaluation.report import wilson

    rows = []
    by = {(c[0], c[1]): [r for r in records if (r["mode"], r["latency_ms"]) == (c[0], c[1])] for c in cells}
    for (mode, ms, ticks) in cells:
        recs = by[(mode, ms)]
        n, k = len(recs), sum(r["success"] for r in recs)
        lo, hi = wilson(k, n)
        ticks_all = sum(r["ticks"] for r in recs)
        ok = [r["ticks"] for r in recs if r["success"]]
        row = {"mode": mode, "latency_ms": ms, "latency_ticks": ticks, "episodes": n, "success": k,
               "rate": k / max(n, 1), "ci95": [lo, hi],
               "no_target_fraction": sum(r["no_target"] for r in recs) / max(ticks_all, 1),
               "duration_s": ticks_all / max(n, 1) / hz,
               "duration_success_s": (sum(ok) / len(ok) / hz) if ok else None,
               "queries_per_episode": sum(r["queries"] for r in recs) / max(n, 1)}
        if mode == "async":  # paired with sync at the same latency (same episode keys)
            sync = {(r["task"], r["episode"]): r["success"] for r in by[("sync", ms)]}
            row["only_async"] = sum(r["success"] and not sync[(r["task"], r["episode"])] for r in recs)
            row["only_sync"] = sum(sync[(r["task"], r["episode"])] and not r["success"] for r in recs)
        rows.append(row)
    return rows


def table(rows) -> str:
    head = "| mode | latency ms (ticks) | success % [95% CI] (n) | no new target % | duration s (successes) | paired +/- |"
    lines = [head, "|---" * 6 + "|"]
    for r in rows:
        ds = "-" if r["duration_success_s"] is None else f"{r['duration_success_s']:.1f}"
        pair = f"+{r['only_async']} / -{r['only_sync']}" if r["mode"] == "async" else ""
        lines.append(f"| {r['mode']} | {r['latency_ms']:g} ({r['latency_ticks']}) | {100 * r['rate']:.1f} "
                     f"[{100 * r['ci95'][0]:.1f}, {100 * r['ci95'][1]:.1f}] ({r['episodes']}) | "
                     f"{100 * r['no_target_fraction']:.1f} | {r['duration_s']:.1f} ({ds}) | {pair} |")
    return "\n".join(lines)


def plot(rows, path, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
    zero = [r for r in rows if r["latency_ticks"] == 0]
    for mode, style in (("sync", "o-"), ("async", "s--")):
        rs = sorted(zero + [r for r in rows if r["mode"] == mode and r["latency_ticks"] > 0],
                    key=lambda r: r["latency_ms"])
        x = [r["latency_ms"] for r in rs]
        y = [100 * r["rate"] for r in rs]
        err = [[100 * (r["rate"] - r["ci95"][0]) for r in rs], [100 * (r["ci95"][1] - r["rate"]) for r in rs]]
        ax[0].errorbar(x, y, yerr=err, fmt=style, capsize=3, label=mode)
        ax[1].plot(x, [100 * r["no_target_fraction"] for r in rs], style, label=mode)
        ax[2].plot(x, [r["duration_s"] for r in rs], style, label=f"{mode}, all episodes")
        ds = [(r["latency_ms"], r["duration_success_s"]) for r in rs if r["duration_success_s"] is not None]
        if ds:
            ax[2].plot(*zip(*ds), style, alpha=0.5, label=f"{mode}, successes")
    for a_, yl in zip(ax, ("success % (95% Wilson)", "ticks with no new target %", "episode duration s")):
        a_.set_xlabel("modelled policy latency (ms)")
        a_.set_ylabel(yl)
        a_.grid(alpha=0.3)
        a_.legend(fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(path)), prefix=".async_", suffix=".png")
    os.close(fd)
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


def _append_json(path, rec):
    from benchmarks.common import append_record

    append_record(path, rec)


def main(argv=None):
    a = parse_args(argv)
    if a.platform == "cpu":
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax

    dev = jax.devices()[0]
    policy = load(a)
    cells, records, meta = run(a, policy)
    rows = summarize(cells, records, a.hz)
    print(table(rows))
    name = getattr(policy, "name", type(policy).__name__)
    rec = {"date": datetime.datetime.now().isoformat(timespec="seconds"), "command": " ".join(sys.argv),
           "card": getattr(dev, "device_kind", str(dev)), "host": py_platform.node(), "cpus": os.cpu_count(),
           "jax": jax.__version__, "policy": name, "suite": a.suite, "ensembler": a.ensembler, "hz": a.hz,
           "fade_steps": a.fade_steps, "max_age_ticks": a.max_age_ticks, "seed": a.seed,
           "max_steps": a.max_steps or None, **meta, "rows": rows}
    if a.no_write:
        return rec
    title = (f"{name}, {a.suite} ({len(meta['tasks'])} tasks), {a.ensembler}, {a.hz:g} Hz, "
             f"{rows[0]['episodes']} episodes per cell, paired seeds; {rec['card']}")
    plot(rows, a.plot, title)
    out = a.out or os.path.join(ROOT, "benchmarks", "results", f"async_sweep_{a.platform}.json")
    _append_json(out, rec)
    print(f"plot: {a.plot}\nappended to {out}")
    return rec


if __name__ == "__main__":
    main()
