"""The MuJoCo C environments: determinism, grasp holding, the expert's success, bad input."""

import jax
import numpy as np
import pytest

from evla_jax.sim import cpu_env, expert, model as sim_model, tasks


def _run(task, n, seed, render=False, size=32, record=False):
    env = cpu_env.CpuEnv(task, n, image_size=size, render=render)
    env.reset(jax.random.split(jax.random.key(seed), n))
    env.expert_init(jax.random.split(jax.random.key(seed + 1000), n))
    log = []
    for _ in range(task.max_steps):
        a = env.expert_action()
        obs, done, succ = env.step(a)
        if record:
            log.append((np.asarray(env.expert_state.phase), obs["proprio"].copy(), env.qpos.copy()))
        if done.all():
            break
    env.close()
    return succ, log


def test_reset_deterministic_per_key():
    task = tasks.get_task("ood_env/pick_ball_right")
    a = cpu_env.CpuEnv(task, 2, image_size=32)
    b = cpu_env.CpuEnv(task, 2, image_size=32)
    keys = jax.random.split(jax.random.key(7), 2)
    oa, ob = a.reset(keys), b.reset(keys)
    np.testing.assert_array_equal(oa["image"], ob["image"])
    np.testing.assert_array_equal(a.qpos, b.qpos)
    assert not np.array_equal(oa["image"][0], oa["image"][1])  # two keys, two episodes
    assert oa["proprio"].shape == (2, 8) and oa["joint_state"].shape == (2, 7)
    with pytest.raises(ValueError, match="action shape"):
        a.step(np.zeros((3, 7)))
    with pytest.raises(ValueError, match="keys"):
        a.reset(jax.random.split(jax.random.key(0), 3))


def test_grasped_object_stays_in_gripper_while_carried():
    task = tasks.get_task("pick_block_away")
    succ, log = _run(task, 3, seed=21, record=True)
    assert succ.all()
    info = sim_model.scene_info()
    a = info.free_qadr["block"]
    carried = 0
    for phase, prop, qpos in log:
        for i in range(len(phase)):
            if phase[i] == expert.CARRY:
                obj, eef = qpos[i, a:a + 3], prop[i, :3]
                assert np.linalg.norm(obj[:2] - eef[:2]) < 0.012, (obj, eef)
                assert abs((eef[2] - obj[2])) < 0.02
                assert obj[2] > info.rest_z["block"] + 0.03  # off the board
                assert (prop[i, 6:] > 0.015).all() and (prop[i, 6:] < 0.025).all()  # pads on a 4 cm cube
                carried += 1
    assert carried >= 6


@pytest.mark.parametrize("name,n", [("pick_rock_left", 4), ("stack_block_on_block2", 2)])  # the drawer: test_collect.py
def test_expert_succeeds_ci(name, n):
    """CI's slice of the per-task check below: a pick-and-place and the stacking task (each kind
    of the expert's plan but the drawer's, which test_collect.py covers), a few envs each."""
    succ, _ = _run(tasks.get_task(name), n, seed=3)
    assert succ.all()


@pytest.mark.slow
@pytest.mark.parametrize("name", [t.name for t in tasks.suite("real")])
def test_expert_succeeds_every_real_task(name):
    succ, _ = _run(tasks.get_task(name), 16, seed=5)
    assert succ.mean() >= 0.9


def test_start_jitter_moves_the_start_pose_within_its_bound_deterministically():
    task = tasks.get_task("pick_block_away")
    keys = jax.random.split(jax.random.key(9), 4)
    plain = cpu_env.CpuEnv(task, 4, image_size=32)
    plain.reset(keys)
    q0 = plain.layout.qpos0.copy() if hasattr(plain.layout.qpos0, "copy") else np.asarray(plain.layout.qpos0)
    arm = list(sim_model.scene_info().arm_qadr)
    moved = []
    for _ in range(2):  # twice: the same keys give the same start poses
        env = cpu_env.CpuEnv(task, 4, image_size=32, start_jitter=0.5)
        env.reset(keys)
        moved.append(np.asarray(env.layout.qpos0))
        # the controller holds the start pose it was reset to, not the layout's
        np.testing.assert_allclose(env.q_cmd, moved[-1][:, arm], atol=1e-6)
    np.testing.assert_array_equal(moved[0], moved[1])
    d = moved[0] - np.asarray(q0)
    bound = 0.5 * np.asarray(cpu_env.START_JITTER_RAD)
    assert (np.abs(d[:, arm]) <= bound + 1e-6).all()
    assert (np.abs(d[:, arm[:3]]) > 0).all()  # base, shoulder and elbow moved in every env
    rest = np.setdiff1d(np.arange(d.shape[1]), arm)
    np.testing.assert_array_equal(d[:, rest], 0.0)  # objects, drawer and fingers untouched
    with pytest.raises(ValueError, match="start_jitter"):
        cpu_env.CpuEnv(task, 1, image_size=32, start_jitter=-0.1)


def test_expert_succeeds_from_jittered_starts():
    task = tasks.get_task("pick_ball_left")
    env = cpu_env.CpuEnv(task, 4, image_size=32, render=False, start_jitter=1.0)
    env.reset(jax.random.split(jax.random.key(4), 4))
    start = env.qpos.copy()
    env.expert_init(jax.random.split(jax.random.key(5), 4))
    for _ in range(task.max_steps):
        _, done, succ = env.step(env.expert_action())
        if done.all():
            break
    env.close()
    assert succ.all()
    home = cpu_env.CpuEnv(task, 4, image_size=32, render=False)
    home.reset(jax.random.split(jax.random.key(4), 4))
    assert np.abs(start - home.qpos).max() > 0.05  # the starts really differed
