"""The evaluator reuses a compiled rollout program for two policies whose cache_key is equal
(rollout.program_key). VLAPolicy's key must then cover everything its `apply` bakes in: here the
eval centre crop, which is a Python float closed over by the traced preprocessing, not an
argument. Bug guarded (issue 45): the key ignoring crop_scale, so a crop-1.0 evaluation after a
crop-0.9 one in the same process would silently run the 0.9 program."""

import jax
import numpy as np
from flax import nnx

from evla_jax.actions.tokenizer import ByteTokenizer
from evla_jax.data.statistics import ArrayStats, DatasetStatistics
from evla_jax.evaluation import policy as P
from evla_jax.evaluation.rollout import program_key
from evla_jax.models.config import get_model_config


def _policy(cfg, graphdef, params, crop):
    g = np.random.default_rng(0)
    a = g.normal(scale=0.02, size=(200, cfg.action_dim)).astype(np.float32)
    p = g.normal(size=(200, cfg.proprio_dim)).astype(np.float32)
    stats = DatasetStatistics("evla_sim_real", ArrayStats.of(a, np.ones(cfg.action_dim, bool)),
                              ArrayStats.of(p, np.ones(cfg.proprio_dim, bool)), 200, 4)
    return P.VLAPolicy(cfg, graphdef, (params,), stats, ByteTokenizer(), crop_scale=crop)


def test_the_program_key_tells_crops_apart_and_the_crop_changes_the_observation():
    cfg = get_model_config("debug")
    graphdef, params = nnx.split(nnx.eval_shape(lambda: cfg.create(jax.random.key(0))))
    params = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), params)
    p09, p09b, p10 = (_policy(cfg, graphdef, params, c) for c in (0.9, 0.9, 1.0))
    assert program_key(p09) == program_key(p09b)  # same code and crop: the program is shared
    assert program_key(p09) != program_key(p10)  # another crop: another program
    # and the crop is not a no-op, so sharing the program would evaluate the wrong preprocessing
    img = np.random.default_rng(1).integers(0, 256, (1, 64, 64, 3), dtype=np.uint8)
    obs = {"image": img, "wrist_image": img, "proprio": np.zeros((1, cfg.proprio_dim), np.float32)}
    ctx = {"task_id": np.zeros(1, np.int32), "t": np.int32(0), "env": np.zeros(1, np.int32)}
    o09 = p09.observation(p09.batch_params(None, None, "cpu"), obs, ctx)
    o10 = p10.observation(p10.batch_params(None, None, "cpu"), obs, ctx)
    assert o09.image.shape == o10.image.shape
    assert float(np.abs(np.asarray(o09.image) - np.asarray(o10.image)).max()) > 0.05
