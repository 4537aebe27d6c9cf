"""experiments/image/image_probe.py against policies whose answers are known: one that returns the expert's
own first chunk for each layout (looked up by its image) must score correlation and R^2 of 1, one
that ignores its inputs a spread of 0 and no correlation; the ridge probe against synthetic data."""

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", ".."))
from experiments.image import image_probe  # noqa: E402
from evla_jax.actions.ensemblers import ChunkPrediction  # noqa: E402
from evla_jax.sim import tasks  # noqa: E402

N, SEED, SIZE = 6, 11, 24


class LookupPolicy:
    """The expert's first 8 actions of each layout, keyed by the reset image (an image-reading oracle)."""

    image_size, chunk_len = SIZE, 8

    def __init__(self, task):
        env, obs = image_probe._env(task, N, SEED, SIZE)
        acts = []
        for _ in range(8):
            a = np.asarray(env.expert_action())
            acts.append(a)
            env.step(a)
        env.close()
        chunks = np.stack(acts, 1)  # "N 8 7"
        self.table = {np.asarray(im).tobytes(): c for im, c in zip(obs["image"], chunks)}

    def __call__(self, images, proprio, task_ids):
        cont = np.stack([self.table.get(np.asarray(im).tobytes(), np.zeros((8, 7), np.float32)) for im in images])
        return ChunkPrediction(cont=cont, disc=np.zeros_like(cont))


class BlindPolicy:
    image_size, chunk_len = SIZE, 8

    def __call__(self, images, proprio, task_ids):
        c = np.tile(np.array([0.003, 0.0, -0.01, 0, 0, 0, 1], np.float32), (len(images), 8, 1))
        return ChunkPrediction(cont=c, disc=c)


def test_reset_probe_scores_an_image_oracle_at_one_and_a_blind_policy_at_zero():
    task = tasks.get_task("pick_block_away")
    oracle = image_probe.reset_probe(LookupPolicy(task), task, N, SEED)
    assert max(oracle["expert_std_mm"][:2]) > 5.0  # the layouts differ, so the expert's chunks do
    assert oracle["cont"]["std_mm"] == pytest.approx(oracle["expert_std_mm"], abs=1e-3)
    assert oracle["cont"]["corr"][:2] == pytest.approx([1.0, 1.0], abs=1e-3)
    assert oracle["cont"]["r2"][:2] == pytest.approx([1.0, 1.0], abs=1e-3)
    assert oracle["disc"]["std_mm"] == [0.0, 0.0, 0.0]

    blind = image_probe.reset_probe(BlindPolicy(), task, N, SEED)
    assert blind["expert_std_mm"] == oracle["expert_std_mm"]  # the same layouts
    assert blind["cont"]["std_mm"] == [0.0, 0.0, 0.0] and blind["cont"]["corr"] == [0.0, 0.0, 0.0]
    assert max(blind["cont"]["r2"]) < 0.0  # a constant away from the expert's mean


def test_swap_probe_sees_no_change_for_a_blind_policy():
    task = tasks.get_task("pick_block_away")
    s = image_probe.swap_probe(BlindPolicy(), task, 4, SEED, pre=2)
    assert s["image_swap_mm"] == 0.0 and s["proprio_swap_mm"] == 0.0
    assert s["cont_mm"] == pytest.approx((3 + 0 + 10) / 3, abs=1e-3)


def test_fit_stats_by_hand():
    t = np.array([[0.0, 0.0, 0.0], [0.01, 0.02, 0.0], [0.02, 0.04, 0.0]])
    p = np.array([[0.0, 0.04, 0.0], [0.01, 0.02, 0.0], [0.02, 0.0, 0.0]])
    f = image_probe.fit_stats(p, t)
    assert f["corr"][:2] == pytest.approx([1.0, -1.0])
    assert f["r2"][0] == pytest.approx(1.0)
    assert f["r2"][1] == pytest.approx(1 - (0.04 ** 2 * 2) / (0.02 ** 2 * 2))  # = -3
    assert f["std_mm"][0] == pytest.approx(np.std([0, 10, 20]), abs=1e-3)


def test_ridge_probe_recovers_a_linear_target_and_not_noise():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.05, 0.05, (90, 2))
    mix = rng.normal(size=(2, 40))
    good = image_probe.ridge_r2(xy @ mix + 1e-4 * rng.normal(size=(90, 40)), xy, lam=1e-3)
    assert min(good["r2"]) > 0.99 and max(good["rmse_mm"]) < 1.0
    noise = image_probe.ridge_r2(rng.normal(size=(90, 40)), xy)
    assert max(noise["r2"]) < 0.3
