"""evaluation/labels.py: the expert's recorded actions replayed open-loop from the same reset.

The raw replay of collect.run_batch's recording must reproduce every recorded proprio exactly
and succeed (a recording whose action t is not the action taken after observation t does not);
the taught variants (gripper transform, q01/q99 clip, 256 bins) are checked on hand-made numbers
and, on one task, by replay. The MJX path runs in the slow test.
"""

import numpy as np
import pytest

from evla_jax.actions import bins
from evla_jax.evaluation import labels
from evla_jax.sim import collect, tasks as sim_tasks


def test_from_libero_gripper_inverts_collection():
    g = np.array([1.0, 0.0, 0.5], np.float32)
    a = np.zeros((3, 7), np.float32)
    a[:, 6] = collect.to_libero_gripper(g)
    np.testing.assert_array_equal(labels.from_libero_gripper(a)[:, 6], g)


def _episode(T=200, seed=0):
    g = np.random.default_rng(seed)
    env = np.zeros((T, 7), np.float32)
    env[:, :6] = g.normal(0, 0.01, (T, 6))
    env[:, 6] = g.choice([0.0, 0.5, 1.0], T)
    stored = env.copy()
    stored[:, 6] = collect.to_libero_gripper(env[:, 6])
    return env, {"action": stored, "state": g.normal(size=(T, 8)).astype(np.float32)}


def test_taught_actions_on_hand_made_numbers():
    env, ep = _episode()
    env2, ep2 = _episode(seed=1)
    out = labels.taught_actions([ep, ep2])
    allv = np.concatenate([env, env2])
    q01, q99 = np.quantile(allv, 0.01, axis=0), np.quantile(allv, 0.99, axis=0)
    np.testing.assert_array_equal(out["raw"][0], env)
    want_g = np.minimum(1.0, 2.0 * env[:, 6])  # 1 - clip(1 - 2g, 0, 1): half-open 0.5 -> fully open 1
    np.testing.assert_array_equal(out["gripper"][0][:, 6], want_g)
    np.testing.assert_array_equal(out["gripper"][0][:, :6], env[:, :6])
    np.testing.assert_allclose(out["clip"][0][:, :6], np.clip(env[:, :6], q01[:6], q99[:6]), atol=1e-6)
    np.testing.assert_array_equal(out["clip"][0][:, 6], env[:, 6])  # the gripper is not normalized
    np.testing.assert_allclose(out["taught_cont"][0][:, :6], out["clip"][0][:, :6], atol=1e-7)
    np.testing.assert_array_equal(out["taught_cont"][0][:, 6], want_g)
    # bins: within half a bin of the continuous target, in raw units
    half = (q99 - q01) / (bins.N_BINS - 1)
    err = np.abs(out["taught_bins"][0] - out["taught_cont"][0])
    assert (err[:, :6] <= half[:6] + 1e-6).all()
    assert (err[:, :6] > 0).any()
    g = out["taught_bins"][0][:, 6]  # open 1 -> the top bin's centre, closed 0 -> the centre bin's 0
    assert (np.isclose(g, 0.0, atol=1e-6) | np.isclose(g, bins.BIN_CENTERS[-1], atol=1e-6)).all()


def test_replay_of_recorded_labels_on_mujoco_c():
    task = sim_tasks.get_task("close_drawer")
    r = labels.measure_task(task, task_index=11, episodes=2, num_envs=2, seed=3, backend="cpu")
    assert r["expert"] == {"success": 2, "episodes": 2} and r["kept"] == 2
    assert r["raw_state_max_err"] == 0.0, "the raw replay left the recorded trajectory: labels misaligned"
    for v in labels.VARIANTS:
        assert r["variants"][v]["success"] == 2, (v, r["variants"])
    # the taught gripper is the executed one (the drawer's approach used to command a half-open
    # 0.5, which the LIBERO transform teaches as fully open 1)
    assert r["max_change"]["gripper"][6] == 0.0
    assert max(r["max_change"]["taught_bins"][:6]) > 0


def test_cli_writes_a_report(tmp_path, monkeypatch):
    calls = []

    def fake_record(task, task_index, episodes, num_envs, seed, backend):
        calls.append((task.name, task_index))
        return {"task": task, "kept": [], "expert": {"success": 0, "episodes": 1}}

    def fake_replay(rec, backend, name="evla_sim_real", stats=None):
        return {"task": rec["task"].name, "expert": rec["expert"], "kept": 0, "variants": {}}

    monkeypatch.setattr(labels, "record_task", fake_record)
    monkeypatch.setattr(labels, "replay_task", fake_replay)
    out = tmp_path / "r.json"
    rep = labels.main(["--suite=real", "--episodes=1", "--tasks=open_drawer,close_drawer", f"--out={out}"])
    assert calls == [("open_drawer", 0), ("close_drawer", 1)]  # indexed as collect indexes them
    assert out.exists() and set(rep["tasks"]) == {"open_drawer", "close_drawer"}
    with pytest.raises(SystemExit):
        labels.main(["--episodes=0"])


def test_dataset_statistics_are_of_every_task_together():
    (e1, ep1), (e2, ep2) = _episode(seed=0), _episode(seed=1)
    ep2["action"][:, 0] += 1.0  # a second "task" whose dx lives elsewhere
    st = labels.action_statistics([ep1, ep2])
    both = np.concatenate([e1[:, 0], e2[:, 0] + 1.0])
    np.testing.assert_allclose(st.q99[0], np.quantile(both, 0.99), rtol=1e-6)
    out = labels.taught_actions([ep1], stats=st)
    assert out["_stats"] is st
    np.testing.assert_allclose(out["clip"][0][:, 0], np.clip(e1[:, 0], st.q01[0], st.q99[0]), atol=1e-6)


@pytest.mark.slow
def test_replay_of_recorded_labels_on_mjx():
    task = sim_tasks.get_task("close_drawer")
    r = labels.measure_task(task, task_index=0, episodes=2, num_envs=2, seed=0, backend="mjx")
    assert r["kept"] >= 1
    assert r["raw_state_max_err"] < 1e-5  # the same jitted program replays what it recorded
    for v in labels.VARIANTS:
        assert r["variants"][v]["success"] == r["kept"], (v, r["variants"])
