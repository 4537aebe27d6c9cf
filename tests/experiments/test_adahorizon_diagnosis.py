"""experiments/adahorizon/adahorizon_diagnosis.py's per-cut bookkeeping on hand-made chunks: which dim
dominates the MAD at the step where AdaHorizon stopped, in raw and in normalized units, whether
the heads disagree on the gripper there, and whether the cut-off tail held a planned close; the
per-task summary pairs each examined episode with the compared ensembler's."""

from __future__ import annotations

import numpy as np
import pytest

from experiments.adahorizon import adahorizon_diagnosis as diag

K, D = 8, 7
HALF = np.array([0.0165, 0.0255, 0.0245, 0.02, 0.05, 0.2])


def test_a_cut_before_a_planned_close_is_a_gripper_cut():
    cont = np.zeros((K, D))
    cont[:, -1] = 1.0
    disc = cont.copy()
    disc[:, 0] = 0.004  # 4 mm on x at every step: 0.24 normalized, 0.0006 raw MAD
    disc[5:, -1] = 0.0  # the discrete chunk closes at step 5; the continuous one stays open
    r = diag.cut_record(cont, disc, 5, HALF, prev_grip=1.0)
    assert r["horizon"] == 5 and r["dominant"] == "gripper" and r["norm_dominant"] == "x"
    assert r["share"][-1] == pytest.approx(1.0 / (1.0 + 0.004), rel=1e-3)
    assert r["mad"] == pytest.approx((1.0 + 0.004) / 7)
    assert r["norm_pose_mad"] == pytest.approx(0.004 / 0.0165 / 6)
    assert r["grip_disagree"] and r["tail_grip_change"] and r["tail_close"]


def test_a_pose_cut_with_no_gripper_change_in_the_tail():
    cont = np.zeros((K, D))
    disc = cont.copy()
    disc[4:, 5] = 0.3  # yaw disagreement from step 4, the gripper closed throughout
    r = diag.cut_record(cont, disc, 4, HALF, prev_grip=0.0)
    assert r["dominant"] == "yaw" and not r["grip_disagree"] and not r["tail_grip_change"] and not r["tail_close"]
    assert r["share"][5] == pytest.approx(1.0)


def test_summary_pairs_each_episode_with_the_compared_ensembler():
    cut = {"dominant": "gripper", "norm_dominant": "x", "share": [0, 0, 0, 0, 0, 0, 0.9], "grip_disagree": True,
           "tail_grip_change": True, "tail_close": True, "norm_pose_mad": 0.1}
    rows = [{"task": "open_drawer", "episode": 0, "role": "examined", "success": False, "steps": 110, "queries": 20,
             "cuts": [cut, cut]},
            {"task": "open_drawer", "episode": 0, "role": "compare", "success": True, "steps": 60, "queries": 8,
             "cuts": []},
            {"task": "open_drawer", "episode": 1, "role": "examined", "success": True, "steps": 50, "queries": 7,
             "cuts": []},
            {"task": "open_drawer", "episode": 1, "role": "compare", "success": True, "steps": 55, "queries": 7,
             "cuts": []}]
    s = diag.summarize(rows)["open_drawer"]
    assert (s["success"], s["compare_success"], s["lost_vs_compare"], s["won_vs_compare"]) == (1, 2, 1, 0)
    assert s["cuts"] == 2 and s["dominant"] == {"gripper": 1.0} and s["tail_close"] == 1.0
    assert s["cuts_in_lost_episodes"] == 2 and s["tail_close_in_lost"] == 2
    assert "| open_drawer | 1 / 2 of 2 | 1 / 0 | 2 / 27 | gripper 100% |" in diag.table({"open_drawer": s}, "ar")
