"""Kill -9 `python train.py --config=configs/sim.py:debug` at random moments, run the same command
again, and check that it resumes exactly (issue 19):

  * every rerun resumes from the last checkpoint that was complete when the previous run died
    (read back from the probe's "restore N" line, against the step folders on disk at the kill),
    and no partial checkpoint is ever read;
  * the continuation is bit-identical to an uninterrupted run: the final TrainState (params,
    optimizer state, rng, step) compared leaf by leaf with np.array_equal, the per-step loss rows
    of metrics.jsonl compared exactly, also the rows a killed run wrote past its last checkpoint
    (the rerun computes those steps again and must get the same numbers).

Kill moments are aimed with the probe (tests/faults/probe/sitecustomize.py, on the child's
PYTHONPATH only): inside a train step, inside an asynchronous checkpoint save (the write goes on
in Orbax's background thread after save() returns), while the data pipeline reads a block of its
shuffle buffer, and at a uniformly random time since start.  After each kill the probe's log says
where it landed.  One persistent XLA compilation cache (JAX_COMPILATION_CACHE_DIR) serves every
process, so only the first one compiles.

  nice -n 15 python tests/faults/kill_train.py --kills=24 --out=/tmp/evla_kill   # the full run
  tests/faults/test_kill_train.py                                      # CI: 2 kills; slow: 20+

Runs on the CPU; start it under `nice -n 15` (the children inherit it).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PROBE = os.path.join(ROOT, "tests", "faults", "probe")
KINDS = ("step", "save", "fill", "random")
DATASET = "evla_sim_real_debug"


@dataclass
class Setup:
    out: str
    steps: int = 12
    save_every: int = 3
    total_steps: int = 12  # the schedule's length: fixed, so every length of run shares one XLA program
    tasks: str = "pick_block_away"  # the collected dataset: one task, 2 episodes (configs/sim.py:debug)
    nice: int = 0  # extra niceness of each child on top of the inherited one (run the campaign under nice)
    data: str = ""  # a data_dir holding evla_sim_real_debug (default: out/data, collected by the first run)
    cache: str = ""  # the XLA compilation cache shared by every process (default: out/jax_cache)

    @property
    def data_dir(self):
        return self.data or os.path.join(self.out, "data")

    @property
    def cache_dir(self):
        return self.cache or os.path.join(self.out, "jax_cache")

    def command(self, workdir: str) -> list[str]:
        return (["nice", "-n", str(self.nice)] if self.nice else []) + [
            sys.executable, "train.py", "--config=configs/sim.py:debug",
            f"--config.workdir={workdir}", f"--config.data.data_dir={self.data_dir}",
            "--config.eval.enabled=False", f"--config.collect.tasks={self.tasks}",
            f"--config.train.steps={self.steps}", f"--config.optim.total_steps={self.total_steps}",
            f"--config.train.save_every={self.save_every}", "--config.train.log_every=1"]


@dataclass
class Run:
    """One process: its probe events, what was on disk when it ended, where a kill landed."""
    index: int
    kind: str | None  # the kill aimed at (None: run to completion)
    rc: int = 0
    killed: bool = False
    events: list = field(default_factory=list)  # (t, name, n)
    restored: int | None = None
    complete_before: int | None = None  # last complete checkpoint when this run started
    complete_after: list = field(default_factory=list)
    partial_after: list = field(default_factory=list)
    rows: dict = field(default_factory=dict)  # metrics.jsonl rows by step, as left by this run
    landed: list = field(default_factory=list)
    seconds: float = 0.0


def complete_steps(workdir: str) -> tuple[list[int], list[str]]:
    """Step folders Orbax finalized (a plain number: renamed from its tmp folder when complete)
    and the unfinished ones (tmp folders a killed save left)."""
    d = os.path.join(workdir, "checkpoints")
    if not os.path.isdir(d):
        return [], []
    names = os.listdir(d)
    return sorted(int(n) for n in names if n.isdigit()), sorted(n for n in names if "tmp" in n)  # Orbax: <step>.orbax-checkpoint-tmp[-<t>]


def read_rows(workdir: str) -> dict:
    rows = {}
    path = os.path.join(workdir, "metrics.jsonl")
    if os.path.exists(path):
        with open(path) as f:
            for line in f:
                try:
                    r = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a line cut short by the kill
                if r.get("kind", "train") != "train":
                    continue  # validation / closed-loop rows of the training hooks
                r.pop("samples_per_s", None)  # wall-clock, not a result
                rows[r["step"]] = r
    return rows


def read_events(path: str) -> list:
    out = []
    if os.path.exists(path):
        with open(path) as f:
            for line in f:
                parts = line.split()
                if len(parts) >= 2:
                    out.append((float(parts[0]), parts[1], int(parts[2]) if len(parts) > 2 else None))
    return out


def load_state(workdir: str, step: int) -> dict:
    """The saved TrainState of one step as {path: numpy array} (Orbax, without a target)."""
    import jax
    import orbax.checkpoint as ocp

    c = ocp.StandardCheckpointer()
    try:
        tree = c.restore(os.path.join(workdir, "checkpoints", str(step), "state"))
    finally:
        c.close()
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(p): np.asarray(x) for p, x in flat}


def classify(events: list, partial_saves: set) -> list[str]:
    """Where a kill landed, from the events logged before it."""
    open_steps, open_fill, saves, begun = set(), 0, set(), False
    for _, name, n in events:
        if name == "step-begin":
            open_steps.add(n)
            begun = True
        elif name == "step-end":
            open_steps.discard(n)
        elif name == "fill-begin":
            open_fill += 1
        elif name == "fill-end":
            open_fill -= 1
        elif name == "save-begin":
            saves.add(n)
    where = [f"inside step {n}" for n in sorted(open_steps)]
    where += ["inside async checkpoint save"] * bool(saves & partial_saves)
    where += ["while the data pipeline fills its buffer"] * (open_fill > 0)
    if not where:
        where = ["before the first step (startup, restore, compile)" if not begun else "between phases"]
    return where


class Runner:
    def __init__(self, setup: Setup, rng: random.Random, log=print):
        self.s, self.rng, self.log = setup, rng, log
        self.durations: dict = {}
        self.n = 0

    def _env(self, probe_log: str) -> dict:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([PROBE, ROOT] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        env.update(EVLA_PROBE_LOG=probe_log, JAX_COMPILATION_CACHE_DIR=self.s.cache_dir,
                   JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", TF_CPP_MIN_LOG_LEVEL="3",
                   JAX_PLATFORMS="cpu")
        return env

    def run(self, workdir: str, kind: str | None, watch_saves: bool = False, timeout: float = 3600,
            name: str = "") -> Run:
        self.n += 1
        r = Run(self.n, kind)
        before, _ = complete_steps(workdir)
        r.complete_before = max(before) if before else None
        name = name or f"{self.n:03d}"
        probe_log = os.path.join(self.s.out, f"probe-{name}.log")
        with open(os.path.join(self.s.out, f"run-{name}.out"), "w") as out:
            t0 = time.time()
            p = subprocess.Popen(self.s.command(workdir), cwd=ROOT, env=self._env(probe_log), stdout=out,
                                 stderr=subprocess.STDOUT, start_new_session=True)
            self.save_seen = {}
            r.killed = self._aim_and_kill(p, kind, probe_log, workdir, r.complete_before, t0, watch_saves)
            r.rc = p.wait(timeout=timeout)
            r.seconds = time.time() - t0
        r.events = read_events(probe_log)
        r.complete_after, r.partial_after = complete_steps(workdir)
        r.rows = read_rows(workdir)
        restores = [n for _, name, n in r.events if name == "restore"]
        r.restored = restores[-1] if restores else None
        if r.killed:
            saved = {n for _, name, n in r.events if name == "save-begin"}
            r.landed = classify(r.events, saved - set(r.complete_after))
        return r

    # -- aiming ----------------------------------------------------------------------------------
    def _wait_event(self, p, probe_log, want, t0):
        while p.poll() is None:  # a loaded machine can take many minutes to get there
            for t, name, n in read_events(probe_log):
                if want(name, n):
                    return t
            time.sleep(0.005)
        return None

    def _aim_and_kill(self, p, kind, probe_log, workdir, resumed, t0, watch_saves) -> bool:
        d, s = self.durations, self.s
        first = (resumed or 0) + 1
        if first > s.steps:  # the run is complete already: nothing left to kill it in
            kind = None
        if kind is None:
            if watch_saves:  # the reference: when does each step folder appear after save-begin?
                while p.poll() is None:
                    for k in complete_steps(workdir)[0]:
                        self.save_seen.setdefault(k, time.time())
                    time.sleep(0.01)
            return False
        if kind == "step":
            k = self.rng.randint(first, max(first, s.steps - 1))  # the last step's kill could miss the exit
            t = self._wait_event(p, probe_log, lambda name, n: name == "step-begin" and n == k, t0)
            delay = self.rng.uniform(0, d.get("step", 0.2))
        elif kind == "save":
            saves = [k for k in range(s.save_every, s.steps + 1, s.save_every) if k >= first]
            k = self.rng.choice(saves or [s.steps])
            t = self._wait_event(p, probe_log, lambda name, n: name == "save-begin" and n == k, t0)
            delay = self.rng.uniform(0, d.get("save", 0.5))
        elif kind == "fill":
            t = self._wait_event(p, probe_log, lambda name, n: name == "fill-begin", t0)
            delay = self.rng.uniform(0, d.get("fill", 0.2))
        else:
            t, delay = t0, self.rng.uniform(0, d.get("total", 60.0))
        if t is None:
            return False
        while time.time() < t + delay and p.poll() is None:
            time.sleep(0.002)
        if p.poll() is not None:
            return False
        os.kill(p.pid, signal.SIGKILL)  # only the child this runner started
        return True

    def learn_durations(self, ref: Run, workdir: str):
        ev = ref.events
        begins = {n: t for t, name, n in ev if name == "step-begin"}
        ends = {n: t for t, name, n in ev if name == "step-end"}
        steps = [ends[n] - begins[n] for n in begins if n in ends and n > 1]  # step 1 compiles
        saves = [self.save_seen[n] - t for t, name, n in ev if name == "save-begin" and n in self.save_seen]
        fills, open_t = [], None
        for t, name, _ in ev:
            if name == "fill-begin":
                open_t = t
            elif name == "fill-end" and open_t is not None:
                fills.append(t - open_t)
        self.durations = {"step": float(np.median(steps)) if steps else 0.2,
                          "save": float(np.median(saves)) if saves else 3.0,
                          "fill": float(np.median(fills)) if fills else 0.2, "total": ref.seconds}


def compare_states(a: dict, b: dict) -> list[str]:
    bad = sorted(set(a) ^ set(b))
    bad += [k for k in sorted(set(a) & set(b)) if a[k].dtype != b[k].dtype or not np.array_equal(a[k], b[k])]
    return bad


def _dump(setup: Setup, report: dict) -> None:
    """The report so far, atomically (a long campaign can be stopped and still be read)."""
    tmp = os.path.join(setup.out, "report.json.tmp")
    with open(tmp, "w") as f:
        json.dump(report, f, indent=1, default=str)
    os.replace(tmp, os.path.join(setup.out, "report.json"))


def _episode(setup: Setup, e: int, n_kill: int, first_kind: int, runner: "Runner", ref_rows: dict,
             ref_state: dict, report: dict, lock, log) -> None:
    """One fresh workdir: n_kill runs killed at aimed moments, then one run to the end.

    An aimed run can end with the training finished (a random moment after the last save, or a
    kill that missed the exit); nothing is left to kill in that workdir, so it starts over, and
    aimed runs go on (at most 2 * n_kill + 2) until n_kill of them were killed."""
    wd = os.path.join(setup.out, f"episode-{e:02d}")
    shutil.rmtree(wd, ignore_errors=True)
    runs, j, killed = [], 0, 0
    while True:
        final = killed >= n_kill or j >= 2 * n_kill + 2
        kind = None if final else KINDS[(first_kind + killed) % len(KINDS)]  # every kind in turn
        r = runner.run(wd, kind, name=f"e{e:02d}-r{j}")
        runs.append(r)
        fails = []
        # resumes from the last complete checkpoint (None: starts fresh), never from a partial one
        if r.restored != r.complete_before and not (r.killed and r.restored is None and not any(
                name == "restore" or name.startswith("step") for _, name, _ in r.events)):
            fails.append(f"episode {e} run {j}: restored {r.restored}, last complete checkpoint was "
                         f"{r.complete_before}")
        for step, row in r.rows.items():  # steps logged by any run equal the reference's
            if row != ref_rows.get(step):
                fails.append(f"episode {e} run {j}: step {step} row {row} != reference {ref_rows.get(step)}")
        if kind is None:
            if r.rc != 0:
                fails.append(f"episode {e}: the final run failed with rc {r.rc}")
            else:
                if sorted(r.rows) != list(range(1, setup.steps + 1)):
                    fails.append(f"episode {e}: metrics.jsonl has steps {sorted(r.rows)}")
                bad = compare_states(load_state(wd, setup.steps), ref_state)
                if bad:
                    fails.append(f"episode {e}: final state differs from the reference in {bad[:5]}")
        with lock:
            report["runs"] += 1
            if kind is not None:
                report["aimed"][kind] += 1
            if r.killed:
                report["kills"] += 1
                report["landed"].update(r.landed)
                report["partial_left"] += bool(r.partial_after)
            report["resumed_from"][str(r.restored)] += 1
            report["failures"] += fails
            report["log"].append(f"episode {e} run {j}: aimed {kind}, killed={r.killed} rc={r.rc} "
                                 f"{r.seconds:.0f} s restored={r.restored} (complete before: "
                                 f"{r.complete_before}) landed={r.landed} partial={r.partial_after}")
            log(report["log"][-1])
            _dump(setup, report)
        if final:
            break
        killed, j = killed + bool(r.killed), j + 1
        if setup.steps in r.complete_after:  # finished: no moment left to kill it in
            log(f"episode {e} run {j - 1} left the training finished: the workdir starts over")
            shutil.rmtree(wd, ignore_errors=True)
    with lock:
        report["episodes"].append({"workdir": wd, "runs": len(runs), "kills": sum(r.killed for r in runs)})


def campaign(setup: Setup, kills: int, kills_per_episode: int = 4, seed: int = 0, log=print,
             workers: int = 1, reference: str = "") -> dict:
    """The reference run (or `reference`, a finished one with its probe log), then episodes of
    `kills_per_episode` kills each on fresh workdirs (`workers` at a time), each finished by a
    run to completion and compared with the reference. Returns the report."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    os.makedirs(setup.out, exist_ok=True)
    runner = Runner(setup, random.Random(seed), log)
    if reference:
        ref_dir = reference
        ref = Run(0, None, events=read_events(os.path.join(reference, "probe.log")), rows=read_rows(reference))
        ref.seconds = ref.events[-1][0] - ref.events[0][0] if ref.events else 60.0
        runner.save_seen = {}
    else:
        ref_dir = os.path.join(setup.out, "reference")
        shutil.rmtree(ref_dir, ignore_errors=True)
        ref = runner.run(ref_dir, None, watch_saves=True, name="reference")
        assert ref.rc == 0, f"the uninterrupted run failed (rc {ref.rc}); see {setup.out}/run-reference.out"
        shutil.copyfile(os.path.join(setup.out, "probe-reference.log"), os.path.join(ref_dir, "probe.log"))
    runner.learn_durations(ref, ref_dir)
    ref_state = load_state(ref_dir, setup.steps)
    ref_rows = ref.rows
    assert sorted(ref_rows) == list(range(1, setup.steps + 1)), sorted(ref_rows)
    log(f"reference: {ref.seconds:.0f} s, durations {runner.durations}")

    report = {"kills": 0, "runs": 0 if reference else 1, "landed": Counter(), "aimed": Counter(),
              "episodes": [], "failures": [], "resumed_from": Counter(), "partial_left": 0,
              "durations": runner.durations, "reference_seconds": ref.seconds, "log": []}
    plan, left, e = [], kills, 0
    while left > 0:
        n = min(kills_per_episode, left)
        plan.append((e + 1, n, kills - left))
        left, e = left - n, e + 1
    lock = threading.Lock()

    def one(item):
        e, n, first = item
        r = Runner(setup, random.Random(seed * 1000 + e), log)
        r.durations = runner.durations
        _episode(setup, e, n, first, r, ref_rows, ref_state, report, lock, log)

    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        for f in [pool.submit(one, item) for item in plan]:
            f.result()
    report["landed"] = dict(report["landed"])
    report["aimed"] = dict(report["aimed"])
    report["resumed_from"] = dict(report["resumed_from"])
    report["done"] = True
    _dump(setup, report)
    return report


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kills", type=int, default=24)
    ap.add_argument("--per-episode", type=int, default=4)
    ap.add_argument("--out", default="/tmp/evla_kill_train")
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--save-every", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", default="", help="data_dir with the debug dataset (default: collect into --out)")
    ap.add_argument("--cache", default="", help="XLA compilation cache folder (default: in --out)")
    ap.add_argument("--workers", type=int, default=1, help="episodes run at the same time")
    ap.add_argument("--reference", default="", help="a finished reference workdir (with probe.log) to reuse")
    a = ap.parse_args(argv)
    setup = Setup(a.out, a.steps, a.save_every, data=a.data, cache=a.cache)
    rep = campaign(setup, a.kills, a.per_episode, a.seed, log=lambda s: print(s, flush=True),
                   workers=a.workers, reference=a.reference)
    print(json.dumps(rep, indent=1, default=str))
    return 1 if rep["failures"] else 0


if __name__ == "__main__":
    sys.exit(main())
