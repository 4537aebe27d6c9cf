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
