"""A random-weight checkpoint of a configs/sim.py variant, written as train.py writes it (TrainState
with AdamW moments, the run's config, dataset statistics), without training: the policy the
evidence harness tests and its CPU rehearsal restore with load_policy.

  python -m tests.evaluation.evidence_checkpoint RUN_DIR [VARIANT] [STEP ...]   # default debug, step 3

Several steps give a run with several checkpoints (the "quality" stage), each its own weights.
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np


def write_random_checkpoint(workdir: str, variant: str = "debug", steps=(3,), seed: int = 5) -> str:
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from configs.sim import get_config
    from evla_jax.models.lora import trainable_filter
    from evla_jax.checkpoints import Checkpointer, model_config_from
    from evla_jax.training.optimizer import OptimizerConfig, make_optimizer
    from evla_jax.training.state import TrainState
    from tests.training.restore_worker import stats_json

    c = get_config(variant)
    c.workdir = workdir
    c.train.async_save = False
    mcfg = model_config_from(c)
    graphdef, abstract = nnx.split(nnx.eval_shape(lambda: mcfg.create(jax.random.PRNGKey(1))))
    tx = make_optimizer(OptimizerConfig(**dict(c.optim)))
    ck = Checkpointer(os.path.join(workdir, "checkpoints"), async_save=False, max_to_keep=max(3, len(steps)))
    try:
        for i, step in enumerate(steps):
            g = np.random.default_rng(seed + i)

            def fill(x):  # host-filled random values of the exact shapes: no init program compiles
                if jnp.issubdtype(x.dtype, jnp.floating):
                    return jnp.asarray(g.normal(scale=0.2, size=x.shape), x.dtype)
                return jnp.zeros(x.shape, x.dtype)

            model = nnx.merge(graphdef, jax.tree_util.tree_map(fill, abstract))
            _, trainable, frozen = nnx.split(model, trainable_filter(mcfg), ...)
            opt_state = jax.tree_util.tree_map(fill, jax.eval_shape(tx.init, trainable))
            state = TrainState(step=jnp.int32(step), trainable=trainable, frozen=frozen, opt_state=opt_state,
                               rng=jax.random.PRNGKey(2))
            ck.save(int(step), state, config=json.loads(c.to_json_best_effort()),
                    dataset_statistics=stats_json(c.data.datasets[0][0]), force=True)
    finally:
        ck.close()
    return workdir


if __name__ == "__main__":
    args = sys.argv[1:]
    write_random_checkpoint(args[0], args[1] if len(args) > 1 else "debug",
                            tuple(int(s) for s in args[2:]) or (3,))
    print(args[0])
