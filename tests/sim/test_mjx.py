"""MJX path: cross-checked against MuJoCo C on a short rollout (same keys, same actions), reset
determinism, and jit + vmap + lax.scan end to end. MJX compiles for minutes on XLA CPU: CI runs one
fast slice (one task, one env, a few steps, through the evaluator's jitted scan: one compile);
the rest is slow."""

import jax
import numpy as np
import pytest

from evla_jax.sim import cpu_env, env as sim_env, model as sim_model, tasks

N, STEPS, SIZE = 2, 30, 32
COMPARE = 8  # control steps compared one to one (contacts make the two integrators drift apart later)


@pytest.fixture(scope="module")
def rollouts():
    task = tasks.get_task("pick_block_left")
    cfg = sim_env.EnvConfig(image_size=SIZE)
    e = sim_env.make(task, cfg)
    keys = jax.random.split(jax.random.key(11), N)
    ekeys = jax.random.split(jax.random.key(12), N)
    state, obs = e.reset(keys)
    state2, _ = e.reset(keys)
    es = e.expert_init(ekeys, state)

    def body(carry, _):
        s, es = carry
        a, es = e.expert_act(es, s)
        s, o, d, ok = e.step(s, a)
        return (s, es), (a, o["proprio"], o["image"], s.data.qpos)

    (_, _), (acts, props, imgs, qposes) = jax.lax.scan(body, (state, es), None, length=STEPS)
    c = cpu_env.CpuEnv(task, N, image_size=SIZE, nthread=1)
    cobs0 = c.reset(keys)
    c_props, c_imgs, c_q = [], [], []
    for t in range(STEPS):
        _, _, _ = c.step(np.asarray(acts[t]))
        o = c._observe()
        c_props.append(o["proprio"]), c_imgs.append(o["image"]), c_q.append(c.qpos.copy())
    return dict(state=state, state2=state2, obs0=obs, cobs0=cobs0, props=np.asarray(props),
                c_props=np.stack(c_props), imgs=np.asarray(imgs), c_imgs=np.stack(c_imgs),
                q=np.asarray(qposes), c_q=np.stack(c_q), task=task)


@pytest.mark.slow
def test_reset_deterministic(rollouts):
    np.testing.assert_array_equal(rollouts["state"].data.qpos, rollouts["state2"].data.qpos)
    np.testing.assert_array_equal(rollouts["obs0"]["image"], rollouts["cobs0"]["image"])
    np.testing.assert_allclose(rollouts["obs0"]["proprio"], rollouts["cobs0"]["proprio"], atol=1e-6)


@pytest.mark.slow
def test_mjx_matches_mujoco_c(rollouts):
    info = sim_model.scene_info()
    # the arm follows the same commands: eef within 3 mm, fingers within 2 mm
    c = slice(0, COMPARE)
    np.testing.assert_allclose(rollouts["props"][c, :, :3], rollouts["c_props"][c, :, :3], atol=3e-3)
    np.testing.assert_allclose(rollouts["props"][c, :, 6:], rollouts["c_props"][c, :, 6:], atol=2e-3)
    a = info.free_qadr["block"]
    np.testing.assert_allclose(rollouts["q"][c, :, a:a + 3], rollouts["c_q"][c, :, a:a + 3], atol=3e-3)
    diff = np.abs(rollouts["imgs"][c].astype(int) - rollouts["c_imgs"][c].astype(int))
    assert (diff > 30).mean() < 0.02  # a few edge pixels may differ


@pytest.mark.slow
def test_mjx_gripper_grasps_and_lifts(rollouts):
    """MJX contacts really grasp: the expert lifts the block off the board in MJX as in C."""
    info = sim_model.scene_info()
    a = info.free_qadr["block"]
    for q in (rollouts["q"], rollouts["c_q"]):
        z = q[:, :, a + 2]  # [steps, envs]
        assert (z.max(0) > info.rest_z["block"] + 0.03).all(), z.max(0)


@pytest.mark.slow
def test_step_outputs(rollouts):
    assert rollouts["imgs"].shape == (STEPS, N, SIZE, SIZE, 3) and rollouts["imgs"].dtype == np.uint8
    assert rollouts["props"].shape == (STEPS, N, 8)


FAST_STEPS = 6


def test_fast_mjx_scan_follows_mujoco_c():
    """CI's slice: the MuJoCo C expert's first actions of one episode, replayed through the
    evaluator's real-MJX scan (rollout.run_batch_mjx: reset, controller, 25 MJX substeps per step,
    success, the ensembler), against the same actions on MuJoCo C. The policy is queried every
    step (act_temporal) and hands the proprio it sees to the host, so MJX's states are compared
    one to one: reset to 1e-6, then eef within 3 mm and fingers within 2 mm."""
    import dataclasses

    import jax.numpy as jnp

    from evla_jax.actions.registry import get_ensembler
    from evla_jax.evaluation import control, policy as P, rollout

    task = dataclasses.replace(tasks.get_task("real/pick_block_away"), max_steps=FAST_STEPS)
    keys = jax.random.split(jax.random.key(4), 1)
    acts, _, _ = P.record_expert_cpu(task, keys)  # "1 T 7", the expert closed loop on MuJoCo C
    seen = {}

    class Replay(P.ExpertPolicy):
        def __init__(self):
            super().__init__()
            self.cache_key = ("fast-mjx-replay", id(self))  # its own program: apply records into `seen`

        def batch_params(self, task, keys, backend):
            pad = np.zeros((acts.shape[0], self.chunk_len, 7), np.float32)
            return jnp.asarray(np.concatenate([acts, pad], 1))

        def apply(self, params, obs, ctx):
            jax.debug.callback(lambda t, p: seen.__setitem__(int(t), np.asarray(p)), ctx["t"], obs["proprio"])
            return super().apply(params, obs, ctx)

    res = rollout.run_batch_mjx(Replay(), [control.Group(get_ensembler("act_temporal"), 1)], task, 0, keys,
                                render=False)
    assert sorted(seen) == list(range(FAST_STEPS)) and res.length.tolist() == [FAST_STEPS]
    assert res.queries.tolist() == [FAST_STEPS]
    c = cpu_env.CpuEnv(task, 1, render=False, nthread=1)
    ref = [c.reset(keys)["proprio"]]
    for t in range(FAST_STEPS - 1):
        ref.append(c.step(acts[:, t])[0]["proprio"])
    c.close()
    mjx_p, c_p = np.stack([seen[t] for t in range(FAST_STEPS)]), np.stack(ref)
    np.testing.assert_allclose(mjx_p[0], c_p[0], atol=1e-6)
    np.testing.assert_allclose(mjx_p[:, :, :3], c_p[:, :, :3], atol=3e-3)
    np.testing.assert_allclose(mjx_p[:, :, 6:], c_p[:, :, 6:], atol=2e-3)
    moved = np.abs(c_p[-1, :, :3] - c_p[0, :, :3]).max()
    assert moved > 0.01, moved  # the arm really moved (well beyond the tolerance), so the check can fail


@pytest.mark.slow  # MJX compiles for minutes on a CPU
def test_one_mjx_program_for_every_task():
    """env.make for a second and a third task (other kinds, suites, objects) reuses the first
    task's executables: no compilation (jax.monitoring counts them), and a mixed batch runs too."""
    cfg = sim_env.EnvConfig(image_size=16)
    count = {"n": 0, "on": False}

    def listen(event, duration, **kw):
        if count["on"] and event == "/jax/core/compile/backend_compile_duration":
            count["n"] += 1

    jax.monitoring.register_event_duration_secs_listener(listen)
    keys = jax.random.split(jax.random.key(0), 2)

    def run(task):
        e = sim_env.make(task, cfg)
        s, _ = e.reset(keys)
        es = e.expert_init(keys, s)
        a, es = e.expert_act(es, s)
        s, obs, done, ok = e.step(s, a)
        return s, obs

    run(tasks.get_task("pick_block_left"))
    count["on"] = True
    try:
        run(tasks.get_task("ood_env/open_drawer"))
        s, obs = run([tasks.get_task("static_distractors/stack_block_on_block2"),
                      tasks.get_task("dynamic_distractor/pick_rock_right")])
    finally:
        count["on"] = False
    assert count["n"] == 0, f"{count['n']} compilations for new tasks"
    assert obs["image"].shape == (2, 16, 16, 3)
    assert s.task.kind.tolist() == [tasks.STACK, tasks.PICK_PLACE]
