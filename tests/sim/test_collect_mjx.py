"""The MJX collector (sim.collect): a batch record cut into episodes by hand-made alive masks, and
(slow: MJX compiles for minutes on XLA CPU) a mixed batch of two tasks of two suites collected
through one program, the episodes in the sink's format with the expert's success."""

import jax
import numpy as np
import pytest

from evla_jax.sim import collect, tasks as sim_tasks


def test_episodes_of_cuts_each_env_at_its_end():
    T, N = 5, 3
    rec = {"state": np.arange(T * N * 8, dtype=np.float32).reshape(T, N, 8),
           "joint_state": np.zeros((T, N, 7), np.float32), "action": np.ones((T, N, 7), np.float32),
           "alive": np.array([[1, 1, 1], [1, 1, 1], [1, 0, 1], [0, 0, 1], [0, 0, 1]], bool)}
    ts = [sim_tasks.get_task("real/pick_block_away"), sim_tasks.get_task("ood_env/open_drawer"),
          sim_tasks.get_task("real/close_drawer")]
    eps = collect.episodes_of(ts, np.array([True, False, True]), rec)
    assert [len(e["action"]) for e in eps] == [3, 5]  # env 1 failed: not kept
    np.testing.assert_array_equal(eps[0]["state"], rec["state"][:3, 0])
    np.testing.assert_array_equal(eps[1]["state"], rec["state"][:, 2])
    assert eps[0]["is_last"].tolist() == [False, False, True] and eps[0]["is_first"].tolist() == [True, False, False]
    assert eps[1]["language_instruction"] == "close the drawer" and eps[1]["reward"].sum() == 1.0


@pytest.mark.slow
def test_mjx_collection_mixes_tasks_in_one_program():
    from evla_jax import jax_cache
    from evla_jax.data.memory import MemoryDataset

    ts = [sim_tasks.get_task("real/open_drawer"), sim_tasks.get_task("ood_env/close_drawer")]
    ds = MemoryDataset("evla_sim_real", image_size=16)
    with jax_cache.CompileCounter() as c:
        rep = collect.collect_mjx(ts, 2, ds, image_size=16, num_envs=4, seed=0)
    assert c.compiles_of("_collect_program") == 1
    assert rep["tasks"]["open_drawer"]["episodes"] == 2 and rep["tasks"]["close_drawer"]["episodes"] == 2
    assert ds.num_episodes == sum(r["success"] for r in rep["tasks"].values()) > 0
