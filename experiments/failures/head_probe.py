"""Both action heads of a trained policy, side by side on the same resets: which chunk stalls, and where.

  python experiments/failures/head_probe.py --checkpoint runs/sim_cpu --task open_drawer          # 8 envs, seed 100007

For each head ("disc": the discrete chunk executed whole, as AR does; "cont": the continuous chunk
executed whole), the same episodes (keys split from --seed; the default is the VALIDATION stream's
first seed, never the evaluation's) run in the MuJoCo C twin with the policy called every 8 steps.
At every call it records, averaged over the envs and the chunk: |cont| and |disc| of dx, dy, dz
(mm a step), |disc - cont|, the gripper command of each head, the share of discrete actions
whose translation is below 0.1 mm (the zero bin) and where the gripper is (mean eef xyz, m).
Prints the table per head, the successes, and writes experiments/failures/results/head_probe_cpu.json
(machine, command, date). Measures only.
"""

from __future__ import annotations

import argparse
import os

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository


def probe(policy, task, n: int, seed: int, head: str) -> dict:
    import jax
    import numpy as np

    from evla_jax.sim import cpu_env

    env = cpu_env.CpuEnv(task, n, image_size=policy.image_size or 56)
    obs = env.reset(jax.random.split(jax.random.PRNGKey(seed), n))
    calls, succ = [], np.zeros(n, bool)
    for _ in range(0, task.max_steps, policy.chunk_len):
        cp = policy(obs["image"], obs["proprio"], np.zeros(n, np.int32))
        c, d = np.asarray(cp.cont), np.asarray(cp.disc)
        calls.append({"cont_mm": (np.abs(c[..., :3]).mean((0, 1)) * 1e3).round(3).tolist(),
                      "disc_mm": (np.abs(d[..., :3]).mean((0, 1)) * 1e3).round(3).tolist(),
                      "diff_mm": (np.abs(d - c)[..., :3].mean((0, 1)) * 1e3).round(3).tolist(),
                      "grip_cont": round(float(c[..., 6].mean()), 3), "grip_disc": round(float(d[..., 6].mean()), 3),
                      "disc_zero_share": round(float((np.abs(d[..., :3]) < 1e-4).mean()), 3),
                      "eef_m": np.asarray(obs["proprio"][:, :3]).mean(0).round(5).tolist()})
        chunk = d if head == "disc" else c
        for k in range(chunk.shape[1]):
            obs, done, succ = env.step(chunk[:, k])
        if done.all():
            break
    env.close()
    return {"head": head, "successes": int(succ.sum()), "episodes": n, "calls": calls}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="runs/sim_cpu")
    ap.add_argument("--task", default="open_drawer")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--seed", type=int, default=100007, help="reset keys (default: the validation stream's)")
    ap.add_argument("--out", default=os.path.join(ROOT, "experiments", "failures", "results", "head_probe_cpu.json"))
    a = ap.parse_args(argv)
    from benchmarks import common
    from evla_jax.evaluation.policy import load_policy
    from evla_jax.sim import tasks

    policy = load_policy(a.checkpoint)
    task = tasks.get_task(a.task)
    policy.bind([task.instruction])
    rows = [probe(policy, task, a.episodes, a.seed, h) for h in ("disc", "cont")]

    def f(v):
        return " ".join(f"{x:6.2f}" for x in v)

    for r in rows:
        print(f"\n{r['head']} chunk executed whole: {r['successes']}/{r['episodes']} successes")
        print(f"{'call':>4} {'|cont| dx dy dz mm':>22} {'|disc| dx dy dz mm':>22} {'|d-c| mm':>20} "
              f"{'grip c/d':>10} {'zero bin':>8}")
        for i, c in enumerate(r["calls"]):
            print(f"{i:>4} {f(c['cont_mm']):>22} {f(c['disc_mm']):>22} {f(c['diff_mm']):>20} "
                  f"{c['grip_cont']:.2f}/{c['grip_disc']:.2f} {c['disc_zero_share']:>8.2f}")
    common.write_record(a.out, {**common.record_header("experiments/failures/head_probe.py", argv), "checkpoint": a.checkpoint,
                                "task": a.task, "seed": a.seed, "rows": rows})


if __name__ == "__main__":
    main()
