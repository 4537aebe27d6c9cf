"""experiments/failures/stack_anatomy.py end to end on a random-weight debug checkpoint (load_policy, MuJoCo C):
the expert's rows against the same episodes re-run here straight from the env's qpos, the JSON
record, and the refusal of evaluation-stream seeds."""

import json
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", ".."))
from experiments.failures import stack_anatomy  # noqa: E402

SEED = 100007


def expert_by_hand(n):
    """(first closing step, highest rise of the red block in cm) per episode, from qpos directly."""
    from evla_jax.evaluation import policy as P, rollout
    from evla_jax.sim import cpu_env, model as sim_model, tasks as sim_tasks

    task = sim_tasks.get_task(stack_anatomy.TASK)
    index = [t.name for t in sim_tasks.suite("real")].index(task.name)
    keys = rollout.episode_keys(SEED, "real", index, np.arange(n))
    z = sim_model.scene_info().free_qadr["block"] + 2
    env = cpu_env.CpuEnv(task, n, render=False)
    try:
        env.reset(keys)
        env.expert_init(P.expert_keys(keys))
        z0, rise, close = env.qpos[:, z].copy(), np.zeros(n), np.full(n, -1)
        done = np.zeros(n, bool)
        for t in range(task.max_steps):
            action = env.expert_action()
            close = np.where((close < 0) & ~done & (action[:, 6] < 0.5), t + 1, close)
            _, now_done, _ = env.step(action)
            rise = np.where(done, rise, np.maximum(rise, (env.qpos[:, z] - z0) * 100))
            done = now_done
            if done.all():
                break
    finally:
        env.close()
    return close, rise


def test_script_on_a_random_checkpoint(tmp_path):
    from tests.evaluation.evidence_checkpoint import write_random_checkpoint

    run = write_random_checkpoint(str(tmp_path / "run"), "debug")
    out = str(tmp_path / "sa.json")
    rec = stack_anatomy.main(["--checkpoint", run, "--seeds", str(SEED), "--episodes", "2", "--out", out])
    expert = [r for r in rec["rows"] if r["kind"] == "expert"]
    assert [(r["seed"], r["episode"]) for r in expert] == [(SEED, 0), (SEED, 1)]
    assert len([r for r in rec["rows"] if r["kind"] == "policy"]) == 2
    close, rise = expert_by_hand(2)
    for r, c, h in zip(expert, close, rise):
        assert r["success"] and not r["end_held"] and r["end_xy_mm"] < 25 and abs(r["end_rest_err_mm"]) < 12
        assert r["t_close"] == c and r["max_lift_cm"] == pytest.approx(h, abs=0.05)
        assert r["max_lift_cm"] > 3.0 and r["t_close"] < r["t_lift"] < r["t_release"] <= r["length"]
    assert rec["summary"]["expert"]["successes"] == 2
    assert rec["summary"]["expert"]["t_close"] == [min(close), max(close)]
    saved = json.load(open(out))
    assert saved["rows"] == json.loads(json.dumps(rec["rows"])) and saved["seeds"] == [SEED]
    assert saved["backend"]["sim"] == "MuJoCo C" and "command" in saved and "machine" in saved


def test_evaluation_stream_seeds_are_refused(tmp_path):
    with pytest.raises(SystemExit, match="evaluation-stream"):
        stack_anatomy.main(["--checkpoint", str(tmp_path), "--seeds", "100007,200007", "--out", str(tmp_path / "x")])
