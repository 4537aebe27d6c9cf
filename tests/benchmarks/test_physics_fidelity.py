"""benchmarks/physics_fidelity.py --quick on the base physics and one variant: the record has a row
per (task, variant), and the base run's actions replayed open loop under the base physics reproduce
its trajectory exactly (drift 0), while a real variant's drift is measured (finite, small)."""

import json
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", ".."))
from benchmarks import physics_fidelity  # noqa: E402


def test_drift_is_the_max_abs_eef_difference_over_each_episode():
    ref = np.zeros((4, 2, 3))
    other = ref.copy()
    other[1, 0, 2] = -0.003  # inside episode 0 (length 2: states 0..2)
    other[3, 0, 0] = 0.5  # after episode 0 ended: ignored
    other[3, 1, 1] = 0.002  # episode 1 (length 3: states 0..3)
    np.testing.assert_allclose(physics_fidelity.drift(ref, other, np.array([2, 3])), [0.003, 0.002])


def test_quick_run_records_every_row_and_base_replays_itself_exactly(tmp_path):
    out = tmp_path / "f.json"
    physics_fidelity.main(["--quick", "--variants", "base:", "it4:iterations=4,ls_iterations=4", "--out", str(out)])
    rec = json.loads(out.read_text())
    assert rec["mujoco"] and rec["machine"] and rec["date"] and "--quick" in rec["command"]
    rows = {(r["task"], r["variant"]): r for r in rec["rows"]}
    tasks = ("real/pick_block_left", "static_distractors/pick_block_left")
    assert set(rows) == {(t, v) for t in tasks for v in ("base", "it4")}
    for t in tasks:
        base, it4 = rows[(t, "base")], rows[(t, "it4")]
        assert base["episodes"] == 1 and base["physics"] == {}
        assert it4["physics"] == {"iterations": 4, "ls_iterations": 4}
        assert base["drift_max_mm"] == 0.0 == base["drift_median_mm"]  # exact, not approximately
        assert base["success"] == 1.0 == base["replay_success"]  # the expert's own actions succeed
        assert 0.0 <= it4["drift_max_mm"] < 50.0 and np.isfinite(it4["physics_ms_per_step"])
    summ = {s["variant"]: s for s in rec["summary"]}
    assert summ["base"]["min_success"] == 1.0 and summ["base"]["tasks"] == 2
    assert summ["it4"]["drift_max_mm"] == max(rows[(t, "it4")]["drift_max_mm"] for t in tasks)


def test_bad_arguments_are_refused():
    with pytest.raises(SystemExit):
        physics_fidelity.parse_args(["--variants", "cut:iterations=4", "base:"])  # reference must be base
    with pytest.raises(SystemExit):
        physics_fidelity.parse_args(["--variants", "base:", "base:"])
    with pytest.raises(ValueError, match="tasks"):
        physics_fidelity.measure(physics_fidelity.parse_args(["--tasks", "real/no_such_task"]))
