"""The auxiliary target is aligned with its frame (issue 39): the object_pos the collector records
beside each image is the simulator's object position in the state that image was rendered from.

The reference is independent of sim/object_state.py: the recorded episode is replayed in a fresh
MuJoCo C twin (same key, the recorded actions executed), and at every step the object's position
is read from MuJoCo itself (mj_kinematics, then data.xpos of the task's body, data.geom_xpos of
the drawer's handle, expressed in the frame of the arm's "base" body from data.xpos / data.xmat).
The replayed image must equal the recorded one (so the replay is at the recorded frame), and the
recorded position must equal MuJoCo's at that step, and NOT the next step's while the object moves
(an off-by-one recording would fail there).
"""

from __future__ import annotations

import jax
import mujoco
import numpy as np
import pytest

from evla_jax.sim import collect, cpu_env, model as sim_model, object_state, tasks as sim_tasks

SIZE = 16  # the smallest useful frame: the images only have to match between record and replay


def _mujoco_reading(env, i, task):
    """(object xyz, base-frame) of env i now, read from MuJoCo's own kinematics."""
    m = env.model
    d = mujoco.MjData(m)
    d.qpos[:] = env.qpos[i]
    mujoco.mj_kinematics(m, d)
    if task.kind in ("drawer_open", "drawer_close"):
        p = d.geom_xpos[m.geom("handle").id]
    else:
        p = d.xpos[m.body(task.obj).id]
    b = m.body("base").id
    return d.xmat[b].reshape(3, 3).T @ (p - d.xpos[b])


def _handle_at(q):
    """The handle's centre (world) at drawer opening q, from MuJoCo."""
    m = mujoco.MjModel.from_xml_path(sim_model.SCENE_XML)
    d = mujoco.MjData(m)
    d.qpos[sim_model.scene_info().drawer_qadr] = q
    mujoco.mj_kinematics(m, d)
    return np.array(d.geom_xpos[m.geom("handle").id])


@pytest.mark.parametrize("name", ["stack_block_on_block2", "open_drawer"])
def test_recorded_object_pos_is_the_state_of_its_frame(name):
    task = sim_tasks.get_task(name)
    key = jax.random.key(3)
    env = cpu_env.CpuEnv(task, 2, image_size=SIZE, nthread=1)
    try:
        succ, eps = collect.run_batch(env, key, record_object=True)
    finally:
        env.close()
    assert succ.any(), f"the expert failed both {name} episodes; pick another key"
    assert all(ep["object_pos"].shape == (len(ep["action"]), 6) for ep in eps)
    replay = cpu_env.CpuEnv(task, 2, image_size=SIZE, nthread=1)
    try:
        k_reset, _ = jax.random.split(key)
        obs = replay.reset(jax.random.split(k_reset, 2))
        T = max(len(e["action"]) for e in eps)
        moved = 0
        for t in range(T):
            live = [i for i, ep in enumerate(eps) if t < len(ep["action"])]
            here = {}
            for i in live:
                ep = eps[i]
                np.testing.assert_array_equal(obs["image"][i], ep["image"][t])  # the recorded frame
                here[i] = _mujoco_reading(replay, i, task)
                np.testing.assert_allclose(ep["object_pos"][t, :3], here[i], atol=1e-5,
                                           err_msg=f"{name} env {i} step {t}")
            acts = np.stack([ep["action"][min(t, len(ep["action"]) - 1)] for ep in eps]).copy()
            acts[:, 6] = (1.0 - acts[:, 6]) / 2.0  # the stored LIBERO gripper -> the env's (1 open)
            obs, _, _ = replay.step(acts)
            for i in live:  # an off-by-one recording would hold the next state's position
                moved += int(np.abs(_mujoco_reading(replay, i, task) - here[i]).max() > 1e-3)
        assert moved > 5, "the object never moved: the check could not see an off-by-one recording"
        for i, ep in enumerate(eps):  # the target part
            tgt = ep["object_pos"][:, 3:]
            assert np.allclose(tgt, tgt[0], atol=1e-6) or task.kind == "stack"
            if task.kind == "stack":  # where the top block's origin rests: over block2, both rest heights up
                b = np.asarray(replay.qpos[i][sim_model.scene_info().free_qadr[task.base]:][:3])
                z = sim_model.scene_info().rest_z
                np.testing.assert_allclose(ep["object_pos"][-1, 3:], b + [0, 0, z[task.base] + z[task.obj]],
                                           atol=2e-3)
            else:
                np.testing.assert_allclose(tgt[0], _handle_at(sim_tasks.DRAWER_OPEN_Q), atol=1e-5)
    finally:
        replay.close()


def test_base_frame_and_handle():
    """to_base_frame against MuJoCo's base body pose, the handle's centre against data.geom_xpos."""
    m = mujoco.MjModel.from_xml_path(sim_model.SCENE_XML)
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    for q in (0.0, 0.063):
        np.testing.assert_allclose(np.asarray(object_state.handle_position(q)), _handle_at(q), atol=1e-6)
    p = np.array([0.2, -0.1, 0.05], np.float32)
    b = m.body("base").id
    np.testing.assert_allclose(np.asarray(object_state.to_base_frame(p)),
                               d.xmat[b].reshape(3, 3).T @ (p - d.xpos[b]), atol=1e-6)
