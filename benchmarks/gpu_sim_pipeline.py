"""The whole sim story in one device call, every stage under a time budget (issue 8):

  a collect  the scripted expert on the in-distribution suite into memory (sim.cpu_env: MuJoCo C
             physics on every core, JAX rendering on the accelerator), in rounds of --collect_envs
             episodes per task (default: the sweep's batch size, so the env programs compiled here
             serve the sweep), more rounds while they fit in --collect_s;
  b train    configs/sim.py:<variant> (gpu: the `small` model, lora_rank 0, from scratch) with
             data.source=memory and a cosine schedule over --train_steps planned steps; if
             --train_s runs out first, SIGTERM makes the trainer save and stop (its own handling);
  c sweep    the six ensemblers on the in-distribution suite (evaluation.sweep.run_rounds, backend
             --sweep_backend): every cell side by side in one batch of 6 x --sweep_per_cell envs,
             one task at a time, rounds on new seeds while the next round fits in the time left
             (what training did not use goes to the sweep);
  d bench    benchmarks/eval.py and benchmarks/sim.py, each a subprocess under --eval_s / --sim_s.

  bash benchmarks/gpu_run.sh pipeline                   # the GPU call (one H100; writes to $OUT)
  python benchmarks/gpu_sim_pipeline.py --platform cpu --variant debug --tasks open_drawer,close_drawer \
      --collect_envs 2 --collect_episodes 2 --train_steps 4 --sweep_per_cell 1 --sweep_max_steps 10 \
      --sweep_max_rounds 2 --out /tmp/pipe_out --work /tmp/pipe_work     # CPU rehearsal, tiny

Stages a-c run in one child process (the episodes live in its memory; TensorFlow is blocked there,
as it is absent from the GPU image), d in others, so no two JAX processes hold the accelerator at
once; this parent never imports JAX. It keeps the call under --total_s and writes at most 8 files
to --out: summary.json (after every stage: wall time, compiles, results), sweep_episodes.json
(every episode), sweep_results.md (Wilson table), eval.json, sim.json, pipeline.log (every
child's full output). A short final table is printed last.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from evla_jax.actions.names import PAPER_NAMES as ENSEMBLERS  # noqa: E402  paper Table IV


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="folder for the (at most 8) result files")
    p.add_argument("--work", default="/tmp/evla_sim_pipeline", help="scratch: checkpoints, full reports")
    p.add_argument("--platform", choices=["gpu", "cpu"], default="gpu")
    p.add_argument("--variant", default=None, help="configs/sim.py variant (default: gpu on gpu, debug on cpu)")
    p.add_argument("--tasks", default="", help="in-distribution task names (default: all 12)")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--total_s", type=float, default=530, help="the whole call, final table included")
    p.add_argument("--collect_s", type=float, default=55, help="rounds while they fit (the first always runs)")
    p.add_argument("--collect_envs", type=int, default=0,
                   help="expert episodes per task per round (0: the sweep's batch, 6 x --sweep_per_cell, so "
                        "the env programs compiled for collection serve the sweep)")
    p.add_argument("--collect_episodes", type=int, default=600, help="at most this many per task")
    p.add_argument("--train_s", type=float, default=150, help="build + compile + steps")
    p.add_argument("--train_steps", type=int, default=2000, help="the planned steps (the cosine's length)")
    p.add_argument("--batch_size", type=int, default=0, help="0: the config's")
    p.add_argument("--log_every", type=int, default=25)
    p.add_argument("--sweep_s", type=float, default=0, help="0: until the time left for stages a-c")
    p.add_argument("--sweep_min_s", type=float, default=100, help="kept for the sweep when training")
    p.add_argument("--sweep_per_cell", type=int, default=50, help="episodes per (ensembler, task) per round")
    p.add_argument("--sweep_max_rounds", type=int, default=4)
    p.add_argument("--sweep_backend", choices=["cpu", "mjx"], default="cpu",
                   help="cpu: MuJoCo C envs, policy + renderer on the device, one compile per sweep; "
                        "mjx: one jitted scan, one compile per task")
    p.add_argument("--sweep_max_steps", type=int, default=0, help="cap episode lengths (0: the tasks')")
    p.add_argument("--eval_s", type=float, default=75)
    p.add_argument("--eval_args", default=None, help="benchmarks/eval.py arguments (default per platform)")
    p.add_argument("--sim_s", type=float, default=50)
    p.add_argument("--sim_args", default=None, help="benchmarks/sim.py arguments (default per platform)")
    p.add_argument("--stages", default="collect,train,sweep,eval,sim")
    p.add_argument("--inner", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--inner_budget_s", type=float, default=0, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    a.variant = a.variant or ("gpu" if a.platform == "gpu" else "debug")
    gpu = a.platform == "gpu"
    if a.eval_args is None:
        # the CPU-env backend: one compile per N; the MJX scan's compile is several times longer
        a.eval_args = ("--size small --num_envs 64 256 1024 --ensemblers ar --backend cpu" if gpu else
                       "--size debug --num_envs 2 4 --ensemblers ar --max_steps 5")
    if a.sim_args is None:
        a.sim_args = "--n 1024 --c_n 64" if gpu else "--n 1 --c_n 1 --steps 3 --skip_mjx"
    a.collect_envs = a.collect_envs or len(ENSEMBLERS) * a.sweep_per_cell
    for k in ("collect_envs", "collect_episodes", "train_steps", "sweep_per_cell", "sweep_max_rounds"):
        if getattr(a, k) < 1:
            p.error(f"--{k}={getattr(a, k)}: must be >= 1")
    unknown = set(a.stages.split(",")) - {"collect", "train", "sweep", "eval", "sim"}
    if unknown:
        p.error(f"--stages: unknown {sorted(unknown)}")
    return a


# ------------------------------------------------------------------------------ shared helpers
def write_json(path: str, obj) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, default=str)
    os.replace(tmp, path)


def read_json(path: str, default=None):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return default


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


# ------------------------------------------------------------------------------ parent
def run_child(cmd: list[str], timeout: float, logf, name: str, tail: int = 8) -> dict:
    """Run `cmd` (its own process group) for at most `timeout` s; its output goes to the log file,
    its last lines to our stdout. Returns {"rc", "wall_s", "timed_out"}."""
    t0 = time.monotonic()
    logf.write(f"\n===== {name}: {' '.join(cmd)} (timeout {timeout:.0f}s)\n")
    logf.flush()
    if timeout < 5:
        log(f"{name}: skipped, {timeout:.0f}s left")
        return {"rc": None, "wall_s": 0.0, "timed_out": False, "skipped": True}
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            bufsize=1, start_new_session=True)
    last = collections.deque(maxlen=tail)

    def pump():
        for line in proc.stdout:
            logf.write(line)
            last.append(line.rstrip("\n")[:200])
        logf.flush()

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    timed_out = False
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        timed_out = True
        os.killpg(proc.pid, signal.SIGTERM)  # the child's own group, started above
        try:
            proc.wait(timeout=8)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    reader.join(timeout=5)
    wall = time.monotonic() - t0
    print(f"--- {name}: rc={proc.returncode} {'TIMED OUT ' if timed_out else ''}{wall:.1f}s; last lines:")
    for line in last:
        print("  " + line)
    sys.stdout.flush()
    return {"rc": proc.returncode, "wall_s": round(wall, 1), "timed_out": timed_out}


def parent(a) -> None:
    t0 = time.monotonic()
    os.makedirs(a.out, exist_ok=True)
    left = lambda: a.total_s - (time.monotonic() - t0) - 8  # noqa: E731  (8 s for the final table)
    stages = a.stages.split(",")
    summary_path = os.path.join(a.out, "summary.json")
    runs = {}
    with open(os.path.join(a.out, "pipeline.log"), "a") as logf:
        inner = [s for s in ("collect", "train", "sweep") if s in stages]
        if inner:  # everything but the benchmarks' budgets; the sweep takes what training leaves
            timeout = left() - (a.eval_s if "eval" in stages else 0) - (a.sim_s if "sim" in stages else 0)
            argv = [sys.executable, os.path.abspath(__file__), "--inner", f"--inner_budget_s={timeout - 10:.0f}"]
            runs["collect+train+sweep"] = run_child(argv + sys.argv[1:], timeout, logf, "stages a-c")
        py = [sys.executable]
        if "eval" in stages:
            cmd = py + ["benchmarks/eval.py", "--platform", a.platform, "--out", os.path.join(a.out, "eval.json")]
            runs["eval"] = run_child(cmd + shlex.split(a.eval_args),
                                     min(a.eval_s, left() - (a.sim_s * 0.5 if "sim" in stages else 0)), logf, "eval.py")
        if "sim" in stages:
            cmd = py + ["benchmarks/sim.py", "--platform", a.platform, "--out", os.path.join(a.out, "sim.json")]
            runs["sim"] = run_child(cmd + shlex.split(a.sim_args), min(a.sim_s, left()), logf, "sim.py")
    summary = read_json(summary_path, {})
    summary["children"] = runs
    summary["call_wall_s"] = round(time.monotonic() - t0, 1)
    write_json(summary_path, summary)
    final_table(a, summary)


def final_table(a, s: dict) -> None:
    st = s.get("stages", {})
    print("\n========== gpu_sim_pipeline: final ==========")
    print(f"device {s.get('device', '?')}  jax {s.get('jax', '?')}  call {s.get('call_wall_s')} s of {a.total_s:.0f}")
    print(f"{'stage':8s} {'wall_s':>7s} {'budget':>6s} {'compiles':>8s} {'compile_s':>9s}  result")
    for name in ("collect", "train", "sweep"):
        r = st.get(name)
        if r:
            print(f"{name:8s} {r['wall_s']:7.1f} {r['budget_s']:6.0f} {r['compiles']:8d} {r['compile_s']:9.1f}  {r.get('note', '')}")
    for name, r in s.get("children", {}).items():
        print(f"{'[' + name + ']':24s} rc={r.get('rc')} {r.get('wall_s')} s{' TIMED OUT' if r.get('timed_out') else ''}")
    sw = st.get("sweep", {})
    if sw.get("per_cell"):
        print(f"\nsweep, in_distribution: success % [95% Wilson] (episodes); {sw.get('rounds_done')} round(s) x "
              f"{sw.get('per_cell_round')} episodes per (ensembler, task), {sw.get('tasks_done')} tasks")
        for cell, r in sw["per_cell"].items():
            lo, hi = r["ci95"]
            print(f"  {cell:14s} {100 * r['rate']:5.1f} [{100 * lo:5.1f}, {100 * hi:5.1f}]  (n={r['episodes']})")
        best = sw.get("per_task_best")
        if best:
            print("  per task, best cell: " + ", ".join(f"{t} {c} {100 * v:.0f}%" for t, (c, v) in best.items()))
    ev = (read_json(os.path.join(a.out, "eval.json"), []) or [{}])[-1]
    if ev.get("rows"):
        print(f"\neval.py ({ev.get('card')}, policy {ev.get('policy')}):")
        for r in ev["rows"]:
            print(f"  {r['ensembler']:6s} N={r['num_envs']:5d} {r['backend']} T={r['steps']} first {r['first_s']}s "
                  f"run {r['run_s']}s  {r['episodes_per_min']} ep/min  {r['env_steps_per_s']} env-steps/s")
    sim = (read_json(os.path.join(a.out, "sim.json"), []) or [{}])[-1]
    if sim.get("rows"):
        print(f"\nsim.py ({sim.get('device')}):")
        for r in sim["rows"]:
            print(f"  {r['backend']:16s} N={r['n']:5d} image {r['image_size']:3d}  {r['env_steps_per_s']:10.1f} env-steps/s"
                  f"{'  compile ' + str(round(r['first_call_s'], 1)) + 's' if 'first_call_s' in r else ''}")
    print("\nfiles: " + ", ".join(f"{f} ({os.path.getsize(os.path.join(a.out, f)) // 1024} KiB)"
                                  for f in sorted(os.listdir(a.out))))


# ------------------------------------------------------------------------------ child: stages a-c
class CompileLog:
    """Backend compiles (name, seconds) per stage, from jax.monitoring's compile events."""

    EVENT = "/jax/core/compile/backend_compile_duration"

    def __init__(self):
        self.stage, self.by = "setup", collections.defaultdict(list)

    def __call__(self, event, duration, **kw):
        if event == self.EVENT:
            self.by[self.stage].append((str(kw.get("fun_name", "?")), float(duration)))


class BudgetStop:
    """From `seconds` on, SIGTERM this process every 2 s until the block ends: the trainer's own
    SIGTERM handler (training/console.py) then saves a checkpoint after the current step and stops. Signals that land
    outside the trainer (before it starts, after it returns) only count here."""

    def __init__(self, seconds: float):
        self.seconds, self.sent, self.caught = max(0.0, seconds), 0, 0
        self._done = threading.Event()

    def _run(self):
        if self._done.wait(self.seconds):
            return
        while not self._done.is_set():
            self.sent += 1
            os.kill(os.getpid(), signal.SIGTERM)
            self._done.wait(2.0)

    def _handle(self, signum, frame):
        self.caught += 1

    def __enter__(self):
        self._old = signal.signal(signal.SIGTERM, self._handle)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._done.set()
        self._thread.join()
        time.sleep(0.05)  # a signal still pending runs our handler, not the default one
        signal.signal(signal.SIGTERM, self._old)


def inner(a) -> None:
    for mod in ("tensorflow", "tensorflow_datasets"):  # absent on the GPU image: fail here alike
        sys.modules[mod] = None
    import jax
    from absl import logging as absl_logging

    absl_logging.set_verbosity(absl_logging.WARNING)  # Orbax logs every file operation at INFO
    comp = CompileLog()
    jax.monitoring.register_event_duration_secs_listener(comp)
    import numpy as np

    from configs.sim import get_config
    from evla_jax.evaluation import policy as eval_policy, report, sweep
    from evla_jax.recipes import pipeline
    from evla_jax.training import trainer

    os.makedirs(a.work, exist_ok=True)
    t_inner = time.monotonic()
    left = lambda: (a.inner_budget_s or 1e9) - (time.monotonic() - t_inner)  # noqa: E731  (the parent's kill)
    dev = jax.devices()[0]
    summary = {"device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}", "jax": jax.__version__,
               "cpus": os.cpu_count(), "date": time.strftime("%Y-%m-%d %H:%M:%S"), "args": vars(a), "stages": {}}
    summary_path = os.path.join(a.out, "summary.json")
    stages = a.stages.split(",")
    tasks = [t for t in a.tasks.split(",") if t]

    def finish(name, t0, budget, **info):
        c = comp.by[name]
        by_name = collections.defaultdict(lambda: [0, 0.0])
        for n, d in c:
            by_name[n][0] += 1
            by_name[n][1] = round(by_name[n][1] + d, 2)
        top = dict(sorted(by_name.items(), key=lambda kv: -kv[1][1])[:8])
        summary["stages"][name] = dict(wall_s=round(time.monotonic() - t0, 1), budget_s=budget, compiles=len(c),
                                       compile_s=round(sum(d for _, d in c), 1), top_compiles=top, **info)
        write_json(summary_path, summary)
        r = summary["stages"][name]
        log(f"stage {name}: {r['wall_s']}s of {budget:.0f}s, {r['compiles']} compiles ({r['compile_s']}s) {info.get('note', '')}")

    config = get_config(a.variant)
    config.workdir = os.path.join(a.work, "run")
    config.data.source, config.eval.enabled, config.seed = "memory", False, a.seed
    mcfg = trainer.model_config_from(config)
    config.collect.image_size, config.collect.episodes = mcfg.image_size, a.collect_episodes
    config.collect.tasks = ",".join(tasks)
    if "collect" in stages:
        comp.stage, t0 = "collect", time.monotonic()
        ds, rep = pipeline.collect_to_memory(config, log, budget_s=a.collect_s, num_envs=a.collect_envs,
                                             nthread=os.cpu_count(), progress=False)
        tried = sum(r["episodes"] for r in rep["tasks"].values())
        gib = ds.num_steps * ds.image_size ** 2 * 3 / 2 ** 30
        finish("collect", t0, a.collect_s, episodes=ds.num_episodes, tried=tried, frames=ds.num_steps,
               gib=round(gib, 2), rounds=rep["rounds"], image_size=ds.image_size, per_task=rep["tasks"],
               note=f"{ds.num_episodes} expert episodes ({len(rep['tasks'])} tasks x {rep['rounds']} rounds of "
                    f"{min(a.collect_envs, a.collect_episodes)}, {100 * ds.num_episodes / max(tried, 1):.1f}% "
                    f"succeeded), {ds.num_steps} frames, {gib:.2f} GiB at {ds.image_size} px")
    if "train" in stages:
        if "collect" not in stages:
            raise SystemExit("--stages: train needs collect (the episodes live in this process only)")
        comp.stage, t0 = "train", time.monotonic()
        budget = min(a.train_s, left() - (a.sweep_min_s if "sweep" in stages else 0))
        shutil.rmtree(config.workdir, ignore_errors=True)  # from scratch, never a resume
        steps = a.train_steps
        config.train.steps = config.optim.total_steps = config.train.save_every = steps
        config.optim.warmup_steps = min(int(config.optim.warmup_steps), steps // 10)
        config.train.log_every = min(a.log_every, steps)
        config.train.batch_size = a.batch_size or config.train.batch_size
        config.data.shuffle_buffer = max(int(config.data.shuffle_buffer), ds.num_steps)  # all in RAM anyway
        with BudgetStop(budget - (time.monotonic() - t0)) as stop:
            out = pipeline.train_from_config(config, log=log, memory={ds.name: ds}, progress=False)
        hist = out["train"]["history"]
        done = int(out["train"]["state"].step)
        bs = int(config.train.batch_size)
        sps = float(np.median([h["samples_per_s"] for h in hist[1:]] or [h["samples_per_s"] for h in hist])) / bs
        every = max(1, len(hist) // 10)
        for h in [h for i, h in enumerate(hist) if i % every == 0 or i == len(hist) - 1]:
            log(f"  step {h['step']:6d} loss {h['loss']:.3f} ce {h['ce']:.3f} l1 {h['l1']:.4f} "
                f"acc {h['token_accuracy']:.3f} {h['samples_per_s']:.0f} samples/s")
        first, last = hist[0], hist[-1]
        params = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(out["train"]["state"].trainable))
        finish("train", t0, budget, steps_planned=steps, steps_done=done, budget_stop=stop.sent > 0,
               batch_size=bs, steps_per_s=round(sps, 2), model=mcfg.name, trainable_params_m=round(params / 1e6, 2),
               history=hist[:: max(1, len(hist) // 200)],
               note=f"{done}/{steps} steps at batch {bs} ({sps:.1f} steps/s after warm-up"
                    f"{', stopped by the budget' if stop.sent else ''}); loss {first['loss']:.3f} -> "
                    f"{last['loss']:.3f}, ce {last['ce']:.3f}, l1 {last['l1']:.4f}, token acc {last['token_accuracy']:.3f}")
    if "sweep" in stages:
        comp.stage, t0 = "sweep", time.monotonic()
        budget = min(a.sweep_s or 1e9, left() - 15)  # 15 s: the reports
        policy = eval_policy.load_policy(config.workdir)
        cells = sweep.make_cells(list(ENSEMBLERS))
        res = sweep.run_rounds(policy, "in_distribution", cells, a.sweep_per_cell, max_rounds=a.sweep_max_rounds,
                               budget_s=budget - (time.monotonic() - t0), seed=a.seed, backend=a.sweep_backend,
                               max_steps=a.sweep_max_steps or None, tasks=tasks or None, log=log)
        res.meta.update(checkpoint=config.workdir, command=" ".join(["benchmarks/gpu_sim_pipeline.py"] + sys.argv[1:]))
        run_dir = report.write_report(os.path.join(a.work, "reports"), res, name="sweep")
        shutil.copyfile(os.path.join(run_dir, "results.md"), os.path.join(a.out, "sweep_results.md"))
        dst = os.path.join(a.out, "sweep_episodes.json")
        shutil.copyfile(os.path.join(run_dir, "episodes.json"), dst)
        if os.path.getsize(dst) > 15 * 2 ** 20:  # the call returns files of <= 16 MiB
            with open(dst) as f:
                doc = json.load(f)
            with open(dst, "w") as f:
                json.dump(doc, f, separators=(",", ":"))
        print(report.markdown(res.records), flush=True)
        recs = res.records
        per_task = report.summarize(recs, ("task", "cell"))
        best = {}
        for key, r in per_task.items():
            t, c = key.split("/")
            if t not in best or r["rate"] > best[t][1]:
                best[t] = (c, r["rate"])
        m = res.meta
        epm = 60 * len(recs) / max(m["seconds"], 1e-9)
        finish("sweep", t0, budget, per_cell=report.summarize(recs, ("cell",)), per_task_best=best,
               rounds_done=m["rounds"], complete_rounds=m["complete_rounds"], tasks_done=len(m["tasks_done"]),
               per_cell_round=m["per_cell_round"], num_envs=m["num_envs"], round_s=m["round_s"],
               backend=m["backend"], episodes=len(recs), episodes_per_min=round(epm, 1),
               horizon_counts={k: v.tolist() for k, v in res.horizons.items()},
               note=f"{m['rounds']} round(s) x {m['per_cell_round']} episodes per (ensembler, task) x "
                    f"{len(m['tasks_done'])} tasks = {len(recs) // len(cells)} per ensembler; {m['backend']} "
                    f"backend, {m['num_envs']} envs per batch, {epm:.0f} episodes/min")
    summary["tensorflow_imported"] = any(k.startswith("tensorflow") and m is not None for k, m in sys.modules.items())
    write_json(summary_path, summary)


def main(argv=None):
    a = parse_args(argv)
    if a.inner:
        inner(a)
    else:
        parent(a)


if __name__ == "__main__":
    main()
