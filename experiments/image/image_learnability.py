"""Can the VLA learn to read the object's position from the image? A fit where only the image helps.

  python experiments/image/image_learnability.py --checkpoint runs/sim_cpu --lrs 2e-3,5e-4,2.5e-4
  python experiments/image/image_learnability.py --checkpoint runs/sim_cpu --lrs 5e-4 --frames_per_layout 8

A freshly initialized model of the checkpoint's config (its dataset statistics normalize the
actions) is fitted with AdamW (global clip 1.0, weight decay 0.01, constant lr, no warmup) and the
joint CE + L1 objective to the scripted expert's next 8 actions, on --layouts layouts of --task
(training seeds), at the reset frame (--frames_per_layout 1: the arm's pose is the same in every
layout, so only the image tells the layouts apart) or at the first T frames of each approach. Every
--eval_every steps it scores the continuous chunk on the reset frames of --test_layouts other layouts
(VALIDATION seeds): L1 against the best constant (the per-dimension median of the test targets), and
the correlation of the chunk's summed x and y with the expert's. Variants: `proprio` (default), `no_proprio`
(the model without the proprio token), `proprio_dropout` (zeroed in half of each batch),
`projector_norm` (the projected patches RMS-normalized); --vis_lr sets a separate lr for the
towers and the projector, --b2 Adam's beta2, --start_jitter the training layouts' start poses
(cpu_env). Writes experiments/image/results/image_learnability_cpu.json after each run. Measures only.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository

VARIANTS = ("proprio", "no_proprio", "proprio_dropout", "projector_norm")


def expert_frames(task, n: int, seed: int, frames_per_layout: int, size: int, start_jitter: float = 0.0):
    """(images "N*T S S 3", proprio "N*T 8", chunks "N*T 8 7") of the expert's first T steps of n
    layouts, layout-major (frame t of layout i at i*T + t); chunks are the next 8 expert actions."""
    from experiments.image.image_probe import _env

    t_len = frames_per_layout
    env, obs = _env(task, n, seed, size, start_jitter)
    ims, props, acts = [], [], []
    for _ in range(t_len + 8):
        ims.append(np.asarray(obs["image"]).copy())
        props.append(np.asarray(obs["proprio"]).copy())
        a = np.asarray(env.expert_action()).copy()
        acts.append(a)
        obs, _, _ = env.step(a)
    env.close()
    ims, props, acts = np.stack(ims, 1), np.stack(props, 1), np.stack(acts, 1)
    chunks = np.stack([acts[:, t:t + 8] for t in range(t_len)], 1)
    return (ims[:, :t_len].reshape(-1, *ims.shape[2:]), props[:, :t_len].reshape(-1, props.shape[-1]),
            chunks.reshape(-1, 8, acts.shape[-1]))


def constant_l1(targets: np.ndarray) -> float:
    """Mean |target - per-dimension median|: the best constant predictor's L1 (the baseline)."""
    t = np.asarray(targets, np.float64)
    return float(np.abs(t - np.median(t, axis=0)).mean())


def fit(policy, task, *, lr: float, steps: int, layouts: int, test_layouts: int, frames_per_layout: int,
        variant: str = "proprio", vis_lr: float | None = None, b2: float = 0.999, start_jitter: float = 0.0,
        eval_every: int = 100, batch: int = 16, seed: int = 0, train_seed: int = 123, test_seed: int = 100456,
        log=print) -> dict:
    import jax
    import jax.numpy as jnp
    import optax
    from flax import nnx

    from evla_jax.actions import bins
    from evla_jax.actions.normalize import normalize
    from evla_jax.models.vla import VLA
    from evla_jax.training.loss import action_loss

    if variant not in VARIANTS:
        raise ValueError(f"variant {variant!r}: use one of {VARIANTS}")
    cfg = policy.model_config
    if variant == "no_proprio":
        cfg = dataclasses.replace(cfg, use_proprio=False)
    size = policy.image_size or cfg.image_size
    policy.bind([task.instruction])
    bp = policy.batch_params(task, None, "cpu")
    st = bp["stats"]
    tr = expert_frames(task, layouts, train_seed, frames_per_layout, size, start_jitter)
    te = expert_frames(task, test_layouts, test_seed, 1, size)

    def obs_of(img, prop):
        o = policy.observation(bp, {"image": jnp.asarray(img), "proprio": jnp.asarray(prop)},
                               {"task_id": jnp.zeros(len(img), jnp.int32)})
        return dataclasses.replace(o, proprio=None) if variant == "no_proprio" else o

    def targets(a):
        na = normalize(jnp.asarray(a), st["a_q01"], st["a_q99"], st["a_mask"])
        return na, bins.encode(na, cfg.vocab_size)

    model = VLA(cfg, jax.random.PRNGKey(seed))
    if variant == "projector_norm":
        proj = model.projector
        inner = type(proj).__call__

        class _Normed(type(proj)):
            def __call__(self, x):
                y = inner(self, x)
                return y / jnp.sqrt(jnp.mean(y * y, -1, keepdims=True) + 1e-6)

        proj.__class__ = _Normed
    gd, params = nnx.split(model)

    def label(path, _):
        k = getattr(path[0], "key", str(path[0]))
        return "vision" if k in ("vision_backbone", "projector") else "rest"

    labels = jax.tree_util.tree_map_with_path(label, params)
    adam = lambda r: optax.adamw(r, b2=b2, weight_decay=0.01)  # noqa: E731
    tx = optax.chain(optax.clip_by_global_norm(1.0),
                     optax.multi_transform({"vision": adam(vis_lr or lr), "rest": adam(lr)}, labels))
    opt = tx.init(params)
    eos = policy.tokenizer.eos_id

    @jax.jit
    def step(params, opt, o, na, ids):
        def loss_fn(p):
            out = nnx.merge(gd, p)(o)
            return action_loss(out.logits, out.cont_actions, ids, na, jnp.ones(na.shape[:2], bool), eos,
                               cfg.vocab_size)

        (_, m), g = jax.value_and_grad(loss_fn, has_aux=True)(params)
        u, opt = tx.update(g, opt, params)
        return optax.apply_updates(params, u), opt, m

    predict = jax.jit(lambda p, o: nnx.merge(gd, p)(o).cont_actions)
    y = np.asarray(targets(te[2])[0])
    o_te = obs_of(te[0], te[1])
    base = constant_l1(y)
    rng = np.random.default_rng(seed)
    curve, t0 = [], time.time()
    for i in range(steps + 1):
        if i % eval_every == 0 or i == steps:
            p = np.asarray(predict(params, o_te))
            sums = lambda a, d: a[:, :, d].sum(1)  # noqa: E731
            corr = [float(np.corrcoef(sums(p, d), sums(y, d))[0, 1]) if sums(p, d).std() > 0 else 0.0
                    for d in (0, 1)]
            row = {"step": i, "test_l1": round(float(np.abs(p - y).mean()), 4), "constant_l1": round(base, 4),
                   "corr_x": round(corr[0], 3), "corr_y": round(corr[1], 3), "seconds": round(time.time() - t0, 1)}
            curve.append(row)
            log(f"  {variant} lr {lr:g} step {i}: test L1 {row['test_l1']} (constant {row['constant_l1']}) "
                f"corr x {row['corr_x']} y {row['corr_y']}")
        if i == steps:
            break
        j = rng.choice(len(tr[0]), batch, replace=False)
        na, ids = targets(tr[2][j])
        o = obs_of(tr[0][j], tr[1][j])
        if variant == "proprio_dropout":
            keep = jnp.asarray(rng.random(batch) < 0.5)[:, None]
            o = dataclasses.replace(o, proprio=jnp.where(keep, o.proprio, 0.0))
        params, opt, _ = step(params, opt, o, na, ids)
    return {"task": task.name, "variant": variant, "lr": lr, "vis_lr": vis_lr or lr, "b2": b2,
            "frames_per_layout": frames_per_layout, "layouts": layouts, "test_layouts": test_layouts,
            "start_jitter": start_jitter, "batch": batch, "curve": curve}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="runs/sim_cpu", help="its model config and dataset statistics")
    ap.add_argument("--task", default="pick_block_away")
    ap.add_argument("--lrs", default="2e-3,5e-4")
    ap.add_argument("--variants", default="proprio")
    ap.add_argument("--vis_lr", type=float, default=None)
    ap.add_argument("--b2", type=float, default=0.999)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--eval_every", type=int, default=100)
    ap.add_argument("--layouts", type=int, default=256)
    ap.add_argument("--test_layouts", type=int, default=64)
    ap.add_argument("--frames_per_layout", type=int, default=1)
    ap.add_argument("--start_jitter", type=float, default=0.0)
    ap.add_argument("--out", default=os.path.join(ROOT, "experiments", "image", "results", "image_learnability_cpu.json"))
    a = ap.parse_args(argv)
    from benchmarks import common
    from evla_jax.evaluation.policy import load_policy
    from evla_jax.sim import tasks

    policy = load_policy(a.checkpoint, serving_layout="as_trained")
    task = tasks.get_task(a.task)
    runs = []
    for variant in a.variants.split(","):
        for lr in (float(x) for x in a.lrs.split(",")):
            runs.append(fit(policy, task, lr=lr, steps=a.steps, layouts=a.layouts, test_layouts=a.test_layouts,
                            frames_per_layout=a.frames_per_layout, variant=variant, vis_lr=a.vis_lr, b2=a.b2,
                            start_jitter=a.start_jitter, eval_every=a.eval_every))
            common.write_record(a.out, {**common.record_header("experiments/image/image_learnability.py", argv),
                                        "checkpoint": a.checkpoint, "runs": runs})
    print(f"\n{'variant':>16} {'lr':>8} {'T':>3} {'test L1':>8} {'constant':>8} {'corr x':>7} {'corr y':>7}")
    for r in runs:
        e = r["curve"][-1]
        print(f"{r['variant']:>16} {r['lr']:>8g} {r['frames_per_layout']:>3} {e['test_l1']:>8} {e['constant_l1']:>8} "
              f"{e['corr_x']:>7} {e['corr_y']:>7}")


if __name__ == "__main__":
    main()
