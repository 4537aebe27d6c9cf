"""Where does a trained policy fail a pick? Per episode: how close the gripper came to the object,
when it first closed and how far from the object it was then, and whether the object rose
(issue 16: the anatomy of the CPU default's failures, beside the expert's own timing).

  python experiments/failures/failure_anatomy.py --checkpoint runs/sim_cpu
  python experiments/failures/failure_anatomy.py --checkpoint runs/sim_cpu --tasks pick_block_away --episodes 8

Runs the CPU evaluator (sweep.run_sweep, MuJoCo C) on the VALIDATION seeds (config.seed +
100000; --stream evaluation describes a final evaluation's episodes instead) and records, after
every env step, the gripper tip and the task object's position (sim/tasks.py eef_pos, body_pos) and the gripper command: `CpuEnv.step` is
wrapped for this process only. The scripted expert runs the same layouts' task from its own
keys for the reference close times. Prints one line per episode and a summary per task, writes
experiments/failures/results/failure_anatomy_cpu.json. Measures only; asserts nothing.
"""

from __future__ import annotations

import argparse
import collections
import functools
import os

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository


def _first(mask):
    return int(np.argmax(mask)) if mask.any() else -1


def episode_stats(eef, obj, grip):
    """eef, obj: [T, 3] m; grip: [T] env command (1 open .. 0 closed)."""
    d = eef - obj
    dxy = np.linalg.norm(d[:, :2], axis=1)
    tc = _first(grip < 0.5)
    return {"min_dxy_mm": float(dxy.min() * 1e3), "first_close_t": tc,
            "dxy_at_close_mm": float(dxy[tc] * 1e3) if tc >= 0 else None,
            "dz_at_close_mm": float(d[tc, 2] * 1e3) if tc >= 0 else None,
            "object_rise_mm": float((obj[:, 2] - obj[0, 2]).max() * 1e3)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--tasks", default="pick_block_away,pick_rock_right,pick_ball_left")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--ensembler", default="cont")
    ap.add_argument("--stream", default="validation", choices=("validation", "evaluation"),
                    help="the run's validation seeds (default; for diagnosis while choosing a recipe) or its "
                         "evaluation seeds (to describe a final evaluation's episodes, never to tune on)")
    ap.add_argument("--out", default=os.path.join(ROOT, "experiments", "failures", "results", "failure_anatomy_cpu.json"))
    a = ap.parse_args(argv)

    import jax

    from benchmarks import common
    from evla_jax.evaluation import policy as P, sweep
    from evla_jax.sim import collect, cpu_env, tasks as sim_tasks
    from evla_jax.recipes.pipeline import EVAL_SEED_OFFSET, VAL_SEED_OFFSET

    names = [t for t in a.tasks.split(",") if t]
    log = collections.defaultdict(list)
    step = cpu_env.CpuEnv.step

    @functools.lru_cache(maxsize=None)
    def positions(obj):  # [N, nq] -> (gripper tip [N, 3], object [N, 3]), one compile per object
        return jax.jit(jax.vmap(lambda q: (sim_tasks.eef_pos(q), sim_tasks.body_pos(q, obj))))

    def recording_step(self, action):
        out = step(self, action)
        if self.task.obj:
            eef, obj = positions(self.task.obj)(self.qpos.astype(np.float32))
            log[self.task.name].append((np.asarray(eef), np.asarray(obj), np.asarray(action)[:, 6].copy()))
        return out

    policy = P.load_policy(a.checkpoint)
    offset = VAL_SEED_OFFSET if a.stream == "validation" else EVAL_SEED_OFFSET
    seed = int((policy.run_config or {}).get("seed", 7)) + offset
    cpu_env.CpuEnv.step = recording_step
    try:
        result = sweep.run_sweep(policy, ["in_distribution"], sweep.make_cells([a.ensembler]),
                                 episodes_per_task=a.episodes, num_envs=a.episodes, seeds=[seed],
                                 backend="cpu", tasks=names)
    finally:
        cpu_env.CpuEnv.step = step
    success = {(r["task"], r["episode"]): bool(r["success"]) for r in result.records}
    rows = {}
    for name in names:
        eef, obj, grip = (np.stack(x, 0) for x in zip(*log[name]))  # [T, N, ...]
        eps = [dict(episode_stats(eef[:, i], obj[:, i], grip[:, i]), success=success.get((name, i)))
               for i in range(eef.shape[1])]
        env = cpu_env.CpuEnv(sim_tasks.get_task(name), a.episodes, render=False, nthread=2)
        try:  # the expert's own close times on fresh layouts (collection's keys, a seed of its own)
            _, expert_eps = collect.run_batch(env, collect.batch_key(123, 0, 0), record=True)
        finally:
            env.close()
        expert_close = [_first(e["action"][:, 6] > 0) for e in expert_eps]  # stored: LIBERO gripper, +1 closes
        ok = [e for e in eps if e["success"]]
        rows[name] = {"policy": eps, "expert_first_close_t": expert_close, "successes": len(ok),
                      "successes_lifted": sum(e["object_rise_mm"] > 10 for e in ok)}
        print(f"\n{name}: expert first closes at t = {sorted(expert_close)}")
        for i, e in enumerate(eps):
            print(f"  ep{i} {'ok  ' if e['success'] else 'fail'} min xy {e['min_dxy_mm']:6.1f} mm, first close "
                  f"t{e['first_close_t']} at xy {e['dxy_at_close_mm'] or -1:6.1f} z {e['dz_at_close_mm'] or -1:6.1f} mm, "
                  f"object rose {e['object_rise_mm']:5.1f} mm")
    print("\nsuccesses (the env's predicate) and those in which the object rose > 10 mm (a grasp, not a push):")
    for name, r in rows.items():
        print(f"  {name}: {r['successes']}/{len(r['policy'])}, lifted {r['successes_lifted']}")
    rec = {**common.record_header("experiments/failures/failure_anatomy.py", argv, "CPU only, MuJoCo C"),
           "checkpoint": os.path.abspath(a.checkpoint), "stream": a.stream, "seed": seed, "ensembler": a.ensembler,
           "tasks": rows}
    common.write_record(a.out, rec)


if __name__ == "__main__":
    main()
