"""The fidelity of the MJX physics cuts (issue 41), checked on their MuJoCo C twin on the CPU.

benchmarks/gpu_sim_profile.py times the physics variants on the GPU (solver iterations, line-search
iterations, substeps, contact pairs; sim/model.py physics_model builds them); this script asks
whether a variant still simulates the same world, with the same model options on MuJoCo C
(sim/cpu_env.py CpuEnv(physics=...)), no rendering. For every variant and every task of every suite:

  success  the scripted expert's success, closed loop under the variant, E episodes per task
  drift    the base physics' episodes (same seeds) with the base run's expert ACTIONS replayed open
           loop under the variant: max |eef xyz difference| (proprio[:3]) over each episode (the
           states it visits, reset to its last step), per task the max and the median over episodes.
           Base against itself must be exactly 0 (the replay reproduces the trajectory).
  replay   the success of those replayed episodes (open loop: the variant does not get to correct)
  ms       MuJoCo C physics per control step per env on this CPU (median; informative only)

Episode e of task i (its index among every task of every suite, so a --tasks subset keeps its
seeds) runs on collect.batch_key(seed, i, 0) split as collect.run_batch does.

  python benchmarks/physics_fidelity.py                       # the defaults: 5 variants, 4 episodes
  python benchmarks/physics_fidelity.py --quick --variants base: it4:iterations=4 --out /tmp/f.json
  python benchmarks/physics_fidelity.py --tasks real/pick_block_left --episodes 2

Variants are "name:key=value,..." (gpu_sim_profile.py's syntax, its parser). Measures only; asserts
nothing; writes one JSON record (date, command, machine, mujoco version) atomically to --out.
It must not render, train or touch MJX.
"""

from __future__ import annotations

import argparse
import datetime
import os
import sys
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

from benchmarks.gpu_sim_profile import VARIANTS, _variant  # noqa: E402  (stdlib-only at import)

OUT = os.path.join(ROOT, "benchmarks", "results", "physics_fidelity_cpu.json")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--variants", nargs="+", default=list(VARIANTS),
                   help='"name:key=value,..." (the first is the reference; "base:" is the scene as built)')
    p.add_argument("--episodes", type=int, default=4, help="episodes per task (one batch of CpuEnv)")
    p.add_argument("--tasks", nargs="+", default=None, help='"suite/name" (default: every task of every suite)')
    p.add_argument("--quick", action="store_true", help="2 tasks (one with static distractors), 1 episode")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=OUT)
    a = p.parse_args(argv)
    if a.episodes < 1:
        p.error(f"--episodes {a.episodes}: need >= 1")
    a.variants = [_variant(v) for v in a.variants]
    names = [n for n, _ in a.variants]
    if len(set(names)) != len(names) or not all(names):
        p.error(f"variant names {names}: need distinct, non-empty names (\"name:key=value,...\")")
    if a.variants[0][1]:
        p.error(f"the first variant ({names[0]}) is the reference: make it the base physics (\"base:\")")
    if a.quick:
        a.episodes = 1
        a.tasks = a.tasks or ["real/pick_block_left", "static_distractors/pick_block_left"]
    return a


def _all_tasks():
    from evla_jax.sim import tasks

    return [t for s in tasks.SUITES for t in tasks.suite(s)]


def run_episodes(task, index, physics, episodes, seed, actions=None):
    """One batch of `episodes` expert episodes of `task` under `physics`: closed loop (actions None)
    or the given actions [T, N, 7] replayed open loop. Returns eef [T+1, N, 3], actions [T, N, 7],
    length [N] (control steps until done), success [N], physics ms per step per env [T]."""
    import jax

    from evla_jax.sim import collect, cpu_env

    n = episodes
    env = cpu_env.CpuEnv(task, n, render=False, nthread=1, physics=physics)
    k_reset, k_exp = jax.random.split(collect.batch_key(seed, index, 0))
    obs = env.reset(jax.random.split(k_reset, n))
    env.expert_init(jax.random.split(k_exp, n))
    eef, acts, ms = [obs["proprio"][:, :3].astype(np.float64)], [], []
    length, alive = np.zeros(n, int), np.ones(n, bool)
    steps = task.max_steps if actions is None else len(actions)
    for t in range(steps):
        a = env.expert_action() if actions is None else actions[t]
        obs, done, _ = env.step(a)
        acts.append(np.asarray(a))
        eef.append(obs["proprio"][:, :3].astype(np.float64))
        ms.append(env.physics_s / n * 1e3)
        length += alive
        alive = ~done
        if actions is None and done.all():
            break
    succ = env.success.copy()
    env.close()
    return np.stack(eef), np.stack(acts), length, succ, np.array(ms)


def drift(ref_eef, eef, length):
    """Per episode: max |eef difference| (m) over the states of the reference episode (0..length)."""
    return np.array([np.abs(ref_eef[:L + 1, i] - eef[:L + 1, i]).max() for i, L in enumerate(length)])


def measure(a):
    from evla_jax.sim import tasks as sim_tasks

    every = _all_tasks()
    names = [f"{t.suite}/{t.name}" for t in every]
    todo = a.tasks or names
    bad = [t for t in todo if t not in names]
    if bad:
        raise ValueError(f"tasks {bad}: use suite/name, e.g. {names[:3]} (every task: sim.tasks.SUITES)")
    rows = []
    for name in todo:
        i = names.index(name)
        task = sim_tasks.get_task(name)
        ref = None
        for vname, opts in a.variants:
            t0 = time.perf_counter()
            eef, acts, length, succ, ms = run_episodes(task, i, opts, a.episodes, a.seed)
            if ref is None:  # the reference (base) run: its actions are what every variant replays
                ref = dict(eef=eef, acts=acts, length=length)
            r_eef, _, _, r_succ, _ = run_episodes(task, i, opts, a.episodes, a.seed, actions=ref["acts"])
            d = drift(ref["eef"], r_eef, ref["length"])
            rows.append(dict(task=name, suite=task.suite, variant=vname, physics=dict(opts),
                             episodes=a.episodes, success=float(succ.mean()), success_per_episode=succ.tolist(),
                             steps_mean=float(length.mean()), replay_success=float(r_succ.mean()),
                             drift_max_mm=float(d.max() * 1e3), drift_median_mm=float(np.median(d) * 1e3),
                             drift_per_episode_mm=(d * 1e3).tolist(), physics_ms_per_step=float(np.median(ms)),
                             seconds=time.perf_counter() - t0))
            r = rows[-1]
            print(f"  {name:42s} {vname:8s} success {r['success']:.2f} replay {r['replay_success']:.2f} "
                  f"drift max {r['drift_max_mm']:8.3f} mm  {r['physics_ms_per_step']:.2f} ms/step  "
                  f"{r['seconds']:.1f}s", flush=True)
    return rows


def summarize(rows, variants):
    out = []
    for vname, opts in variants:
        vr = [r for r in rows if r["variant"] == vname]
        per_suite = {}
        for r in vr:
            per_suite.setdefault(r["suite"], []).append(r["success"])
        out.append(dict(variant=vname, physics=dict(opts), tasks=len(vr),
                        min_success=min(r["success"] for r in vr),
                        mean_success=float(np.mean([r["success"] for r in vr])),
                        suite_success={s: float(np.mean(v)) for s, v in per_suite.items()},
                        failed_tasks=[r["task"] for r in vr if r["success"] < 1.0],
                        replay_mean_success=float(np.mean([r["replay_success"] for r in vr])),
                        drift_max_mm=max(r["drift_max_mm"] for r in vr),
                        drift_median_mm=float(np.median([r["drift_median_mm"] for r in vr])),
                        physics_ms_per_step=float(np.median([r["physics_ms_per_step"] for r in vr]))))
    return out


def table(summary) -> str:
    lines = [f"{'variant':8s} {'physics':52s} {'success min/mean':>16s} {'replay':>6s} {'drift max':>10s} "
             f"{'drift med':>10s} {'ms/step':>7s}  failed tasks"]
    for s in summary:
        opts = ",".join(f"{k}={v}" for k, v in s["physics"].items()) or "(as built)"
        failed = ", ".join(s["failed_tasks"]) or "-"
        lines.append(f"{s['variant']:8s} {opts:52s} {s['min_success']:7.2f}/{s['mean_success']:.3f}   "
                     f"{s['replay_mean_success']:6.3f} {s['drift_max_mm']:7.3f} mm {s['drift_median_mm']:7.3f} mm "
                     f"{s['physics_ms_per_step']:7.3f}  {failed}")
    return "\n".join(lines)


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine()


def main(argv=None):
    a = parse_args(argv)
    import mujoco

    from evla_jax import atomic

    t0 = time.perf_counter()
    rows = measure(a)
    summary = summarize(rows, a.variants)
    print(table(summary))
    args = sys.argv[1:] if argv is None else list(argv)
    rec = dict(date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
               command=" ".join(["python benchmarks/physics_fidelity.py"] + args),
               machine=f"{_cpu_model()}, {os.cpu_count()} cores (MuJoCo C, 1 thread, no rendering)",
               mujoco=mujoco.__version__, episodes=a.episodes, seed=a.seed, quick=a.quick,
               variants={n: dict(o) for n, o in a.variants}, seconds=time.perf_counter() - t0,
               summary=summary, rows=rows)
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    atomic.write_json_atomic(a.out, rec)
    print(f"wrote {a.out}")
    return rec


if __name__ == "__main__":
    main()
