"""experiments/image/image_learnability.py: the frames line up with the expert's actions, the baseline is
the best constant's L1 computed independently, and a few fitting steps run for every variant."""

import os
import sys

import jax
import numpy as np
import pytest
from flax import nnx

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", ".."))
from experiments.image import image_learnability as il  # noqa: E402
from evla_jax.actions.normalize import normalize  # noqa: E402
from evla_jax.actions.tokenizer import ByteTokenizer  # noqa: E402
from evla_jax.data.statistics import ArrayStats, DatasetStatistics  # noqa: E402
from evla_jax.evaluation.policy import VLAPolicy  # noqa: E402
from evla_jax.models.config import get_model_config  # noqa: E402
from evla_jax.models.vla import VLA  # noqa: E402
from evla_jax.sim import tasks  # noqa: E402

TASK = tasks.get_task("pick_ball_left")


def _policy():
    cfg = get_model_config("debug", use_proprio=True, image_size=28, lora_rank=0)
    g = np.random.default_rng(0)
    a = g.normal(scale=0.005, size=(400, 7)).astype(np.float32)
    a[:, 6] = g.integers(0, 2, 400)
    p = g.normal(scale=0.05, size=(400, 8)).astype(np.float32)
    stats = DatasetStatistics("evla_sim_test", ArrayStats.of(a, np.array([True] * 6 + [False])),
                              ArrayStats.of(p, np.ones(8, bool)), 400, 5)
    graphdef, params = nnx.split(VLA(cfg, jax.random.PRNGKey(1)))
    return VLAPolicy(cfg, graphdef, (params,), stats, ByteTokenizer(), crop_scale=1.0), stats


def test_expert_frames_align_each_chunk_with_the_next_eight_actions():
    ims, props, chunks = il.expert_frames(TASK, 3, seed=5, frames_per_layout=2, size=24)
    assert ims.shape == (6, 24, 24, 3) and props.shape == (6, 8) and chunks.shape == (6, 8, 7)
    for i in range(3):  # frame 1's chunk is frame 0's shifted by one step
        np.testing.assert_array_equal(chunks[2 * i + 1, :7], chunks[2 * i, 1:])
    assert not np.array_equal(ims[0], ims[2])  # two layouts, two images


def test_constant_l1_is_the_median_predictor():
    t = np.array([[[0.0, 1.0]], [[2.0, 1.0]], [[4.0, 4.0]]])
    assert il.constant_l1(t) == pytest.approx((2 + 0 + 2 + 0 + 0 + 3) / 6)


@pytest.mark.parametrize("variant", [v if v == "proprio" else pytest.param(v, marks=pytest.mark.slow)
                                     for v in il.VARIANTS])
def test_fit_runs_and_scores_against_the_independent_baseline(variant):
    pol, stats = _policy()
    r = il.fit(pol, TASK, lr=1e-3, steps=2, layouts=4, test_layouts=4, frames_per_layout=2, variant=variant,
               eval_every=2, batch=4, log=lambda *_: None)
    assert [e["step"] for e in r["curve"]] == [0, 2]
    _, _, chunks = il.expert_frames(TASK, 4, seed=100456, frames_per_layout=1, size=28)
    y = np.asarray(normalize(chunks, stats.action.q01, stats.action.q99, stats.action.mask))
    want = np.abs(y - np.median(y, axis=0)).mean()
    assert r["curve"][-1]["constant_l1"] == pytest.approx(want, abs=1e-4)
    assert all(np.isfinite(e["test_l1"]) for e in r["curve"])
    with pytest.raises(ValueError, match="variant"):
        il.fit(pol, TASK, lr=1e-3, steps=1, layouts=2, test_layouts=2, frames_per_layout=1, variant="nope")
