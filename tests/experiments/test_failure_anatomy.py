"""experiments/failures/failure_anatomy.py's per-episode numbers on a hand-built trajectory: the closest
approach in the plane, the first step the gripper command falls below half open, the distance
then, and how far the object rose."""

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", ".."))
from experiments.failures import failure_anatomy  # noqa: E402


def test_episode_stats_of_a_hand_built_grasp():
    T = 6
    obj = np.zeros((T, 3))
    obj[:, :2] = [0.20, 0.01]  # the object rests at (0.20, 0.01), z = 0.02
    obj[:, 2] = 0.02
    obj[4:, 2] = [0.035, 0.05]  # lifted by 30 mm at the end
    eef = np.array([[0.20 + dx, 0.01 + dy, 0.10] for dx, dy in
                    [(0.05, 0.0), (0.03, 0.04), (0.0, 0.006), (0.003, 0.004), (0.0, 0.005), (0.0, 0.005)]])
    grip = np.array([1.0, 1.0, 1.0, 0.4, 0.0, 0.0])  # env command: 1 open .. 0 closed
    s = failure_anatomy.episode_stats(eef, obj, grip)
    assert s["min_dxy_mm"] == pytest.approx(5.0)  # steps 3 (3,4 mm -> 5) and 4, 5 (0, 5 mm)
    assert s["first_close_t"] == 3
    assert s["dxy_at_close_mm"] == pytest.approx(5.0)
    assert s["dz_at_close_mm"] == pytest.approx(80.0)
    assert s["object_rise_mm"] == pytest.approx(30.0)


def test_episode_stats_of_an_episode_that_never_closes():
    T = 4
    obj = np.tile([0.2, 0.0, 0.02], (T, 1))
    eef = obj + [0.03, 0.04, 0.05]
    s = failure_anatomy.episode_stats(eef, obj, np.ones(T))
    assert s["first_close_t"] == -1 and s["dxy_at_close_mm"] is None and s["dz_at_close_mm"] is None
    assert s["min_dxy_mm"] == pytest.approx(50.0)
    assert s["object_rise_mm"] == pytest.approx(0.0)
