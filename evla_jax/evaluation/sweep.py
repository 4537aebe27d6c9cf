"""Sweeps: suites x tasks x seeds x ensembler cells (an AdaHorizon threshold grid is a set of
cells), batched so that one compiled program per task serves every cell and threshold.

A cell is one ensembler configuration ("ar", "adahorizon@0.03", ...). For each (suite, task,
seed) the episodes of ALL cells are laid side by side in one batch of envs (one control.Group per
ensembler; adahorizon's thresholds are per-env state rows), in rounds of at most `num_envs` envs;
the last round is padded to the same layout (extra episodes run and are dropped), so the program
compiles once per task. Episode ids, hence layouts, are shared by every cell (paired comparison).
The progress bar counts sweep cells x tasks x seeds. `run_rounds` repeats a sweep in rounds (a
new seed each, every task) while a time budget allows, for calls that must end on time.

Outputs (`SweepResult`): one record per episode, per-cell horizon histograms (executed horizons
of every query, 1..K), MAD traces of sample episodes (per query: time, mean MAD over the chunk),
and video frames of sample episodes. This file writes no files (report.py does).
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Sequence

import numpy as np

from evla_jax.actions import registry
from evla_jax.actions.registry import NAMES, get_ensembler
from evla_jax.evaluation import control, rollout
from evla_jax.sim import tasks as sim_tasks


@dataclasses.dataclass(frozen=True)
class Cell:
    ensembler: str
    options: tuple = ()  # ((key, value), ...) passed to get_ensembler
    threshold: float | None = None  # adahorizon: this cell's threshold (a grid point)

    @property
    def label(self) -> str:
        s = self.ensembler
        if self.options:
            s += "(" + ",".join(f"{k}={v}" for k, v in self.options) + ")"
        if self.threshold is not None:
            s += f"@{self.threshold:g}"
        return s


def make_cells(ensemblers: Sequence, thresholds: Sequence[float] | None = None) -> list[Cell]:
    """Cells from names / {"name", **options} dicts; with `thresholds`, every adahorizon entry
    becomes one cell per threshold."""
    cells = []
    for e in ensemblers:
        if isinstance(e, str):
            name, opts = e, {}
        else:
            opts = dict(e)
            name = opts.pop("name", None)
        if name not in NAMES:
            raise ValueError(f"unknown ensembler {name!r}; choose from {', '.join(NAMES)}")
        # validates the options now, not mid-sweep (an ensembler that reads the dataset statistics
        # gets them from the policy in run_sweep; placeholders here)
        get_ensembler(name, **registry.resolve_options(name, opts, -np.ones(7), np.ones(7)))
        opts = tuple(sorted(opts.items()))
        if name == "adahorizon" and thresholds:
            if any(k == "threshold" for k, _ in opts):
                raise ValueError("give the adahorizon threshold either as an option or as a grid, not both")
            cells += [Cell(name, opts, float(t)) for t in thresholds]
        else:
            cells.append(Cell(name, opts))
    labels = [c.label for c in cells]
    if len(set(labels)) != len(labels):
        raise ValueError(f"duplicate sweep cells {labels}")
    return cells


@dataclasses.dataclass
class SweepResult:
    records: list[dict]
    horizons: dict[str, np.ndarray]  # cell label -> counts of horizon 1..K
    mad_traces: list[dict]  # {"suite", "task", "cell", "episode", "t": [...], "mad": [...], "success"}
    videos: list[dict]  # {"suite", "task", "cell", "episode", "frames" "T H W 3", "success"}
    meta: dict


def ensembler_factory(policy):
    """registry.factory bound to `policy`'s chunk length and action dim (and, for a VLA, its
    dataset's action q01 / q99, which the normalized variants need)."""
    st = getattr(policy, "statistics", None)  # a VLA's dataset statistics (test policies have none)
    q = (np.asarray(st.action.q01), np.asarray(st.action.q99)) if st is not None else (None, None)
    return registry.factory(policy.chunk_len, policy.action_dim, *q)


def _groups(cells: Sequence[Cell], per_cell: int, ens_cache: dict, make):
    """One Group per run of consecutive cells that share an ensembler configuration, each built by
    `make` (ensembler_factory(policy): the policy's sizes and statistics)."""
    groups, rows = [], []
    i = 0
    while i < len(cells):
        j = i
        while j < len(cells) and (cells[j].ensembler, cells[j].options) == (cells[i].ensembler, cells[i].options):
            j += 1
        key = (cells[i].ensembler, cells[i].options)
        if key not in ens_cache:
            ens_cache[key] = make({"name": key[0], **dict(key[1])})[0]
        thr = None
        if cells[i].threshold is not None:
            thr = tuple(float(c.threshold) for c in cells[i:j] for _ in range(per_cell))
        groups.append(control.Group(ens_cache[key], per_cell * (j - i), thr))
        rows += [c for c in cells[i:j] for _ in range(per_cell)]
        i = j
    return groups, rows


def run_sweep(policy, suites: Sequence[str], cells: Sequence[Cell], episodes_per_task: int = 10,
              num_envs: int = 32, seeds: Sequence[int] = (7,), backend: str = "auto",
              max_steps: int | None = None, videos: int = 2, mad_traces: int = 2, render_size: int | None = None,
              progress: bool = True, tasks: Sequence[str] | None = None) -> SweepResult:
    """Run every cell on every task of `suites` (Table III names or sim suite names) for each seed.
    `tasks` restricts to these task names; `max_steps` caps every task's episode length (tests)."""
    from tqdm.auto import tqdm

    if episodes_per_task < 1 or num_envs < 1:
        raise ValueError(f"episodes_per_task={episodes_per_task}, num_envs={num_envs}: both must be >= 1")
    if not cells:
        raise ValueError("no sweep cells: pass at least one ensembler")
    backend = rollout.default_backend() if backend == "auto" else backend
    suite_tasks = []
    for s in suites:
        sim_suite = rollout.resolve_suite(s)
        ts = [t for t in sim_tasks.suite(sim_suite) if not tasks or t.name in tasks]
        if not ts:
            raise ValueError(f"no task of suite {s!r} matches {list(tasks)}")
        if max_steps:
            ts = [dataclasses.replace(t, max_steps=min(t.max_steps, int(max_steps))) for t in ts]
        suite_tasks.append((s, sim_suite, ts))
    render = bool(policy.needs_images or (videos and backend == "mjx"))
    size = render_size or policy.image_size or 64
    per_cell = max(1, min(episodes_per_task, num_envs // len(cells)))
    rounds = -(-episodes_per_task // per_cell)
    K = policy.chunk_len
    total = len(cells) * sum(len(ts) for _, _, ts in suite_tasks) * len(seeds)
    bar = tqdm(total=total, unit="cell", disable=not progress, file=sys.stderr, dynamic_ncols=True)
    records, traces, vids = [], [], []
    horizons = {c.label: np.zeros(K, np.int64) for c in cells}
    ens_cache: dict = {}
    instructions = [t.instruction for _, _, ts in suite_tasks for t in ts]
    policy.bind(instructions)
    make = ensembler_factory(policy)
    task_id = 0
    for suite_name, sim_suite, ts in suite_tasks:
        names = [t.name for t in sim_tasks.suite(sim_suite)]
        for ti, task in enumerate(ts):
            index = names.index(task.name)
            for si, seed in enumerate(seeds):
                groups, rows = _groups(cells, per_cell, ens_cache, make)
                ok = {c.label: 0 for c in cells}
                for r in range(rounds):
                    ep = np.concatenate([np.arange(r * per_cell, (r + 1) * per_cell)] * len(cells))  # cell-major, as rows
                    keys = rollout.episode_keys(seed, sim_suite, index, ep)
                    sample = ti == 0 and si == 0 and r == 0
                    video_rows = tuple(i for i, e in enumerate(ep) if e < videos) if (sample and render) else ()
                    res = rollout.run_batch(backend, policy, groups, task, task_id, keys, render_size=size,
                                            render=render, video_rows=video_rows)
                    for row, (cell, e) in enumerate(zip(rows, ep)):
                        if e >= episodes_per_task:
                            continue  # padding of the last round
                        q = res.query[:, row]
                        h = res.horizon[q, row]
                        horizons[cell.label] += np.bincount(np.clip(h, 1, K) - 1, minlength=K)[:K]
                        rec = {"suite": suite_name, "sim_suite": sim_suite, "task": task.name,
                               "instruction": task.instruction, "cell": cell.label, "ensembler": cell.ensembler,
                               "threshold": cell.threshold, "seed": int(seed), "episode": int(e),
                               "success": bool(res.success[row]), "length": int(res.length[row]),
                               "max_steps": task.max_steps, "queries": int(res.queries[row]),
                               "mean_horizon": float(h.mean()) if h.size else 0.0}
                        records.append(rec)
                        ok[cell.label] += rec["success"]
                        tag = {k: rec[k] for k in ("suite", "task", "cell", "episode", "success")}
                        if sample and e < mad_traces:
                            t_idx = np.nonzero(q)[0]
                            traces.append({**tag, "threshold": cell.threshold, "t": t_idx.tolist(),
                                           "mad": res.mad[t_idx, row].mean(-1).tolist()})
                        if row in video_rows and res.frames is not None:
                            frames = res.frames[:, video_rows.index(row)]
                            vids.append({**tag, "frames": frames[: rec["length"] + 1]})
                bar.update(len(cells))
                bar.set_postfix(task=task.name, **{c.label[:20]: ok[c.label] for c in cells[:3]})
            task_id += 1
    bar.close()
    meta = {"policy": getattr(policy, "name", type(policy).__name__), "backend": backend,
            "suites": [s for s, _, _ in suite_tasks], "cells": [c.label for c in cells],
            "episodes_per_task": episodes_per_task, "num_envs": num_envs, "seeds": [int(s) for s in seeds],
            "max_steps": max_steps, "render_size": size if render else None, "chunk_len": K}
    return SweepResult(records, horizons, traces, vids, meta)


def run_rounds(policy, suite: str, cells: Sequence[Cell], per_cell: int, *, max_rounds: int = 1,
               budget_s: float | None = None, seed: int = 7, backend: str = "auto", max_steps: int | None = None,
               tasks: Sequence[str] | None = None, mad_traces: int = 2, log=None) -> SweepResult:
    """A sweep that fits a time budget: rounds of `per_cell` episodes per (cell, task), round r on
    seed `seed + r`, one task at a time, every cell side by side in one batch of
    len(cells) * per_cell envs (the same compiled layout for every task and round).

    With `budget_s`, round r > 0 starts only while the last round's time still fits, so finished
    rounds cover every task equally; the first round always runs, stopping between tasks once the
    budget is spent. meta gains rounds, complete_rounds, tasks_done, round_s and episodes per
    (cell, task). Episode layouts are those of run_sweep with seeds [seed + r] (paired cells)."""
    import time

    sim_suite = rollout.resolve_suite(suite)
    names = [t.name for t in sim_tasks.suite(sim_suite) if not tasks or t.name in tasks]
    if not names:
        raise ValueError(f"no task of suite {suite!r} matches {list(tasks or [])}")
    if per_cell < 1 or max_rounds < 1:
        raise ValueError(f"per_cell={per_cell}, max_rounds={max_rounds}: both must be >= 1")
    t0 = time.monotonic()
    records, traces, round_s, meta, horizons = [], [], [], None, None
    done_tasks: list[str] = []
    for r in range(max_rounds):
        if r and budget_s is not None and time.monotonic() - t0 + round_s[-1] > budget_s:
            break
        t_round = time.monotonic()
        for i, name in enumerate(names):
            if budget_s is not None and r == 0 and i and time.monotonic() - t0 > budget_s:
                break
            t_task = time.monotonic()
            res = run_sweep(policy, [suite], cells, episodes_per_task=per_cell, num_envs=per_cell * len(cells),
                            seeds=[seed + r], backend=backend, max_steps=max_steps, videos=0,
                            mad_traces=mad_traces if (r, i) == (0, 0) else 0, progress=False, tasks=[name])
            records += res.records
            traces += res.mad_traces
            meta = meta or res.meta
            horizons = res.horizons if horizons is None else {k: horizons[k] + v for k, v in res.horizons.items()}
            if r == 0:
                done_tasks.append(name)
            if log:
                ok = {c.label: sum(x["success"] for x in res.records if x["cell"] == c.label) for c in cells}
                log(f"sweep round {r} {name}: {time.monotonic() - t_task:.1f}s, successes of {per_cell}: {ok}")
        round_s.append(time.monotonic() - t_round)
    complete = len(round_s) if len(done_tasks) == len(names) else 0
    meta = dict(meta, seeds=[seed + r for r in range(len(round_s))], rounds=len(round_s), complete_rounds=complete,
                tasks_done=done_tasks, round_s=[round(x, 1) for x in round_s], per_cell_round=per_cell,
                episodes_per_task=per_cell * len(round_s), num_envs=per_cell * len(cells),
                seconds=round(time.monotonic() - t0, 1))
    return SweepResult(records, horizons, traces, [], meta)
