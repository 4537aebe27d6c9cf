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


def _env(task, n: int, seed: int, size: int, start_jitter: float = 0.0):
    """n envs of `task` reset (and the expert initialized) on keys split from `seed`; (env, obs)."""
    import jax

    from evla_jax.sim import cpu_env

    env = cpu_env.CpuEnv(task, n, image_size=size, start_jitter=start_jitter)
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    obs = env.reset(keys)
    env.expert_init(keys)
    return env, obs


def fit_stats(pred: np.ndarray, target: np.ndarray) -> dict:
    """Spread, correlation and R^2 per axis of "N 3" predictions against "N 3" targets (metres in)."""
    pred, target = np.asarray(pred, np.float64), np.asarray(target, np.float64)
    var = ((target - target.mean(0)) ** 2).sum(0)
    r2 = 1.0 - ((pred - target) ** 2).sum(0) / np.maximum(var, 1e-18)
    corr = []
    for i in range(pred.shape[1]):
        sp, st = pred[:, i].std(), target[:, i].std()
        corr.append(0.0 if sp < 1e-12 or st < 1e-12 else float(np.corrcoef(pred[:, i], target[:, i])[0, 1]))
    return {"std_mm": (pred.std(0) * 1e3).round(3).tolist(), "corr": np.round(corr, 3).tolist(),
            "r2": r2.round(3).tolist()}


def reset_probe(policy, task, n: int, seed: int) -> dict:
    """Part 1: the first chunk at the reset against the expert's first 8 actions, per layout."""
    env, obs = _env(task, n, seed, policy.image_size or 56)
    cp = policy(obs["image"], obs["proprio"], np.zeros(n, np.int32))
    k = policy.chunk_len
    cont = np.asarray(cp.cont)[:, :k, :3].sum(1)
    disc = np.asarray(cp.disc)[:, :k, :3].sum(1)
    expert = []
    for _ in range(k):
        a = env.expert_action()
        expert.append(np.asarray(a)[:, :3])
        env.step(a)
    env.close()
    expert = np.sum(expert, 0)
    return {"expert_std_mm": (expert.std(0) * 1e3).round(3).tolist(),
            "cont": fit_stats(cont, expert), "disc": fit_stats(disc, expert)}


def swap_probe(policy, task, n: int, seed: int, pre: int) -> dict:
    """Part 2: mean |change| of the continuous chunk (mm a step, x y z) when the images, or the
    proprio, are rolled by one env after `pre` expert steps."""
    env, obs = _env(task, n, seed, policy.image_size or 56)
    for _ in range(pre):
        obs, _, _ = env.step(env.expert_action())
    env.close()
    img, prop, ids = np.asarray(obs["image"]), np.asarray(obs["proprio"]), np.zeros(n, np.int32)
    roll = np.roll(np.arange(n), 1)
    base = np.asarray(policy(img, prop, ids).cont)[..., :3]
    d_img = np.asarray(policy(img[roll], prop, ids).cont)[..., :3]
    d_prop = np.asarray(policy(img, prop[roll], ids).cont)[..., :3]
    mm = lambda a: round(float(np.abs(a).mean() * 1e3), 4)  # noqa: E731
    return {"pre": pre, "cont_mm": mm(base), "image_swap_mm": mm(d_img - base),
            "proprio_swap_mm": mm(d_prop - base)}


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
