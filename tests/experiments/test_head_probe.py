"""experiments/failures/head_probe.py against a policy whose two chunks are known constants: the recorded
sizes equal the hand-computed ones, and the head asked for is the one the arm executes."""

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", ".."))
from experiments.failures import head_probe  # noqa: E402
from evla_jax.actions.ensemblers import ChunkPrediction  # noqa: E402
from evla_jax.sim import tasks  # noqa: E402

CONT = np.array([0.002, -0.004, 0.001, 0.0, 0.0, 0.0, 1.0], np.float32)  # 2 mm +x, 4 mm -y, 1 mm up
DISC = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5], np.float32)  # no motion, half-open


class ConstantPolicy:
    image_size, chunk_len = 24, 8

    def __call__(self, images, proprio, task_ids):
        n = images.shape[0]
        assert images.shape == (n, 24, 24, 3) and proprio.shape == (n, 8)
        return ChunkPrediction(cont=np.tile(CONT, (n, 8, 1)), disc=np.tile(DISC, (n, 8, 1)))


@pytest.mark.parametrize("head", ["disc", "cont"])
def test_probe_records_both_heads_and_executes_the_one_asked_for(head):
    task = tasks.get_task("close_drawer")
    r = head_probe.probe(ConstantPolicy(), task, 2, seed=3, head=head)
    assert r["head"] == head and r["episodes"] == 2 and r["successes"] == 0
    calls = r["calls"]
    assert len(calls) == -(-task.max_steps // 8)  # a call every 8 steps to the step limit
    c = calls[0]
    assert c["cont_mm"] == pytest.approx([2.0, 4.0, 1.0])
    assert c["disc_mm"] == pytest.approx([0.0, 0.0, 0.0])
    assert c["diff_mm"] == pytest.approx([2.0, 4.0, 1.0])
    assert (c["grip_cont"], c["grip_disc"], c["disc_zero_share"]) == (1.0, 0.5, 1.0)
    moved = np.subtract(calls[3]["eef_m"], calls[0]["eef_m"])  # 24 executed steps later
    if head == "disc":  # the zero chunk: the arm holds (it settles by ~1.5 mm after the reset)
        assert np.abs(moved).max() < 5e-3
    else:  # 24 steps of +2 mm x, -4 mm y (the arm may fall short of a delta, never reverse it)
        assert moved[0] > 0.02 and moved[1] < -0.04
