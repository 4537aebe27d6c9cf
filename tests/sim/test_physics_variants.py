"""The physics variants (model.physics_model) on the MuJoCo C twin: the default env is the scene as
built, bit for bit; a variant's substeps are what one control step integrates (checked against
plain mj_step on the variant model); bad options raise."""

import jax
import mujoco
import numpy as np
import pytest

from evla_jax.sim import cpu_env, env as mjx_env, model as sim_model, tasks

TASK = tasks.get_task("pick_block_left")
# the scene's own values, spelled out: the copy path must change nothing
AS_BUILT = (("contact", "all"), ("iterations", 10), ("ls_iterations", 10), ("substeps", 25))


def _expert_qpos(physics=None, steps=6):
    kw = {} if physics is None else {"physics": physics}
    env = cpu_env.CpuEnv(TASK, 1, render=False, nthread=1, **kw)
    env.reset(jax.random.split(jax.random.key(3), 1))
    env.expert_init(jax.random.split(jax.random.key(4), 1))
    out = []
    for _ in range(steps):
        env.step(env.expert_action())
        out.append(env.qpos.copy())
    env.close()
    return np.stack(out)


def test_default_env_is_the_scene_as_built_bit_for_bit():
    m = sim_model.load_model()
    assert (m.opt.iterations, m.opt.ls_iterations, m.opt.timestep) == (10, 10, 0.004)  # AS_BUILT's values
    env = cpu_env.CpuEnv(TASK, 1, render=False)
    assert env.model is m and env.substeps == 25 == sim_model.scene_info().substeps
    env.close()
    ref = _expert_qpos()
    np.testing.assert_array_equal(_expert_qpos(()), ref)
    np.testing.assert_array_equal(_expert_qpos(AS_BUILT), ref)  # a copy, same options: same physics
    assert np.abs(ref[-1] - ref[0]).max() > 1e-3  # the arm moved: the comparison means something
    assert mjx_env.physics_model is sim_model.physics_model  # one builder for MJX and MuJoCo C


def test_substeps_variant_integrates_that_many_steps_of_its_timestep():
    env = cpu_env.CpuEnv(TASK, 1, render=False, nthread=1, physics=(("substeps", 12),))
    assert env.substeps == 12 and env.model.opt.timestep == pytest.approx(1 / sim_model.CONTROL_HZ / 12, abs=0)
    assert sim_model.load_model().opt.timestep == 0.004  # the cached scene model is untouched
    env.reset(jax.random.split(jax.random.key(3), 1))
    env.expert_init(jax.random.split(jax.random.key(4), 1))
    for _ in range(3):
        env.step(env.expert_action())
    # the reference: plain mj_step x 12 from the env's state with the controller's ctrl
    d = mujoco.MjData(env.model)
    mujoco.mj_setState(env.model, d, env._state[0], cpu_env.STATE_SPEC)
    a = env.expert_action()
    _, ctrl = cpu_env._controller(False)(env.q_cmd, a)
    d.ctrl[:] = np.asarray(ctrl, np.float64)[0]
    d.qacc_warmstart[:] = 0.0  # the env starts every control step cold
    t0 = d.time
    for _ in range(12):
        mujoco.mj_step(env.model, d)
    env.step(a)
    env.close()
    np.testing.assert_allclose(env.qpos[0], d.qpos, rtol=0, atol=1e-12)
    assert d.time - t0 == pytest.approx(0.1, abs=1e-12)


def test_no_distractors_removes_only_the_distractors_from_contacts():
    m, sub = sim_model.physics_model((("contact", "no_distractors"),))
    base = sim_model.load_model()
    assert sub == 25
    dis = {g for b in sim_model.DISTRACTORS for g in range(base.body_geomadr[base.body(b).id],
                                                           base.body_geomadr[base.body(b).id] + base.body_geomnum[base.body(b).id])}
    for g in range(base.ngeom):
        if g in dis:
            assert base.geom_contype[g] and m.geom_contype[g] == 0 == m.geom_conaffinity[g]
        else:
            assert (m.geom_contype[g], m.geom_conaffinity[g]) == (base.geom_contype[g], base.geom_conaffinity[g])


def test_bad_physics_options_raise():
    with pytest.raises(ValueError, match="physics options"):
        cpu_env.CpuEnv(TASK, 1, render=False, physics=(("timestep", 0.01),))
    with pytest.raises(ValueError, match="substeps"):
        sim_model.physics_model((("substeps", 0),))
    with pytest.raises(ValueError, match="contact"):
        sim_model.physics_model((("contact", "none"),))
