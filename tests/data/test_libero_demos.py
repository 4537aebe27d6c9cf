"""The LIBERO demonstration writer (evla_jax.recipes.libero_demos).

Always (a stand-in for the LIBERO episodes, the real writer, index and tfds dataset): resume after
an interruption, retries of failed attempts, settings checks, and the dataset read back through the
loader a downloaded modified_libero_rlds goes through. Where LIBERO is installed (CI): one short
generated episode (32 px, a few steps) checked against the benchmark's own replay: a fresh
OffScreenRenderEnv from the recorded init state, the 10 wait steps, the recorded actions, must
reproduce the recorded states and (rotated 180 degrees) images."""

import json
import os

import numpy as np
import pytest

from evla_jax.recipes import libero_demos as D
from evla_jax.evaluation import libero
from tests.isolated import in_subprocess
from tests.require import require

NAMES = ["task_a", "task_b"]
INSTR = ["pick up the black bowl next to the plate", "pick up the black bowl on the stove"]


def fake_episode(task, slot, attempt, size=16):
    g = np.random.default_rng(D.episode_seed(0, task, slot, attempt))
    T = 3 + slot + task
    code = (40 * task + 10 * slot + attempt) % 250
    img = np.full((T, size, size, 3), code, np.uint8)
    grip = np.where(np.arange(T) < T // 2, -1.0, 1.0)
    return {"image": img, "wrist_image": 255 - img, "state": g.normal(size=(T, 8)).astype(np.float32),
            "joint_state": g.normal(size=(T, 7)).astype(np.float32),
            "action": np.c_[g.uniform(-1, 1, size=(T, 6)), grip].astype(np.float32)}


@pytest.fixture
def fake_libero(monkeypatch):
    """LIBERO replaced by fake_episode: records the jobs, fails or interrupts on request."""
    calls, plan = [], {"fail": set(), "interrupt_after": None}
    monkeypatch.setattr(libero, "available", lambda: None)
    monkeypatch.setattr(libero, "check_gl", lambda: "egl")
    monkeypatch.setattr(libero, "suite_tasks", lambda suite: (NAMES, INSTR, ["a.bddl", "b.bddl"]))

    def run_task(cfg, task, jobs, emit):
        for slot, attempt in jobs:
            if plan["interrupt_after"] is not None and len(calls) >= plan["interrupt_after"]:
                raise KeyboardInterrupt
            calls.append((task, slot, attempt))
            ok = (task, slot, attempt) not in plan["fail"]
            key = D.WorkDir.key(task, slot, attempt)
            if ok:
                steps = fake_episode(task, slot, attempt, cfg["resolution"])
                if not cfg["wrist"]:
                    del steps["wrist_image"]
                D.save_episode(os.path.join(cfg["work"], f"{key}.npz"), steps, np.arange(5.0) + task)
            emit({"key": key, "task": task, "slot": slot, "attempt": attempt, "seed": 0, "saved": ok,
                  "success": ok, "failure": None if ok else "grasp", "length": 3, "noops": 0})

    monkeypatch.setattr(D, "_run_task", run_task)
    return calls, plan


KW = dict(episodes_per_task=2, resolution=16, progress=False)


def test_resume_after_an_interruption_writes_every_episode_once(tmp_path, fake_libero):
    calls, plan = fake_libero
    plan["interrupt_after"] = 3
    with pytest.raises(KeyboardInterrupt):
        D.generate("libero_spatial", str(tmp_path), **KW)
    assert not os.path.exists(tmp_path / "libero_spatial_no_noops" / "1.0.0")  # nothing half-written
    idx = json.load(open(tmp_path / "libero_spatial_no_noops_episodes" / "index.json"))
    assert len(idx["attempts"]) == 3 and not [f for f in os.listdir(tmp_path / "libero_spatial_no_noops_episodes")
                                                 if ".tmp" in f]
    plan["interrupt_after"] = None
    res = D.generate("libero_spatial", str(tmp_path), **KW)
    assert calls == [(0, 0, 0), (0, 1, 0), (1, 0, 0), (1, 1, 0)]  # the rerun did only the last one
    assert res["per_task"] == {"task_a": 2, "task_b": 2}

    from evla_jax.data.datasets import get_spec
    from evla_jax.data.rlds import RLDSDataset

    ds = RLDSDataset(get_spec("libero_spatial_no_noops"), str(tmp_path), wrist=True)
    assert ds.num_episodes == 4 and ds.image_shape() == (16, 16, 3) == ds.image_shape(wrist=True)
    order = [(0, 0), (0, 1), (1, 0), (1, 1)]  # tasks in order, slots in order
    for i, (t, s) in enumerate(order):
        raw = ds.parse(ds.read_raw(i))
        want = fake_episode(t, s, 0)
        np.testing.assert_array_equal(raw["steps/action"], want["action"])
        np.testing.assert_array_equal(raw["steps/observation/state"], want["state"])
        assert raw["steps/language_instruction"][0].decode() == INSTR[t]
        img = ds.frames(raw["steps/observation/image"], None)
        assert np.abs(img.astype(int) - want["image"]).max() <= 2  # JPEG
    # the per-episode files are gone, the init states stay for replay
    work = tmp_path / "libero_spatial_no_noops_episodes"
    assert sorted(os.listdir(work)) == ["index.json", "init_states.npz"]
    with np.load(work / "init_states.npz") as z:
        np.testing.assert_array_equal(z[D.WorkDir.key(1, 0, 0)], np.arange(5.0) + 1)


def test_failed_attempts_are_retried_with_a_new_seed(tmp_path, fake_libero):
    calls, plan = fake_libero
    plan["fail"] = {(0, 1, 0), (0, 1, 1)}
    with pytest.raises(RuntimeError, match=r"successes per task \{'task_a': 1\}.*--max_attempts"):
        D.generate("libero_spatial", str(tmp_path), max_attempts=2, **KW)
    assert (0, 1, 1) in calls and D.episode_seed(0, 0, 1, 0) != D.episode_seed(0, 0, 1, 1)
    n = len(calls)
    D.generate("libero_spatial", str(tmp_path), max_attempts=3, **KW)
    assert calls[n:] == [(0, 1, 2)]  # only the missing slot, at its next attempt
    idx = json.load(open(tmp_path / "libero_spatial_no_noops_episodes" / "index.json"))
    assert idx["attempts"][D.WorkDir.key(0, 1, 0)]["failure"] == "grasp"


def test_settings_are_checked(tmp_path, fake_libero):
    with pytest.raises(ValueError, match="covers"):
        D.generate("libero_object", str(tmp_path), **KW)
    with pytest.raises(ValueError, match="--tasks"):
        D.generate("libero_spatial", str(tmp_path), tasks=[7], **KW)
    D.generate("libero_spatial", str(tmp_path), **KW)
    with pytest.raises(FileExistsError, match="--overwrite"):
        D.generate("libero_spatial", str(tmp_path), **KW)
    settings = json.load(open(tmp_path / "libero_spatial_no_noops_episodes" / "index.json"))["settings"]
    with pytest.raises(ValueError, match=r"other settings \{'resolution': \(16, 24\)\}.*--overwrite"):
        D.WorkDir(str(tmp_path), dict(settings, resolution=24))
    D.generate("libero_spatial", str(tmp_path), overwrite=True, **KW)  # starts again


def test_the_loader_reads_it_as_a_downloaded_copy(tmp_path, fake_libero):
    from evla_jax.data import make_dataset

    D.generate("libero_spatial", str(tmp_path), **KW)
    it = make_dataset("libero_spatial_no_noops", str(tmp_path), batch_size=2, chunk=4, image_size=16,
                      shuffle=False, num_epochs=1, prefetch=0, wrist=True)
    b = next(iter(it))
    want = fake_episode(0, 0, 0)
    np.testing.assert_array_equal(b["proprio"][0], want["state"][0])
    # LIBERO's raw gripper (-1 open .. +1 close) -> the loader's 1 = open .. 0 = closed
    chunk = want["action"][np.minimum(np.arange(4), len(want["action"]) - 1), 6]  # clamped at the end
    np.testing.assert_array_equal(b["actions"][0, :, 6], 1.0 - np.clip(chunk, 0, 1))
    assert b["wrist_image"].shape == (2, 16, 16, 3) and b["instruction"][0] == INSTR[0]
    it.close()


def test_missing_or_wrong_layout_datasets_name_the_fix(tmp_path, fake_libero):
    from evla_jax import cli
    from evla_jax.data.datasets import get_spec
    from evla_jax.data.rlds import RLDSDataset

    spec = get_spec("libero_spatial_no_noops")
    with pytest.raises(FileNotFoundError) as e:
        RLDSDataset(spec, str(tmp_path / "nowhere"))
    assert "does not exist" in cli.one_line(e.value)
    D.generate("libero_spatial", str(tmp_path), wrist=False, **KW)
    with pytest.raises(KeyError) as e:
        RLDSDataset(spec, str(tmp_path), wrist=True)  # written without the wrist camera
    msg = cli.one_line(e.value)
    assert "wrist_image" in msg and "LIBERO's layout" in msg


# --------------------------------------------------------------------------- the real benchmark


def test_generated_episodes_replay_in_the_benchmark(tmp_path, monkeypatch):
    if in_subprocess(__file__, "test_generated_episodes_replay_in_the_benchmark"):
        return  # passed in its own process (tests/isolated.py: a GL context here breaks later imports)
    why = libero.available()
    require(why is None, f"LIBERO does not import ({why})")
    res = D.generate("libero_spatial", str(tmp_path), episodes_per_task=2, tasks=[0], resolution=32,
                     init="benchmark", max_steps=8, max_attempts=1, keep_failures=True, keep_episodes=True,
                     progress=False)
    # the second episode came out of the same env after the first: nothing may carry over
    eps = [D.load_episode(os.path.join(res["work"], f"{D.WorkDir.key(0, s, 0)}.npz")) for s in (0, 1)]
    for ep in eps:
        T = len(ep["action"])
        assert 6 <= T <= 8 and ep["image"].shape == (T, 32, 32, 3) == ep["wrist_image"].shape

    from evla_jax.data.datasets import get_spec
    from evla_jax.data.rlds import RLDSDataset

    ds = RLDSDataset(get_spec("libero_spatial_no_noops"), str(tmp_path), wrist=True)
    assert ds.num_episodes == 2
    for i, ep in enumerate(eps):
        raw = ds.parse(ds.read_raw(i))
        np.testing.assert_array_equal(raw["steps/observation/state"], ep["state"])
        np.testing.assert_array_equal(raw["steps/action"], ep["action"])
        assert np.abs(ds.frames(raw["steps/observation/image"], None).astype(int) - ep["image"]).mean() < 4

    # the benchmark's own replay, as OFT regenerates LIBERO's demonstrations: nothing of ours
    import robosuite.utils.transform_utils as TU
    from libero.libero import benchmark
    from libero.libero.envs import OffScreenRenderEnv

    bench = benchmark.get_benchmark_dict()["libero_spatial"]()
    if os.environ.get("CUDA_VISIBLE_DEVICES") == "":  # robosuite's EGL context int()s its first entry
        monkeypatch.delenv("CUDA_VISIBLE_DEVICES")
    env = OffScreenRenderEnv(bddl_file_name=bench.get_task_bddl_file_path(0), camera_heights=32, camera_widths=32)
    try:
        env.seed(0)
        for slot, ep in enumerate(eps):
            np.testing.assert_array_equal(ep["init_state"], bench.get_task_init_states(0)[slot])
            env.reset()
            obs = env.set_init_state(ep["init_state"])
            for _ in range(10):
                obs, _, _, _ = env.step([0, 0, 0, 0, 0, 0, -1])
            for t in range(len(ep["action"])):
                state = np.concatenate([obs["robot0_eef_pos"], TU.quat2axisangle(obs["robot0_eef_quat"]),
                                        obs["robot0_gripper_qpos"]])
                np.testing.assert_allclose(ep["state"][t], state, atol=1e-5, err_msg=f"episode {slot} step {t}")
                np.testing.assert_allclose(ep["joint_state"][t], obs["robot0_joint_pos"], atol=1e-5)
                for got, cam in ((ep["image"][t], "agentview_image"), (ep["wrist_image"][t], "robot0_eye_in_hand_image")):
                    d = np.abs(got.astype(int) - obs[cam][::-1, ::-1])  # the software rasterizer may round
                    assert d.max() <= 3 and d.mean() < 0.05, (slot, t, cam, d.max(), d.mean())
                obs, _, _, _ = env.step(ep["action"][t].tolist())
            assert np.linalg.norm(ep["state"][-1, :3] - ep["state"][0, :3]) > 0.02  # the arm did move
    finally:
        env.close()
