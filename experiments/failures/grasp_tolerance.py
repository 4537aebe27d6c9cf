"""How precise must a policy be to grasp? The scripted expert with its grasp target perturbed
(issue 16: what limits the CPU default's policy on the block, the rock and the stack).

  python experiments/failures/grasp_tolerance.py                       # the perturbations below, 32 episodes each
  python experiments/failures/grasp_tolerance.py --episodes 16 --tasks pick_block_away

Each row runs the expert on MuJoCo C (no rendering) on collection's own keys (seed 123, not a
training, validation or evaluation stream), with one change to where it grasps:
  yaw_zero      the wrist never turns to the object's yaw (yaw target 0 for every object)
  yaw_half      half of the object's yaw;  yaw_+0.2 / yaw_+0.4  the object's yaw plus 0.2 / 0.4 rad
  x_+10mm ...   the grasp point moved by 5 / 10 / 15 mm along x or y, or 5 mm up / down
The perturbation replaces `sim.expert._grasp_target` for this process only (the expert's act reads
it); the episode, the tasks' success test and the physics are the env's own.
Prints successes per task and perturbation, writes experiments/failures/results/grasp_tolerance_cpu.json
(machine, command, date). Measures only; asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import time

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository

TASKS = "pick_block_away,pick_rock_right,pick_ball_left,stack_block_on_block2"
PERTURB = {  # name -> (yaw scale, yaw offset rad, [dx, dy, dz] m)
    "none": (1.0, 0.0, (0, 0, 0)),
    "yaw_zero": (0.0, 0.0, (0, 0, 0)),
    "yaw_half": (0.5, 0.0, (0, 0, 0)),
    "yaw_+0.2": (1.0, 0.2, (0, 0, 0)),
    "yaw_+0.4": (1.0, 0.4, (0, 0, 0)),
    "x_+5mm": (1.0, 0.0, (0.005, 0, 0)),
    "x_+10mm": (1.0, 0.0, (0.010, 0, 0)),
    "x_+15mm": (1.0, 0.0, (0.015, 0, 0)),
    "y_+10mm": (1.0, 0.0, (0, 0.010, 0)),
    "y_+15mm": (1.0, 0.0, (0, 0.015, 0)),
    "z_+5mm": (1.0, 0.0, (0, 0, 0.005)),
    "z_-5mm": (1.0, 0.0, (0, 0, -0.005)),
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default=TASKS)
    ap.add_argument("--episodes", type=int, default=32, help="episodes per task and perturbation (batches of 16)")
    ap.add_argument("--perturb", nargs="+", default=list(PERTURB), choices=list(PERTURB))
    ap.add_argument("--seed", type=int, default=123)
    ap.add_argument("--out", default=os.path.join(ROOT, "experiments", "failures", "results", "grasp_tolerance_cpu.json"))
    a = ap.parse_args(argv)

    import jax.numpy as jnp
    import numpy as np

    from benchmarks import common
    from evla_jax.sim import collect, cpu_env, expert, tasks as sim_tasks

    original = expert._grasp_target
    current = {"p": PERTURB["none"]}

    def perturbed(sp, es, qpos):  # read at trace time: one compile per perturbation
        grasp, yaw, g_open = original(sp, es, qpos)
        scale, offset, dp = current["p"]
        return grasp + jnp.asarray(dp, jnp.float32), yaw * scale + offset, g_open

    expert._grasp_target = perturbed
    names = [t for t in a.tasks.split(",") if t]
    n = min(16, a.episodes)
    batches = -(-a.episodes // n)
    rows, t0 = [], time.time()
    for p in a.perturb:
        current["p"] = PERTURB[p]
        cpu_env._task_fns.cache_clear()  # the expert program is traced again with this perturbation
        row = {"perturbation": p}
        for ti, name in enumerate(names):
            env = cpu_env.CpuEnv(sim_tasks.get_task(name), n, render=False, nthread=min(2, n))
            try:
                succ = [collect.run_batch(env, collect.batch_key(a.seed, ti, b), record=False)[0]
                        for b in range(batches)]
            finally:
                env.close()
            row[name] = int(np.concatenate(succ).sum())
        rows.append(row)
        print(f"{p:<10} " + "  ".join(f"{k}={row[k]}/{n * batches}" for k in names), flush=True)
    print(f"\n{'perturbation':<13}" + "".join(f"{k[:22]:>24}" for k in names))
    for r in rows:
        print(f"{r['perturbation']:<13}" + "".join(f"{r[k]:>21}/{n * batches}" for k in names))
    rec = {**common.record_header("experiments/failures/grasp_tolerance.py", argv, "CPU only, MuJoCo C"),
           "episodes": n * batches, "seed": a.seed, "wall_s": round(time.time() - t0, 1),
           "perturbations": {k: PERTURB[k] for k in a.perturb}, "rows": rows}
    common.write_record(a.out, rec)


if __name__ == "__main__":
    main()
