"""The paper's evidence re-measured in the twin (issue 25): planned work units, paired seeds, and
an append-only episode log that a killed run resumes from.

A *unit* is one batch the existing evaluator runs (sweep.run_sweep for one task and one seed, or
rollout.run_batch for a calibration batch): stage, checkpoint, suite, task, round r, the cells it
holds side by side and `per_cell` episodes of each. Round r of every stage uses seed
`seed0 + r` and episode ids 0 .. per_cell-1, so the episode key (rollout.episode_keys: seed,
suite, task, episode) of an episode is the same in every cell, every checkpoint and every
batching: cells are compared on the same episodes (paired). `seed0` is the caller's: the
evaluation stream (recipes.pipeline.eval_seed) for the tables, the validation stream for the
Calibrator, which must not see the evaluation episodes.

EpisodeLog (episodes.jsonl): one JSON line per episode (stage, checkpoint, suite, task, seed,
episode, cell, ensembler and its options, success, steps, policy calls, ...); a unit's lines are
written by ONE append and fsync'd. On open, lines that do not parse (a torn last line after
kill -9) and units with fewer lines than their size are dropped and the file is rewritten
atomically without them, so a rerun redoes exactly the unfinished units and never duplicates an
episode.

`write_compressed` keeps the same log as JSON lines .jsonl.gz (what lands in the repo) and
`read_records` reads either. This file runs batches and writes the log; tables, tests and plots
are evidence_report.py's. It imports nothing of evla_jax.training (the benchmarks/ script derives
the seeds from the config).
"""

from __future__ import annotations

import dataclasses
import gzip
import json
import os
import time
from collections.abc import Callable, Sequence

import numpy as np

from evla_jax.actions import registry
from evla_jax.evaluation import rollout, sweep
from evla_jax.sim import tasks as sim_tasks

ENSEMBLERS = registry.PAPER_NAMES  # paper Table IV (the variants: registry.NAMES)
GENERALIZATION = rollout.GENERALIZATION  # paper Table III rows
PAPER_DEFAULT = {"threshold": 0.03, "replan_threshold": 0.06, "min_actions": 4}  # SPEC section 3
STAGES = ("iv", "iii", "calibrate", "thresholds")


@dataclasses.dataclass(frozen=True)
class Unit:
    stage: str
    checkpoint: str
    suite: str  # a Table III name ("in_distribution", ...)
    task: str
    round: int
    seed: int
    cells: tuple  # sweep.Cell, side by side in one batch
    per_cell: int

    @property
    def uid(self) -> str:
        cells = "+".join(c.label for c in self.cells)
        return (f"{self.stage}|{self.checkpoint}|{self.suite}|{self.task}|r{self.round}|s{self.seed}|"
                f"n{self.per_cell}|{cells}")

    @property
    def size(self) -> int:
        return self.per_cell * len(self.cells)


def cell_params(cell: sweep.Cell) -> dict | None:
    """AdaHorizon's (threshold, replan_threshold, min_actions) of a cell: the paper's and the
    variants' with their thresholds as options (None for other ensemblers)."""
    opts = dict(cell.options)
    if cell.ensembler != "adahorizon" and not (cell.ensembler == "adahorizon_norm" and "threshold" in opts):
        return None
    p = dict(PAPER_DEFAULT, **{k: opts[k] for k in ("replan_threshold", "min_actions") if k in opts})
    p["threshold"] = float(cell.threshold if cell.threshold is not None else opts.get("threshold", p["threshold"]))
    return {"threshold": float(p["threshold"]), "replan_threshold": float(p["replan_threshold"]),
            "min_actions": int(p["min_actions"])}


def cell_options(cell: sweep.Cell) -> dict:
    """The cell's ensembler options as JSON values (tuples -> lists; its grid threshold included)."""
    opts = {k: (list(v) if isinstance(v, tuple) else v) for k, v in cell.options}
    if cell.threshold is not None:
        opts["threshold"] = float(cell.threshold)
    return opts


def cell_label(cell: sweep.Cell) -> str:
    """A table's name for the cell (registry.label: statistics left out)."""
    return registry.label(cell.ensembler, cell_options(cell))


def grid_cells(thresholds: Sequence[float], replans: Sequence[float], min_actions: Sequence[int],
               calibrated: tuple[float, float] | None = None, spec: dict | None = None) -> list[sweep.Cell]:
    """The AdaHorizon grid as sweep cells: the threshold is a per-env state row (the grid's traced
    axis: one compiled program serves every threshold); each (replan_threshold, min_actions) pair
    is one ensembler group of the same batch (static configuration). `calibrated` (threshold,
    replan) adds the Calibrator's pick (min_actions 4) as one more cell. `spec` {"name", **options}:
    a variant's grid instead (adahorizon_norm: its thresholds in normalized units), every point a
    cell with its thresholds as options (control.Group's per-env rows are the paper's alone)."""
    spec = dict(spec or {"name": "adahorizon"})
    if spec["name"] == "adahorizon" and len(spec) == 1:
        specs = [{"name": "adahorizon", "replan_threshold": float(r), "min_actions": int(m)}
                 for m in min_actions for r in replans]
        cells = sweep.make_cells(specs, [float(t) for t in thresholds])
        if calibrated is not None:
            t, r = (float(f"{x:.4g}") for x in calibrated)
            cells += sweep.make_cells([{"name": "adahorizon", "replan_threshold": r}], [t])
        return cells
    spec.pop("min_actions", None)  # the grid's axis; the Calibrator's point keeps the default 4, unnamed (the
    cells = [dict(spec, threshold=float(t), replan_threshold=float(r), min_actions=int(m))  # report's marker)
             for m in min_actions for r in replans for t in thresholds]
    if calibrated is not None:
        t, r = (float(f"{x:.4g}") for x in calibrated)
        cells.append(dict(spec, threshold=t, replan_threshold=r))
    return sweep.make_cells(cells)


def plan(stage: str, checkpoint: str, suite: str, task_names: Sequence[str] | None, cells: Sequence[sweep.Cell],
         episodes_per_task: int, num_envs: int, seed0: int, shared: bool = True) -> list[Unit]:
    """Units of one stage, round-major (round r covers every task and cell before round r+1 starts,
    so a budget-cut stage is balanced). shared: every cell in one batch (one compile per layout;
    the wall time is the batch's), else one batch per cell (wall time per cell, more compiles).
    per_cell = num_envs // cells per batch (at least 1, at most episodes_per_task); rounds =
    ceil(episodes_per_task / per_cell), so each (cell, task) gets >= episodes_per_task episodes."""
    if episodes_per_task < 1 or num_envs < 1:
        raise ValueError(f"episodes_per_task={episodes_per_task}, num_envs={num_envs}: both must be >= 1")
    if stage not in STAGES:
        raise ValueError(f"stage {stage!r}: use one of {STAGES}")
    names = suite_task_names(suite, task_names)
    batches = [tuple(cells)] if shared else [(c,) for c in cells]
    per_cell = max(1, min(episodes_per_task, num_envs // len(batches[0])))
    rounds = -(-episodes_per_task // per_cell)
    return [Unit(stage, checkpoint, suite, t, r, int(seed0) + r, b, per_cell)
            for r in range(rounds) for t in names for b in batches]


def suite_task_names(suite: str, task_names: Sequence[str] | None) -> list[str]:
    """The tasks of `suite` among `task_names` (None: all), in the suite's order. The OOD-task
    suite shares no name with the trained suite: given none of its own names, it runs whole; the
    other suites are the trained tasks in new conditions and keep the same subset."""
    sim_suite = rollout.resolve_suite(suite)
    all_names = [t.name for t in sim_tasks.suite(sim_suite)]
    if not task_names:
        return all_names
    inter = [n for n in all_names if n in task_names]
    if not inter and sim_suite == "ood_tasks":
        return all_names
    unknown = [n for n in task_names if n not in all_names]
    if unknown:
        raise ValueError(f"tasks {unknown} are not in suite {suite!r}: use names of {all_names}")
    return inter


def unpromptable(policy, suite: str, task_names: Sequence[str]) -> dict[str, str]:
    """{task: why} of the tasks whose instruction the policy cannot take (policy.bind raises,
    e.g. a prompt longer than the model's max_tokens): a run skips them and the report says so."""
    out = {}
    for name in task_names:
        _, _, task = _task(suite, name, None)
        try:
            policy.bind([task.instruction])
        except ValueError as e:
            out[name] = str(e)
    return out


def _task(suite: str, name: str, max_steps: int | None):
    sim_suite = rollout.resolve_suite(suite)
    names = [t.name for t in sim_tasks.suite(sim_suite)]
    task = sim_tasks.suite(sim_suite)[names.index(name)]
    if max_steps:
        task = dataclasses.replace(task, max_steps=min(task.max_steps, int(max_steps)))
    return sim_suite, names.index(name), task


def key_bits(seed: int, sim_suite: str, task_index: int, episodes) -> list[list[int]]:
    import jax

    keys = rollout.episode_keys(seed, sim_suite, task_index, np.asarray(episodes))
    return np.asarray(jax.random.key_data(keys)).tolist()


def run_unit(policy, unit: Unit, backend: str = "cpu", max_steps: int | None = None) -> list[dict]:
    """Run one unit with the existing evaluator; returns its episode records (sweep's record plus
    stage, checkpoint, unit, round, key, policy_calls, steps, actions_per_call, wall_s)."""
    t0 = time.perf_counter()
    sim_suite, index, task = _task(unit.suite, unit.task, max_steps)
    if unit.stage == "calibrate":
        recs = _calibration_batch(policy, unit, task, sim_suite, index, backend)
    else:
        res = sweep.run_sweep(policy, [unit.suite], list(unit.cells), episodes_per_task=unit.per_cell,
                              num_envs=unit.size, seeds=[unit.seed], backend=backend, max_steps=max_steps,
                              videos=0, mad_traces=0, progress=False, tasks=[unit.task])
        recs = res.records
    wall = time.perf_counter() - t0
    keys = key_bits(unit.seed, sim_suite, index, range(unit.per_cell))
    by_label = {c.label: c for c in unit.cells}
    out = []
    for r in recs:
        calls = int(r["queries"])
        cell = by_label[r["cell"]]
        out.append(dict(r, stage=unit.stage, checkpoint=unit.checkpoint, unit=unit.uid, unit_size=unit.size,
                        round=unit.round, key=keys[r["episode"]], params=cell_params(cell),
                        ensembler_options=cell_options(cell), label=cell_label(cell),
                        policy_calls=calls, steps=int(r["length"]),
                        actions_per_call=(int(r["length"]) / calls) if calls else 0.0,
                        wall_s=wall / unit.size, batch_wall_s=round(wall, 3)))
    if len(out) != unit.size:
        raise RuntimeError(f"unit {unit.uid} gave {len(out)} episodes, expected {unit.size}")
    return out


def _calibration_batch(policy, unit: Unit, task, sim_suite: str, index: int, backend: str) -> list[dict]:
    """AdaHorizon at its defaults on one batch; each record keeps the MAD of every chunk the
    episode queried ("queries K"), what the Calibrator reads."""
    from evla_jax.evaluation import control

    (cell,) = unit.cells
    policy.bind([task.instruction])
    ens = sweep.ensembler_factory(policy)({"name": cell.ensembler, **dict(cell.options)})[0]
    groups = [control.Group(ens, unit.per_cell)]
    keys = rollout.episode_keys(unit.seed, sim_suite, index, np.arange(unit.per_cell))
    render = bool(policy.needs_images)
    res = rollout.run_batch(backend, policy, groups, task, 0, keys, render_size=policy.image_size or 64,
                            render=render)
    recs = []
    for row in range(unit.per_cell):
        q = res.query[:, row]
        h = res.horizon[q, row]
        recs.append({"suite": unit.suite, "sim_suite": sim_suite, "task": task.name, "instruction": task.instruction,
                     "cell": cell.label, "ensembler": cell.ensembler, "threshold": cell.threshold,
                     "seed": unit.seed, "episode": row, "success": bool(res.success[row]),
                     "length": int(res.length[row]), "max_steps": task.max_steps, "queries": int(res.queries[row]),
                     "mean_horizon": float(h.mean()) if h.size else 0.0,
                     "mads": np.round(res.mad[q, row].astype(np.float64), 6).tolist()})
    return recs


# ------------------------------------------------------------------------------------ the episode log

class EpisodeLog:
    """episodes.jsonl under `out_dir` (module docstring). `done` maps unit uid -> its records."""

    def __init__(self, out_dir: str):
        os.makedirs(out_dir, exist_ok=True)
        self.path = os.path.join(out_dir, "episodes.jsonl")
        self.done: dict[str, list[dict]] = {}
        self.dropped = 0
        self._load()

    def _load(self):
        if not os.path.exists(self.path):
            return
        with open(self.path, "rb") as f:
            self.done, bad = _complete_units(f.read())
        self.dropped = bad
        if bad:  # rewrite without the unfinished units: the rerun appends them whole
            tmp = self.path + f".tmp-{os.getpid()}"
            with open(tmp, "w") as f:
                for recs in self.done.values():
                    f.writelines(json.dumps(r) + "\n" for r in recs)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)

    def append(self, unit: Unit, records: list[dict]) -> None:
        blob = "".join(json.dumps(r) + "\n" for r in records).encode()
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, blob)
            os.fsync(fd)
        finally:
            os.close(fd)
        self.done[unit.uid] = records

    def records(self) -> list[dict]:
        return [r for recs in self.done.values() for r in recs]


def read_records(source: str) -> list[dict]:
    """Every episode of the complete units of a log (read only: torn or partial units are skipped,
    nothing is rewritten). `source`: a run's --out folder (its episodes.jsonl, else the compressed
    episodes.jsonl.gz) or a log file itself (.jsonl or .jsonl.gz, e.g. one under benchmarks/results/)."""
    path = source
    if os.path.isdir(source):
        path = os.path.join(source, "episodes.jsonl")
        if not os.path.exists(path) and os.path.exists(path + ".gz"):
            path += ".gz"
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path} does not exist: run benchmarks/evidence.py with this --out first, or "
                                f"pass the episode log (.jsonl.gz) itself")
    if path.endswith(".gz"):
        with gzip.open(path, "rb") as f:
            data = f.read()
    else:
        with open(path, "rb") as f:
            data = f.read()
    done, _ = _complete_units(data)
    return [r for recs in done.values() for r in recs]


def write_compressed(records: Sequence[dict], path: str) -> str:
    """The log as JSON lines, gzip-compressed, written atomically (a temporary file in the same
    folder, then os.replace); mtime 0, so the same records give the same bytes."""
    from evla_jax import atomic

    def write(tmp):
        with open(tmp, "wb") as raw, gzip.GzipFile(fileobj=raw, mode="wb", mtime=0, filename="") as f:
            for r in records:
                f.write((json.dumps(r) + "\n").encode())

    return atomic.write_file(path, write)


def _complete_units(data: bytes) -> tuple[dict[str, list[dict]], int]:
    """({uid: records} of the units whose every (cell, episode) is present, the first copy of each;
    the number of lines left out: unparsable (a torn last line), partial units, duplicates)."""
    lines = data.split(b"\n")
    bad = 1 if lines.pop().strip() else 0  # b"" when the file ends with a newline, else a torn line
    by_unit: dict[str, list[dict]] = {}
    for ln in lines:
        try:
            rec = json.loads(ln)
            by_unit.setdefault(rec["unit"], []).append(rec)
        except (ValueError, KeyError, TypeError):
            bad += 1
    done = {}
    for uid, recs in by_unit.items():
        uniq: dict = {}
        for r in recs:
            uniq.setdefault((r["cell"], r["episode"]), r)
        if len(uniq) == recs[0]["unit_size"]:
            done[uid] = list(uniq.values())
        bad += len(recs) - (len(uniq) if uid in done else 0)
    return done, bad


def run_units(policy, units: Sequence[Unit], log: EpisodeLog, *, backend: str = "cpu",
              max_steps: int | None = None, budget_s: float | None = None,
              deadline: float | None = None, say: Callable[[str], None] = print) -> dict:
    """Run the units not yet in `log`, in order, appending each as it completes. A unit starts only
    while its stage budget (`budget_s` from now) and the absolute `deadline` (time.monotonic())
    leave room for the slowest unit seen so far (of those whose program was compiled already, if
    any). Returns {"run", "skipped", "left", "seconds"}."""
    t0 = time.monotonic()
    todo = [u for u in units if u.uid not in log.done]
    slowest = {True: 0.0, False: 0.0}  # the slowest batch whose layout was compiled already / was not
    ran = 0
    warm: set = set()
    for i, u in enumerate(todo):
        now = time.monotonic()
        est = slowest[True] or slowest[False]
        if (budget_s is not None and now - t0 + est > budget_s) or (deadline is not None and now + est > deadline):
            say(f"  budget reached: {len(todo) - i} of {len(units)} units of this stage left (rerun to resume)")
            return {"run": ran, "skipped": len(units) - len(todo), "left": len(todo) - i, "seconds": now - t0}
        t_u = time.monotonic()
        recs = run_unit(policy, u, backend, max_steps)
        layout = (u.stage == "calibrate", tuple(c.label for c in u.cells), u.per_cell,
                  u.task if backend == "mjx" else None)
        is_warm = layout in warm
        for r in recs:  # the first batch of a layout in a process includes its compile
            r["warm"] = is_warm
        warm.add(layout)
        log.append(u, recs)
        dt = time.monotonic() - t_u
        slowest[is_warm], ran = max(slowest[is_warm], dt), ran + 1
        ok = sum(r["success"] for r in recs)
        say(f"  [{u.stage} {u.checkpoint}] {u.suite}/{u.task} round {u.round} (seed {u.seed}): "
            f"{ok}/{len(recs)} successes, {dt:.1f} s")
    return {"run": ran, "skipped": len(units) - len(todo), "left": 0, "seconds": time.monotonic() - t0}


def calibrated_pick(records: Sequence[dict], threshold_pct: float = 75.0, replan_pct: float = 90.0,
                    include_failures: bool = False):
    """The Calibrator's (threshold, replan_threshold) from the calibration episodes (stage
    "calibrate"), pooled over tasks: one point of the grid, min_actions at the paper's 4. None if
    no calibration episode succeeded (include_failures: every episode counts, a fallback that the
    caller must say it used)."""
    from evla_jax.actions.calibrate import Calibrator

    cal = Calibrator(threshold_pct=threshold_pct, replan_pct=replan_pct)
    for r in records:
        if r["stage"] == "calibrate" and r.get("mads"):
            cal.add_episode("all", r["mads"], r["success"] or include_failures)
    return cal.thresholds().get("all")
