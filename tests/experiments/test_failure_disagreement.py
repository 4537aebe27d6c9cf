"""experiments/adahorizon/failure_disagreement.py: its rank-based AUROC against a brute-force count of
(positive, negative) pairs and a hand case; the query schedule rebuilt from a diagnosis row's cuts
(the first query at t = 0, the next at t + h, h = K where no cut is logged), and the per-episode
numbers on that hand-made episode."""

from __future__ import annotations

import math

import numpy as np
import pytest

from experiments.adahorizon import failure_disagreement as fd


def _pairs(scores, labels):
    """P(pos > neg) + 0.5 P(tie) by counting every pair."""
    pos = [s for s, y in zip(scores, labels) if y]
    neg = [s for s, y in zip(scores, labels) if not y]
    return sum(1.0 if p > n else 0.5 if p == n else 0.0 for p in pos for n in neg) / (len(pos) * len(neg))


def test_auroc_hand_case():
    # pairs (0.35 | 0.1, 0.4), (0.8 | 0.1, 0.4): 3 of 4 ordered right
    assert fd.auroc([0.1, 0.4, 0.35, 0.8], [0, 0, 1, 1]) == pytest.approx(0.75)
    assert fd.auroc([1, 2, 3], [0, 1, 1]) == pytest.approx(1.0)
    assert fd.auroc([1, 2, 3], [1, 0, 0]) == pytest.approx(0.0)
    assert fd.auroc([5, 5, 5, 5], [0, 1, 0, 1]) == pytest.approx(0.5)  # all tied: no information


@pytest.mark.parametrize("seed", range(6))
def test_auroc_equals_the_pair_count_with_ties(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(5, 40))
    scores = rng.integers(0, 5, n).astype(float)  # few values: many ties
    labels = rng.random(n) < 0.4
    labels[0], labels[1] = True, False  # both classes present
    assert fd.auroc(scores, labels) == pytest.approx(_pairs(scores, labels), abs=1e-12)


def test_auroc_undefined_with_one_class_and_bad_shapes_raise():
    assert math.isnan(fd.auroc([0.1, 0.2], [1, 1]))
    assert all(math.isnan(x) for x in fd.auroc_interval([0.1, 0.2], [0, 0], n_boot=5))
    with pytest.raises(ValueError, match="one length"):
        fd.auroc([0.1, 0.2, 0.3], [1, 0])


def _row(steps=20, queries=4):
    cuts = [{"t": 0, "horizon": 4, "norm_pose_mad": 0.08, "grip_diff": 0.1, "grip_disagree": False},
            {"t": 12, "horizon": 5, "norm_pose_mad": 0.04, "grip_diff": 0.7, "grip_disagree": True}]
    return {"task": "pick", "episode": 0, "steps": steps, "queries": queries, "cuts": cuts, "success": False,
            "role": "examined"}


def test_query_schedule_is_rebuilt_from_the_cuts():
    qs = fd.queries(_row(), chunk_len=8)
    assert [(q["t"], q["h"], q["cut"]) for q in qs] == [(0, 4, True), (4, 8, False), (12, 5, True), (17, 8, False)]
    with pytest.raises(ValueError, match="rebuilt 4 queries"):
        fd.queries(_row(queries=5), chunk_len=8)


def test_episode_stats_of_the_hand_episode():
    s = fd.episode_stats(fd.queries(_row()), early_steps=10, last_k=2)
    assert s["queries"] == 4 and s["cuts"] == 2 and s["cut_rate"] == pytest.approx(0.5)
    assert s["d_mean"] == pytest.approx((0.08 + 0.04) / 4)  # 0 where not cut
    assert s["d_max"] == pytest.approx(0.08) and s["d_mean_cuts"] == pytest.approx(0.06)
    assert s["grip_mean_cuts"] == pytest.approx(0.4) and s["grip_opposite_rate"] == pytest.approx(0.25)
    assert s["early_cut_rate"] == pytest.approx(0.5) and s["early_d_mean"] == pytest.approx(0.04)  # t = 0, 4
    assert s["early_grip_mean_cuts"] == pytest.approx(0.1)
    assert s["last_cut_rate"] == pytest.approx(0.5) and s["last_d_mean"] == pytest.approx(0.02)  # t = 12, 17


def test_analyse_pairs_the_compared_episode():
    fail = _row()
    ok = dict(_row(steps=8, queries=2), episode=1, success=True,
              cuts=[{"t": 0, "horizon": 4, "norm_pose_mad": 0.01, "grip_diff": 0.0, "grip_disagree": False}])
    cmp_ = [dict(fail, role="compare", cuts=[], success=True), dict(ok, role="compare", cuts=[], success=False)]
    a = fd.analyse([fail, ok] + cmp_, early_steps=10, last_k=2, bins=(0, 10), n_boot=20)
    assert a["failures"] == 1 and a["compare_failures"] == 1
    assert a["auroc"]["d_max"]["auroc_fail"] == pytest.approx(1.0)  # 0.08 (failed) > 0.01
    assert a["auroc"]["d_max"]["auroc_compare_fail"] == pytest.approx(0.0)
    assert a["phase"]["t 0-9"]["successful"]["queries"] == 2 and a["phase"]["t >= 10"]["failed"]["queries"] == 2
