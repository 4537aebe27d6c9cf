"""sweep.run_rounds: rounds on new seeds reproduce the scripted expert's own episodes, the budget
rule, and one compile of the control step for a whole sweep (tasks x rounds) on the CPU path."""

import jax
import numpy as np

from evla_jax.evaluation import policy as P
from evla_jax.evaluation import rollout, sweep
from evla_jax.sim import tasks as sim_tasks
from tests.evaluation.test_rollout import _expert_alone  # the expert closed loop, no evaluator
from tests.evaluation.test_rollout import hand_episode_keys  # the keys' chain, spelled out

TASK_INDEX = {"open_drawer": 10, "close_drawer": 11}  # in suite "real" (suite 0): a fixed order

TASKS = ["open_drawer", "close_drawer"]


class CommittedExpert(P.ExpertPolicy):
    """The expert replay with its params committed to the device, as restored checkpoints are."""

    def __init__(self):
        super().__init__()
        self.cache_key = ("expert-committed", self.chunk_len)

    def batch_params(self, task, keys, backend):
        return jax.device_put(super().batch_params(task, keys, backend), jax.devices()[0])


def test_rounds_are_new_seeds_of_the_expert_and_compile_once():
    cells = sweep.make_cells(["ar", "act_temporal"])
    policy = CommittedExpert()
    res = sweep.run_rounds(policy, "in_distribution", cells, per_cell=2, max_rounds=2, seed=3,
                           backend="cpu", tasks=TASKS)
    steps = [fn for pol, fn in rollout._CPU_STEPS.values() if pol is policy]
    assert len(steps) == 1 and steps[0]._cache_size() == 1  # one program for 2 tasks x 2 rounds
    m = res.meta
    assert (m["rounds"], m["complete_rounds"], m["episodes_per_task"], m["seeds"]) == (2, 2, 4, [3, 4])
    assert len(res.records) == 2 * len(TASKS) * len(cells) * 2
    names = [t.name for t in sim_tasks.suite("real")]
    assert {n: names.index(n) for n in TASKS} == TASK_INDEX
    for seed in (3, 4):
        for name in TASKS:
            task = sim_tasks.get_task(f"real/{name}")
            keys = hand_episode_keys(seed, 0, TASK_INDEX[name], range(2))
            ref_s, ref_len = _expert_alone(task, keys)
            for c in cells:
                rs = sorted((r for r in res.records if (r["seed"], r["task"], r["cell"]) == (seed, name, c.label)),
                            key=lambda r: r["episode"])
                assert [r["episode"] for r in rs] == [0, 1]
                np.testing.assert_array_equal([r["success"] for r in rs], ref_s)
                np.testing.assert_array_equal([r["length"] for r in rs], ref_len)
    assert sum(res.horizons["ar"]) > 0


def test_budget_keeps_the_first_task_of_the_first_round():
    res = sweep.run_rounds(P.ZeroPolicy(), "in_distribution", sweep.make_cells(["cont"]), per_cell=1,
                           max_rounds=3, budget_s=0.0, backend="cpu", max_steps=2, tasks=TASKS)
    assert (res.meta["rounds"], res.meta["complete_rounds"], res.meta["tasks_done"]) == (1, 0, TASKS[:1])
    assert len(res.records) == 1 and not res.records[0]["success"]

