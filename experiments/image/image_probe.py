"""Does a trained policy read the camera image? Three measurements on validation-seed layouts.

  python experiments/image/image_probe.py --checkpoint runs/sim_cpu                 # its latest step
  python experiments/image/image_probe.py --checkpoint runs/sim_cpu --steps 2000,3400 --tasks pick_block_away

1. At the reset, the arm's pose (the proprio) is the same in every layout; only the image differs.
   For each of --episodes layouts (keys split from --seed, the VALIDATION stream's first seed by
   default, never the evaluation's) the expert's first 8 actions and the policy's first chunk are
   summed per axis (mm over the chunk). Reported: their spread across layouts (std), the
   correlation of the policy's sum with the expert's, and R^2 (1 - residual / variance; 0 for a
   constant at the expert's mean, below 0 worse). A policy that ignores the image has a spread near
   0 and no correlation, whatever its training loss.
2. After --pre expert steps (the approach), how much the continuous chunk changes (mm a step) when
   the images are rolled across the envs, against rolling the proprio.
3. (VLA checkpoints) A ridge regression of the object's true xy (the simulator's state) on the
   towers' patch features, on the projected patches the decoder reads, and on the raw pixels: 2/3
   of the layouts fit, 1/3 scored (R^2, rmse mm). High R^2 there with a blind policy says the
   information reaches the decoder and is not used.

Prints a table per checkpoint step and writes experiments/image/results/image_probe_cpu.json (machine,
command, date). Measures only.
"""

from __future__ import annotations

import argparse
import os

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository

PICK_TASKS = "pick_block_away,pick_ball_left,pick_rock_right,stack_block_on_block2"


from evla_jax.evaluation.image_probe import _env, fit_stats, reset_probe, swap_probe  # noqa: E402,F401  (moved there)


def ridge_r2(features: np.ndarray, target: np.ndarray, lam: float = 1.0) -> dict:
    """Ridge regression of "N 2" targets on "N F" standardized features: fit on the first 2/3,
    R^2 and rmse (mm) on the rest."""
    f = np.asarray(features, np.float64).reshape(len(features), -1)
    t = np.asarray(target, np.float64)
    m = (2 * len(f)) // 3
    mu, sd = f[:m].mean(0), f[:m].std(0) + 1e-6
    x = (f - mu) / sd
    t0 = t[:m].mean(0)
    w = np.linalg.solve(x[:m].T @ x[:m] + lam * np.eye(x.shape[1]), x[:m].T @ (t[:m] - t0))
    p = x[m:] @ w + t0
    r2 = 1.0 - ((p - t[m:]) ** 2).sum(0) / np.maximum(((t[m:] - t[m:].mean(0)) ** 2).sum(0), 1e-18)
    return {"r2": r2.round(3).tolist(), "rmse_mm": (np.sqrt(((p - t[m:]) ** 2).mean(0)) * 1e3).round(2).tolist(),
            "dims": int(x.shape[1])}


def feature_probe(policy, task, n: int, seed: int) -> dict:
    """Part 3 (a VLAPolicy): the object's xy at the reset from the towers' features, the projected
    patches and the raw pixels."""
    import jax.numpy as jnp
    from flax import nnx

    from evla_jax.sim import tasks as sim_tasks

    env, obs = _env(task, n, seed, policy.image_size or 56)
    qpos = np.asarray(env.qpos)
    env.close()
    xy = np.stack([np.asarray(sim_tasks.body_pos(q, task.obj))[:2] for q in qpos])
    params = policy.batch_params(task, None, "cpu")
    o = policy.observation(params, {"image": jnp.asarray(obs["image"]), "proprio": jnp.asarray(obs["proprio"])},
                           {"task_id": jnp.zeros(n, jnp.int32)})
    model = nnx.merge(policy.graphdef, *params["weights"])
    vis = model.vision_backbone([o.image])
    proj = model.projector(vis)
    return {"object_std_mm": (xy.std(0) * 1e3).round(2).tolist(), "towers": ridge_r2(np.asarray(vis), xy),
            "projected": ridge_r2(np.asarray(proj), xy), "pixels": ridge_r2(np.asarray(o.image, np.float32), xy)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="runs/sim_cpu")
    ap.add_argument("--steps", default="", help="comma-separated checkpoint steps (default: the latest)")
    ap.add_argument("--tasks", default=PICK_TASKS)
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--features", type=int, default=192, help="layouts for the ridge probe (0: skip it)")
    ap.add_argument("--pre", type=int, default=5, help="expert steps before the swap probe")
    ap.add_argument("--seed", type=int, default=100007, help="reset keys (default: the validation stream's)")
    ap.add_argument("--out", default=os.path.join(ROOT, "experiments", "image", "results", "image_probe_cpu.json"))
    a = ap.parse_args(argv)
    from benchmarks import common
    from evla_jax.evaluation.policy import load_policy
    from evla_jax.sim import tasks

    steps = [int(s) for s in a.steps.split(",") if s] or [None]
    rows = []
    for step in steps:
        policy = load_policy(a.checkpoint, step=step, serving_layout="as_trained")
        for name in a.tasks.split(","):
            task = tasks.get_task(name)
            policy.bind([task.instruction])
            row = {"step": step, "task": name, "reset": reset_probe(policy, task, a.episodes, a.seed),
                   "swap": swap_probe(policy, task, min(a.episodes, 32), a.seed, a.pre)}
            if a.features and task.obj:
                row["features"] = feature_probe(policy, task, a.features, a.seed)
            rows.append(row)
            r, s = row["reset"], row["swap"]
            line = (f"step {step} {name:22s} expert std {r['expert_std_mm']} | cont std {r['cont']['std_mm']} "
                    f"corr {r['cont']['corr']} R2 {r['cont']['r2']} | disc corr {r['disc']['corr']} | "
                    f"swap image {s['image_swap_mm']} proprio {s['proprio_swap_mm']} of {s['cont_mm']} mm")
            if "features" in row:
                f = row["features"]
                line += f" | ridge R2 towers {f['towers']['r2']} projected {f['projected']['r2']} pixels {f['pixels']['r2']}"
            print(line, flush=True)
    common.write_record(a.out, {**common.record_header("experiments/image/image_probe.py", argv), "checkpoint": a.checkpoint,
                                "seed": a.seed, "episodes": a.episodes, "rows": rows})


if __name__ == "__main__":
    main()
