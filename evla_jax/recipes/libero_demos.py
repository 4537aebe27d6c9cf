"""Write scripted-expert demonstrations from the real LIBERO benchmark as an RLDS dataset in the
layout of OpenVLA-OFT's `modified_libero_rlds`, resumably.

  python -m evla_jax.recipes.libero_demos --suite=libero_spatial --out=DIR [--episodes_per_task=50]
      [--tasks=0,1] [--resolution=256] [--no_wrist] [--init=random|benchmark] [--seed=0]
      [--name=libero_spatial_no_noops] [--workers=1] [--max_attempts=3] [--keep_episodes]

Output: DIR/<name>/1.0.0/ (tfds, TFRecord shards) read by evla_jax.data.make_dataset exactly as a
downloaded copy: steps/observation/image and wrist_image (resolution px, rotated 180 degrees as
OFT's RLDS conversion does, JPEG), state (eef xyz, eef axis-angle, 2 finger joints), joint_state
(7), action (7: OSC_POSE deltas, gripper -1 open .. +1 close, LIBERO's raw convention),
language_instruction, reward / discount / is_first / is_last / is_terminal; no-op steps are
filtered as OFT does (evaluation/libero_expert.run_episode). Only successful episodes are kept.

Resume: every finished episode is saved atomically to DIR/<name>_episodes/ (an .npz, then the
index.json of finished and failed attempts, each written to a temporary file and os.replace'd);
a rerun with the same settings skips what is there and, once every task has its episodes,
assembles the tfds dataset in one atomic rename (evla_jax.data.write.EpisodeWriter). After that the
per-episode files are deleted (kept with --keep_episodes); index.json and init_states.npz (the
MuJoCo state each episode started from, for replay) stay.

--init=random (default) draws every layout from the task's own placement sampler, so the
benchmark's 50 fixed evaluation init states are not trained on; --init=benchmark uses them (tests).
This module drives the expert and writes files; the expert and the env glue live in
evla_jax/evaluation/libero_expert.py.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing as mp
import os
import shutil
import sys

if __name__ == "__main__":  # quiet start-up before TensorFlow / mujoco are imported
    from evla_jax import cli

    cli.quiet()

import numpy as np

VERSION = "1.0.0"
SETTINGS = ("suite", "resolution", "wrist", "init", "seed", "max_steps", "name")


def default_name(suite: str) -> str:
    return f"{suite}_no_noops"


def episode_seed(seed: int, task: int, slot: int, attempt: int) -> int:
    h = hashlib.sha256(f"libero_demos/{seed}/{task}/{slot}/{attempt}".encode()).digest()
    return int.from_bytes(h[:4], "little")


def _atomic_json(path: str, obj) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
    os.replace(tmp, path)


class WorkDir:
    """DIR/<name>_episodes/: index.json ({"settings", "attempts": {key: record}}) + one .npz per
    successful episode. Only the parent process writes the index."""

    def __init__(self, out: str, settings: dict, overwrite: bool = False):
        self.path = os.path.join(os.path.abspath(out), f"{settings['name']}_episodes")
        self.index_path = os.path.join(self.path, "index.json")
        if overwrite and os.path.lexists(self.path):
            from evla_jax import atomic

            # only a work folder of this writer (its index.json) is deleted, never a user's folder
            atomic.check_replace(self.path, True, lambda f: os.path.isfile(os.path.join(f, "index.json")),
                                 what="LIBERO demonstrations work folder", flag="--out/--name")
            shutil.rmtree(self.path)
        os.makedirs(self.path, exist_ok=True)
        self.settings = settings
        if os.path.isfile(self.index_path):
            with open(self.index_path) as f:
                idx = json.load(f)
            if idx.get("settings") != settings:
                diff = {k: (idx.get("settings", {}).get(k), settings.get(k)) for k in settings
                        if idx.get("settings", {}).get(k) != settings.get(k)}
                raise ValueError(f"{self.path} was started with other settings {diff} (was, now): rerun with "
                                 f"those, pass --overwrite to start again, or choose another --out/--name")
            self.attempts = idx["attempts"]
        else:
            self.attempts = {}
            self.save_index()

    def save_index(self) -> None:
        _atomic_json(self.index_path, {"settings": self.settings, "attempts": self.attempts})

    @staticmethod
    def key(task: int, slot: int, attempt: int) -> str:
        return f"t{task:02d}_s{slot:04d}_a{attempt:02d}"

    def episode_file(self, key: str) -> str:
        return os.path.join(self.path, f"{key}.npz")

    def record(self, key: str, rec: dict) -> None:
        self.attempts[key] = rec
        self.save_index()

    def finished(self, task: int) -> dict:
        """{slot: key} of the finished (saved: successful, or kept with keep_failures) episodes."""
        return {r["slot"]: k for k, r in self.attempts.items()
                if r["task"] == task and r.get("saved") and os.path.isfile(self.episode_file(k))}

    def next_attempt(self, task: int, slot: int) -> int:
        tried = [r["attempt"] for r in self.attempts.values() if r["task"] == task and r["slot"] == slot]
        return max(tried) + 1 if tried else 0


def save_episode(path: str, steps: dict, init_state) -> None:
    """One episode's arrays, atomically (temp file in the same folder, then os.replace)."""
    tmp = f"{path[:-4]}.tmp-{os.getpid()}.npz"
    np.savez_compressed(tmp, init_state=np.asarray(init_state), **steps)
    os.replace(tmp, path)


def load_episode(path: str) -> dict:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def _run_task(cfg: dict, task: int, jobs, emit) -> None:
    """Episodes (slot, attempt) of one task in one env; emit(record) after each (file saved first)."""
    from evla_jax.evaluation import libero_expert as E

    from libero.libero import benchmark

    measure = cfg.get("measure", False)  # the expert's success only: no cameras, nothing saved
    env = E.make_env(cfg["suite"], task, resolution=cfg["resolution"], cameras=not measure)
    inits = benchmark.get_benchmark_dict()[cfg["suite"]]().get_task_init_states(task)
    try:
        for slot, attempt in jobs:
            s = episode_seed(cfg["seed"], task, slot, attempt)
            if cfg["init"] == "benchmark":
                if slot >= len(inits):
                    raise ValueError(f"--init=benchmark: task {task} has {len(inits)} init states, "
                                     f"asked for slot {slot}; lower --episodes_per_task")
                init = np.asarray(inits[slot])
            else:
                init = E.sample_init_state(env, s)
            ep = E.run_episode(env, init, seed=s, max_steps=cfg["max_steps"], wrist=cfg["wrist"], record=not measure)
            key = WorkDir.key(task, slot, attempt)
            saved = (ep["success"] or cfg.get("keep_failures", False)) and not measure and ep["steps"] is not None
            if saved:
                save_episode(os.path.join(cfg["work"], f"{key}.npz"), ep["steps"], init)
            emit({"key": key, "task": task, "slot": slot, "attempt": attempt, "seed": s, "saved": bool(saved),
                  "success": ep["success"], "failure": ep["failure"], "length": ep["length"],
                  "noops": ep["noops"]})
    finally:
        env.close()


def _worker(cfg, jobs, results) -> None:
    try:
        while True:
            item = jobs.get()
            if item is None:
                break
            _run_task(cfg, item[0], item[1], results.put)
    except BaseException as e:  # noqa: BLE001 - reported to the parent, which raises it
        results.put({"error": f"{type(e).__name__}: {e}"})
    results.put({"done": True})


def generate(suite: str, out: str, episodes_per_task: int = 50, tasks=None, resolution: int = 256,
             wrist: bool = True, init: str = "random", seed: int = 0, name: str | None = None,
             max_steps: int | None = None, max_attempts: int = 3, workers: int = 1,
             overwrite: bool = False, keep_episodes: bool = False, progress: bool = True,
             keep_failures: bool = False) -> dict:
    """Generate (or resume) and assemble the dataset; returns {"path", "episodes", "per_task",
    "work"}. keep_failures=True keeps episodes that ended without success (tests, inspection)."""
    from evla_jax.evaluation import libero, libero_expert as E

    if suite not in E.SUITES:
        raise ValueError(f"--suite={suite}: the scripted expert covers {list(E.SUITES)}")
    if init not in ("random", "benchmark"):
        raise ValueError(f"--init={init}: use random (the task's placement sampler) or benchmark")
    if resolution < 8 or episodes_per_task < 1 or max_attempts < 1:
        raise ValueError(f"resolution={resolution} (>= 8), episodes_per_task={episodes_per_task} "
                         f"and max_attempts={max_attempts} (>= 1) are out of range")
    why = libero.available()
    if why:
        raise RuntimeError(f"LIBERO is not available: {why}")
    libero.check_gl()
    names, instructions, _ = libero.suite_tasks(suite)
    tasks = list(range(len(names))) if tasks is None else [int(t) for t in tasks]
    bad = [t for t in tasks if not 0 <= t < len(names)]
    if bad:
        raise ValueError(f"--tasks {bad}: {suite} has tasks 0..{len(names) - 1}")
    name = name or default_name(suite)
    settings = {"suite": suite, "resolution": int(resolution), "wrist": bool(wrist), "init": init,
                "seed": int(seed), "max_steps": int(max_steps or libero.MAX_STEPS[suite]), "name": name}
    final = os.path.join(os.path.abspath(out), name, VERSION)
    if os.path.exists(final) and not overwrite:
        raise FileExistsError(f"{final} exists already: pass --overwrite to rebuild it, or another --out/--name")
    work = WorkDir(out, settings, overwrite=overwrite)
    cfg = dict(settings, work=work.path, keep_failures=bool(keep_failures))

    def pending(t):
        have = work.finished(t)
        out_ = []
        for slot in range(episodes_per_task):
            a = work.next_attempt(t, slot)
            if slot not in have and a < max_attempts:
                out_.append((slot, a))
        return out_

    from tqdm.auto import tqdm

    total = episodes_per_task * len(tasks)
    done0 = sum(min(len(work.finished(t)), episodes_per_task) for t in tasks)
    bar = tqdm(total=total, initial=done0, unit="ep", disable=not progress, file=sys.stderr,
               desc=f"{suite} expert demos")
    fails = 0

    def take(rec):
        nonlocal fails
        work.record(rec.pop("key"), rec)
        if rec["saved"]:
            bar.update(1)
        else:
            fails += 1
        bar.set_postfix(failed=fails)

    # attempt rounds: a failed slot is retried with the next seed, up to max_attempts in all
    try:
        while True:
            todo = [(t, pending(t)) for t in tasks]
            todo = [(t, j) for t, j in todo if j]
            if not todo:
                break
            _run_all(cfg, todo, workers, take)
    finally:
        bar.close()
    per_task = {names[t]: len(work.finished(t)) for t in tasks}
    short = {k: v for k, v in per_task.items() if v < episodes_per_task}
    if short:
        raise RuntimeError(f"the expert failed {max_attempts} attempts on some episodes; successes per task "
                           f"{short} of {episodes_per_task}: rerun with a higher --max_attempts (finished "
                           f"episodes are kept in {work.path})")
    path = assemble(work, out, tasks, names, instructions, episodes_per_task, overwrite)
    init_states = {}
    for t in tasks:
        for slot, k in sorted(work.finished(t).items()):
            init_states[k] = load_episode(work.episode_file(k))["init_state"]
    np.savez_compressed(os.path.join(work.path, "init_states.npz"), **init_states)
    if not keep_episodes:
        for t in tasks:
            for k in work.finished(t).values():
                os.remove(work.episode_file(k))
    return {"path": path, "episodes": total, "per_task": per_task, "work": work.path}


def measure(suite: str, init_states: int = 5, tasks=None, seed: int = 0, workers: int = 1,
            max_steps: int | None = None, progress: bool = True) -> dict:
    """The expert's success per task on the benchmark's first `init_states` init states (the ones
    evaluation uses), without cameras: {"per_task": {name: {"success", "n", "failures"}}, "mean"}."""
    from tqdm.auto import tqdm

    from evla_jax.evaluation import libero

    why = libero.available()
    if why:
        raise RuntimeError(f"LIBERO is not available: {why}")
    names, _, _ = libero.suite_tasks(suite)
    tasks = list(range(len(names))) if tasks is None else [int(t) for t in tasks]
    cfg = {"suite": suite, "resolution": 64, "wrist": False, "init": "benchmark", "seed": seed,
           "max_steps": int(max_steps or libero.MAX_STEPS[suite]), "measure": True, "work": ""}
    per = {names[t]: {"success": 0, "n": 0, "failures": {}, "failed_init_states": [], "lengths": []} for t in tasks}
    bar = tqdm(total=init_states * len(tasks), unit="ep", disable=not progress, file=sys.stderr,
               desc=f"{suite} expert")

    def take(r):
        p = per[names[r["task"]]]
        p["n"] += 1
        p["success"] += int(r["success"])
        if r["success"]:
            p["lengths"].append(r["length"])
        else:
            p["failures"][r["failure"]] = p["failures"].get(r["failure"], 0) + 1
            p["failed_init_states"].append(r["slot"])
        bar.update(1)

    todo = [(t, [(i, 0) for i in range(init_states)]) for t in tasks]
    try:
        _run_all(cfg, todo, workers, take)
    finally:
        bar.close()
    for p in per.values():
        p["rate"] = p["success"] / max(p["n"], 1)
        p["mean_length"] = float(np.mean(p.pop("lengths"))) if p["success"] else None
    return {"suite": suite, "init_states": init_states, "max_steps": cfg["max_steps"], "per_task": per,
            "mean": float(np.mean([p["rate"] for p in per.values()]))}


def _run_all(cfg, todo, workers: int, take) -> None:
    """Run every (task, jobs) of `todo`: in this process with one worker, else in `workers` processes."""
    if workers <= 1:
        for t, j in todo:
            _run_task(cfg, t, j, take)
    else:
        _run_parallel(cfg, todo, workers, take)


def _run_parallel(cfg, todo, workers: int, take) -> None:
    ctx = mp.get_context("spawn")
    jobs, results = ctx.Queue(), ctx.Queue()
    for item in todo:
        jobs.put(item)
    n = min(workers, len(todo))
    for _ in range(n):
        jobs.put(None)
    procs = [ctx.Process(target=_worker, args=(cfg, jobs, results), daemon=True) for _ in range(n)]
    for p in procs:
        p.start()
    try:
        finished = 0
        while finished < n:
            r = results.get()
            if "error" in r:
                raise RuntimeError(f"a LIBERO expert worker failed: {r['error']}")
            if "done" in r:
                finished += 1
            else:
                take(r)
    finally:
        for p in procs:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()


def assemble(work: WorkDir, out: str, tasks, names, instructions, per_task: int, overwrite: bool) -> str:
    """The saved episodes -> DIR/<name>/1.0.0 (tasks in order, slots in order), atomically."""
    from evla_jax.data.write import EpisodeWriter

    s = work.settings
    desc = (f"{s['suite']} demonstrations of evla_jax's scripted expert (evaluation/libero_expert.py) "
            f"in LIBERO, in the layout of OpenVLA-OFT's modified_libero_rlds; not LIBERO's human demos")
    with EpisodeWriter(out, s["name"], s["resolution"], wrist=s["wrist"], version=VERSION, overwrite=overwrite,
                       description=desc) as w:
        for t in tasks:
            for slot, k in sorted(work.finished(t).items())[:per_task]:
                ep = load_episode(work.episode_file(k))
                steps = {key: ep[key] for key in ("image", "wrist_image", "state", "joint_state", "action")
                         if key in ep}
                steps["language_instruction"] = instructions[t]
                w.add_episode(steps, file_path=f"{names[t]}_demo.hdf5/demo_{slot}")
    return w.final_path


def _append_report(path: str, res: dict, argv) -> None:
    import datetime
    import platform

    entry = dict(res, date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                 command="python -m evla_jax.recipes.libero_demos " + " ".join(argv),
                 machine=f"{platform.node()} ({os.cpu_count()} cpus, {platform.processor() or platform.machine()})")
    old = []
    if os.path.isfile(path):
        with open(path) as f:
            old = json.load(f)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    _atomic_json(path, old + [entry])


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    ap = argparse.ArgumentParser(prog="python -m evla_jax.recipes.libero_demos", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="libero_spatial")
    ap.add_argument("--out", default="", help="data_dir: the dataset lands in OUT/<name>/1.0.0")
    ap.add_argument("--episodes_per_task", type=int, default=50)
    ap.add_argument("--tasks", default="", help="comma-separated task indices (default: all)")
    ap.add_argument("--resolution", type=int, default=256, help="camera size (OFT: 256; small for tests)")
    ap.add_argument("--no_wrist", action="store_true", help="leave the wrist camera out")
    ap.add_argument("--init", default="random", choices=["random", "benchmark"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--name", default=None, help="dataset name (default <suite>_no_noops)")
    ap.add_argument("--max_steps", type=int, default=0, help="expert step limit (default: the suite's eval limit)")
    ap.add_argument("--max_attempts", type=int, default=3, help="tries per episode slot (new layout each)")
    ap.add_argument("--workers", type=int, default=1, help="processes, one LIBERO env each")
    ap.add_argument("--overwrite", action="store_true", help="start again / replace a finished dataset")
    ap.add_argument("--keep_episodes", action="store_true", help="keep the per-episode .npz files")
    ap.add_argument("--keep_failures", action="store_true", help="keep unsuccessful episodes too (tests)")
    ap.add_argument("--measure", type=int, default=0, metavar="N",
                    help="write nothing: the expert's success per task on the first N benchmark init states")
    ap.add_argument("--report", default="", help="with --measure: append the result to this JSON list")
    ap.add_argument("--no_progress", action="store_true")
    a = ap.parse_args(argv)
    tasks = [int(t) for t in a.tasks.split(",") if t.strip()] or None
    if a.measure:
        res = measure(a.suite, a.measure, tasks, a.seed, a.workers, a.max_steps or None, not a.no_progress)
        for name, p in res["per_task"].items():
            print(f"{p['success']:3d}/{p['n']:<3d} {p['rate']:6.1%}  len {p['mean_length'] or 0:5.1f}  "
                  f"{p['failures'] or ''} {p['failed_init_states'] or ''}  {name}")
        print(f"mean {res['mean']:.1%} over {len(res['per_task'])} tasks")
        if a.report:
            _append_report(a.report, res, argv)
        return 0
    if not a.out:
        ap.error("--out=DIR is required (or --measure=N)")
    res = generate(a.suite, a.out, a.episodes_per_task, tasks, a.resolution, not a.no_wrist, a.init, a.seed,
                   a.name, a.max_steps or None, a.max_attempts, a.workers, a.overwrite, a.keep_episodes,
                   not a.no_progress, a.keep_failures)
    print(json.dumps({k: res[k] for k in ("path", "episodes", "per_task")}, indent=1))
    print(f"train: python train.py --config=configs/libero.py:scripted --config.data.data_dir={os.path.abspath(a.out)}")
    return 0


if __name__ == "__main__":
    cli.run(main, "libero_demos")
