"""Training checkpoints for the restore_policy tests, written as train.py writes them (TrainState
with AdamW moments, the run's config, dataset statistics), without running the trainer.

`write_checkpoint(...)` is imported by tests/training/test_restore_policy.py. As a script it runs
in a subprocess with 8 virtual CPU devices (XLA_FLAGS set by the test before jax starts):

    python -m tests.training.restore_worker OUT_DIR

writes OUT_DIR/run (the weights FSDP-sharded over 8 devices, AdamW state likewise) and
OUT_DIR/saved.npz (the saved weights by path, the reference for the 1-device restore), restores
them onto the same 8-device mesh with restore_policy and prints RESULT{json}.
"""

from __future__ import annotations

import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

STEP = 3


def stats_json(name: str = "libero_spatial_no_noops") -> dict:
    g = np.random.default_rng(7)
    lo = np.concatenate([g.uniform(-0.05, -0.01, 6), [0.0]])
    hi = np.concatenate([g.uniform(0.01, 0.05, 6), [1.0]])

    def arr(lo, hi, mask):
        return {"mean": list((lo + hi) / 2), "std": list(hi - lo), "min": list(lo), "max": list(hi),
                "q01": list(lo), "q99": list(hi), "mask": mask}

    return {name: {"action": arr(lo, hi, [True] * 6 + [False]),
                   "proprio": arr(np.full(8, -0.3), np.full(8, 0.4), [True] * 8),
                   "num_transitions": 100, "num_trajectories": 4}}


def run_config(workdir: str, **overrides):
    from configs.libero import get_config

    c = get_config("debug")
    c.workdir = workdir
    c.train.async_save = False
    for k, v in overrides.items():
        c.model.overrides[k] = v
    return c


def flat_by_path(state) -> dict[str, np.ndarray]:
    """{keystr(path): host array} of a pytree (the reference the restore is compared with)."""
    return {jax.tree_util.keystr(p): np.asarray(x) for p, x in jax.tree_util.tree_flatten_with_path(state)[0]}


def write_checkpoint(workdir: str, *, mesh=None, fsdp_min_size: int = 1024, **overrides):
    """A train.py-style checkpoint of the debug model with random weights and AdamW state (random
    moments of the trainable weights' shapes). Returns (config, model_config, {path: saved weight} in the
    2-way split that restore_policy returns, bytes of the weights, bytes of the optimizer state)."""
    from flax import nnx

    from evla_jax.models.lora import trainable_filter
    from evla_jax.training import sharding as shd
    from evla_jax.checkpoints import Checkpointer, model_config_from
    from evla_jax.training.optimizer import OptimizerConfig, make_optimizer
    from evla_jax.training.state import TrainState

    c = run_config(workdir, **overrides)
    mcfg = model_config_from(c)
    # random values of the model's exact shapes (zero-initialised LoRA B and biases too, so that
    # equality means something), filled on the host: no init program is compiled
    g = np.random.default_rng(5)

    def fill(x):
        if jnp.issubdtype(x.dtype, jnp.floating):
            return jnp.asarray(g.normal(scale=0.2, size=x.shape), x.dtype)
        return jnp.zeros(x.shape, x.dtype)

    graphdef, abstract = nnx.split(nnx.eval_shape(lambda: mcfg.create(jax.random.PRNGKey(1))))
    model = nnx.merge(graphdef, jax.tree_util.tree_map(fill, abstract))
    _, trainable, frozen = nnx.split(model, trainable_filter(mcfg), ...)
    tx = make_optimizer(OptimizerConfig(**dict(c.optim)))
    opt_state = jax.tree_util.tree_map(fill, jax.eval_shape(tx.init, trainable))  # AdamW count, mu, nu
    state = TrainState(step=jnp.int32(STEP), trainable=trainable, frozen=frozen, opt_state=opt_state,
                       rng=jax.random.PRNGKey(2))
    if mesh is not None:
        state = jax.device_put(state, shd.shardings(state, mesh, min_size=fsdp_min_size))
    ck = Checkpointer(os.path.join(workdir, "checkpoints"), async_save=False)
    ck.save(STEP, state, config=json.loads(c.to_json_best_effort()), dataset_statistics=stats_json(),
            force=True)
    ck.close()
    nbytes = lambda t: sum(x.nbytes for x in jax.tree_util.tree_leaves(t))  # noqa: E731
    saved = flat_by_path(nnx.split(model)[1])
    return c, mcfg, saved, nbytes((state.trainable, state.frozen)), nbytes(state.opt_state), state


def main(out: str) -> dict:
    from jax.sharding import NamedSharding, PartitionSpec as P

    from evla_jax.training import sharding as shd
    from evla_jax.checkpoints import restore_policy

    assert jax.device_count() == 8, jax.devices()
    mesh = shd.make_mesh(1, 8)
    _, _, saved, _, _, state = write_checkpoint(os.path.join(out, "run"), mesh=mesh)
    np.savez(os.path.join(out, "saved.npz"), **saved)
    split = lambda t: sum(1 for x in jax.tree_util.tree_leaves(t)  # noqa: E731
                          if len(x.sharding.device_set) == 8 and not x.sharding.is_fully_replicated)

    def fsdp(path, x):  # weights of >= 1024 entries split over the 8 devices on their first even axis
        axes = [i for i, d in enumerate(x.shape) if d % 8 == 0]
        if x.size < 1024 or not axes:
            return NamedSharding(mesh, P())
        return NamedSharding(mesh, P(*[("fsdp" if i == axes[0] else None) for i in range(len(x.shape))]))

    _, _, params, meta = restore_policy(os.path.join(out, "run"), sharding=fsdp)
    got = flat_by_path(params)
    return {"saved_split_frozen": split(state.frozen), "saved_split_opt": split(state.opt_state),
            "restored_split": split(params), "same_keys": sorted(got) == sorted(saved),
            "bit_equal": all(got[k].tobytes() == saved[k].tobytes() for k in saved), "step": meta["step"]}


if __name__ == "__main__":
    if os.environ.get("EVLA_TEST_JAX_CACHE"):
        jax.config.update("jax_compilation_cache_dir", os.environ["EVLA_TEST_JAX_CACHE"])
    print("RESULT" + json.dumps(main(sys.argv[1])))
