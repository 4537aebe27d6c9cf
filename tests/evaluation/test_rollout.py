"""The batch evaluator end to end on the MuJoCo C path: the scripted expert's actions give the
expert's own episodes (same success, same lengths) under every ensembler that executes what it
is given; zeros give 0%."""

import jax
import numpy as np
import pytest

from evla_jax import evaluation
from evla_jax.evaluation import policy as P
from evla_jax.evaluation import rollout
from evla_jax.sim import cpu_env
from evla_jax.sim import tasks as sim_tasks

TASK = "pick_block_away"  # task 0 of suite "real" (suite 0)


def hand_episode_keys(seed, suite_index, task_index, episodes):
    """The episode keys as the evaluator documents them, spelled out with jax.random alone:
    fold_in(fold_in(fold_in(key(seed), suite), task), episode), one episode at a time."""
    f = jax.random.fold_in
    return jax.numpy.stack([f(f(f(jax.random.key(seed), suite_index), task_index), int(e)) for e in episodes])


def test_episode_keys_follow_the_documented_chain():
    kd = lambda k: np.asarray(jax.random.key_data(k)).tolist()  # noqa: E731
    assert kd(rollout.episode_keys(3, "real", 0, np.arange(3))) == kd(hand_episode_keys(3, 0, 0, range(3)))
    # "ood_env" is suite 2, "close_drawer" task 11 of it: the same chain, and its bits pinned (threefry)
    assert kd(rollout.episode_keys(7, "ood_env", 11, [5])) == kd(hand_episode_keys(7, 2, 11, [5]))
    assert kd(hand_episode_keys(7, 2, 11, [5])) == [[2817206571, 3405470385]]
    assert kd(hand_episode_keys(3, 0, 0, range(3)))[1] == [2985046376, 843442758]


def _expert_alone(task, keys):
    """The reference: the scripted expert driving MuJoCo C envs closed loop, no evaluator."""
    env = cpu_env.CpuEnv(task, keys.shape[0], render=False)
    env.reset(keys)
    env.expert_init(P.expert_keys(keys))
    length = np.zeros(keys.shape[0], int)
    for _ in range(task.max_steps):
        a = env.expert_action()
        length += ~env.done
        _, done, _ = env.step(a)
        if done.all():
            break
    env.close()
    return env.success.copy(), length


def test_expert_actions_give_the_experts_episodes():
    E = 3
    cells = ["ar", "adahorizon", "cont", "act_temporal"]
    out = evaluation.evaluate(P.ExpertPolicy(), "in_distribution", cells, episodes_per_task=E, num_envs=12,
                              seed=3, tasks=[TASK], backend="cpu", progress=False)
    task = sim_tasks.get_task(f"real/{TASK}")
    ref_s, ref_len = _expert_alone(task, hand_episode_keys(3, 0, 0, range(E)))
    assert ref_s.any(), "the reference expert should succeed somewhere for this test to mean anything"
    recs = out["records"]
    assert len(recs) == E * len(cells)
    for cell in cells:
        rs = sorted((r for r in recs if r["cell"] == cell), key=lambda r: r["episode"])
        np.testing.assert_array_equal([r["success"] for r in rs], ref_s, err_msg=cell)
        np.testing.assert_array_equal([r["length"] for r in rs], ref_len, err_msg=cell)
        assert out["per_cell"][f"in_distribution/{cell}"]["rate"] == pytest.approx(ref_s.mean())
    # whole chunks: one query per K executed actions; act_temporal: one per step
    for r in recs:
        want = -(-r["length"] // 8) if r["cell"] in ("ar", "cont", "adahorizon") else r["length"]
        assert r["queries"] == want, r
    assert "in_distribution" in out["summary"] and "act_temporal" in out["summary"]


def test_zero_actions_never_succeed():
    out = evaluation.evaluate(P.ZeroPolicy(), "in_distribution", ["ar", "adahorizon"], episodes_per_task=3,
                              num_envs=6, seed=0, tasks=[TASK], backend="cpu", progress=False)
    assert out["success_rate"] == 0.0 and len(out["records"]) == 6
    assert all(r["length"] == r["max_steps"] for r in out["records"])
    lo, hi = out["ci95"]
    assert lo == 0.0 and 0.39 < hi < 0.40  # Wilson upper bound of 0/6: 0.390


def test_bad_arguments():
    with pytest.raises(ValueError, match="suite"):
        evaluation.evaluate(P.ZeroPolicy(), "nowhere", "ar", progress=False)
    with pytest.raises(ValueError, match="unknown ensembler"):
        evaluation.evaluate(P.ZeroPolicy(), "in_distribution", "act", progress=False)
    with pytest.raises(ValueError, match="backend"):
        evaluation.evaluate(P.ZeroPolicy(), "in_distribution", "ar", backend="gpu", episodes_per_task=1,
                            num_envs=1, tasks=[TASK], max_steps=2, progress=False)
