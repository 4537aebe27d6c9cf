"""VLAPolicy's jitted inference path against the shared PolicyTransform + model.predict, and a
checkpoint written as train.py writes it, restored by load_policy."""

import json

import jax
import numpy as np
import pytest
from flax import nnx

from evla_jax.actions.tokenizer import ByteTokenizer
from evla_jax.data.statistics import ArrayStats, DatasetStatistics
from evla_jax.evaluation import policy as P
from evla_jax.transforms import PolicyTransform

INSTR = ["pick up the ball and place it to the left", "open the drawer"]


def _stats(name="evla_sim_real", seed=0):
    g = np.random.default_rng(seed)
    a = g.normal(scale=0.02, size=(500, 7)).astype(np.float32)
    a[:, 6] = g.integers(0, 2, 500)
    p = g.normal(size=(500, 8)).astype(np.float32)
    mask = np.array([True] * 6 + [False])
    return DatasetStatistics(name, ArrayStats.of(a, mask), ArrayStats.of(p, np.ones(8, bool)), 500, 5)


def _frames(n, size=64, seed=1):
    g = np.random.default_rng(seed)
    return g.integers(0, 256, (n, size, size, 3), dtype=np.uint8), g.normal(size=(n, 8)).astype(np.float32)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The debug model as train.py builds it (jitted init), with the proprio token on."""
    from configs.libero import get_config
    from evla_jax.training import trainer

    c = get_config("debug")
    c.workdir = str(tmp_path_factory.mktemp("eval_policy") / "run")
    c.train.async_save = False
    c.model.overrides.use_proprio = True
    return c, trainer.build(c)


def test_vla_policy_matches_the_shared_transform(built):
    _, b = built
    cfg, graphdef, trainable, frozen = b.model_config, b.graphdef, b.state.trainable, b.state.frozen
    assert cfg.use_proprio
    stats = _stats()
    pol = P.VLAPolicy(cfg, graphdef, (trainable, frozen), stats, ByteTokenizer(), crop_scale=0.9)
    pol.bind(INSTR)
    images, proprio = _frames(3)
    task_ids = np.array([1, 0, 1])
    got = pol(images, proprio, task_ids)

    tf = PolicyTransform(image_size=cfg.image_size, chunk=cfg.chunk_len, action_dim=cfg.action_dim,
                         vocab_size=cfg.vocab_size, max_len=cfg.max_tokens, statistics=(stats,),
                         tokenizer=ByteTokenizer(), use_proprio=True)
    obs = tf.inference_obs(images, [INSTR[i] for i in task_ids], proprio)
    out = jax.jit(lambda w, o: nnx.merge(graphdef, *w).predict(o))((trainable, frozen), obs)
    np.testing.assert_allclose(got.cont, tf.unnormalize_actions(out.cont_actions), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(got.disc, tf.unnormalize_actions(out.disc_actions), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(got.confidence, out.disc_confidence, rtol=1e-5)
    assert got.cont.shape == (3, cfg.chunk_len, cfg.action_dim)
    # unnormalized: the pose dims live in the statistics' range, not in [-1, 1]
    q01, q99 = stats.action.q01[:6], stats.action.q99[:6]
    d = np.asarray(got.disc)[..., :6]
    assert (d >= q01 - 1e-6).all() and (d <= q99 + 1e-6).all()


def test_load_policy_restores_what_training_saved(built, tmp_path):
    from evla_jax.checkpoints import Checkpointer

    c, built = built
    stats = _stats("libero_spatial_no_noops")
    ck = Checkpointer(f"{c.workdir}/checkpoints", async_save=False)
    ck.save(5, built.state, config=json.loads(c.to_json_best_effort()), dataset_statistics=stats.to_json(),
            force=True)
    ck.close()

    pol = P.load_policy(c.workdir, serving_layout="as_trained")
    assert pol.action_mode == "delta" and pol.crop_scale == pytest.approx(0.9)
    assert pol.model_config == built.model_config
    pol.bind(INSTR)
    images, proprio = _frames(2, size=pol.model_config.image_size)
    got = pol(images, proprio, np.array([0, 1]))
    ref = P.VLAPolicy(built.model_config, built.graphdef, (built.state.trainable, built.state.frozen), stats,
                      ByteTokenizer())
    ref.bind(INSTR)
    want = ref(images, proprio, np.array([0, 1]))
    np.testing.assert_array_equal(np.asarray(got.disc), np.asarray(want.disc))
    np.testing.assert_allclose(got.cont, want.cont, rtol=1e-6)
    # the default: the serving layout (LoRA merged, layers unrolled, projections fused), the same function
    fused = P.load_policy(c.workdir)
    assert fused.model_config.fused_projections and fused.model_config.lora_rank == 0
    fused.bind(INSTR)
    got = fused(images, proprio, np.array([0, 1]))
    np.testing.assert_allclose(got.cont, want.cont, rtol=1e-4, atol=1e-6)

    with pytest.raises(FileNotFoundError, match="not a folder"):
        P.load_policy(str(tmp_path / "nothing"))
    with pytest.raises(KeyError, match="no statistics for dataset"):
        P.load_policy(c.workdir, dataset="other")


def test_test_policies():
    z = P.ZeroPolicy()
    out = z(None, np.zeros((2, 8)), np.zeros(2, int))
    assert np.all(np.asarray(out.cont) == 0) and out.cont.shape == (2, 8, 7)
    with pytest.raises(ValueError, match="replays recorded episodes"):
        P.ExpertPolicy()(None, np.zeros((1, 8)), np.zeros(1, int))
