"""Does a trained policy read its camera? The two probes the recipes run beside success
(experiments/image/image_probe.py is the full study, with the ridge probe of the features):

  reset_probe(policy, task, n, seed)       at the reset the proprio is the same in every layout, only
                                           the image differs: the policy's first chunk (summed per
                                           axis) against the expert's first 8 actions across n layouts
                                           (spread, correlation, R^2)
  swap_probe(policy, task, n, seed, pre)   after `pre` expert steps, how much the continuous chunk
                                           changes (mm a step) when the images are rolled across the
                                           envs, against rolling the proprio

On the MuJoCo C twin (sim/cpu_env.py), any policy callable as policy(images, proprio, task_ids) ->
ChunkPrediction with image_size and chunk_len. Measures only; asserts nothing.
"""

from __future__ import annotations

import numpy as np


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
