"""Suites, instructions, and every success predicate on hand-built states."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evla_jax.sim import kinematics, layout, model as sim_model, tasks


def test_suites():
    real = tasks.suite("real")
    assert len(real) == 12 and len({t.name for t in real}) == 12
    texts = {t.instruction for t in real}
    assert "pick up the ball and place it away from the robot" in texts
    assert {"open the drawer", "close the drawer", "stack the red block on the blue block"} <= texts
    for s in tasks.SUITES:
        assert all(t.max_steps > 0 and t.suite == s for t in tasks.suite(s))
    real_pairs = {(t.obj, t.kind, t.direction, t.base) for t in real}
    assert not real_pairs & {(t.obj, t.kind, t.direction, t.base) for t in tasks.suite("ood_tasks")}
    assert all(t.appearance for t in tasks.suite("ood_env"))
    assert tasks.get_task("static_distractors/open_drawer").distractors == "static"
    with pytest.raises(ValueError, match="suite"):
        tasks.suite("nope")
    with pytest.raises(ValueError, match="task"):
        tasks.get_task("real/pick_cat_up")


def _set(q, body, xyz):
    a = sim_model.scene_info().free_qadr[body]
    return q.at[a:a + 3].set(jnp.asarray(xyz, jnp.float32)).at[a + 3:a + 7].set(jnp.array([1.0, 0, 0, 0]))


def _base(open_fingers=True):
    info = sim_model.scene_info()
    q = jnp.asarray(sim_model.parked_qpos(), jnp.float32)
    q = q.at[jnp.asarray(info.arm_qadr)].set(jnp.asarray(layout.home_joints()))  # eef at (0.2, 0, 0.15)
    return q.at[jnp.asarray(info.finger_qadr)].set(sim_model.FINGER_OPEN if open_fingers else 0.02)


@pytest.mark.parametrize("direction", ["away", "left", "right"])
def test_pick_place_success(direction):
    info = sim_model.scene_info()
    task = tasks.get_task(f"pick_block_{direction}")
    start = jnp.array([0.18, 0.0])
    u = np.array(tasks.DIRECTIONS[direction])
    z = info.rest_z["block"]
    ok = _set(_base(), "block", [*(np.asarray(start) + 0.08 * u), z])
    assert tasks.success(task, start, ok)
    short = _set(_base(), "block", [*(np.asarray(start) + 0.03 * u), z])
    assert not tasks.success(task, start, short)
    wrong = _set(_base(), "block", [*(np.asarray(start) - 0.08 * u), z])
    assert not tasks.success(task, start, wrong)
    lifted = _set(_base(), "block", [*(np.asarray(start) + 0.08 * u), z + 0.05])
    assert not tasks.success(task, start, lifted)
    # still held: eef on the object with the fingers closed on it
    eef = np.asarray(kinematics.fk(jnp.asarray(layout.home_joints()))[0])
    held_q = _set(_base(open_fingers=False), "block", eef)
    assert tasks.held(held_q, "block") and not tasks.held(_set(_base(), "block", eef), "block")


def test_stack_success():
    info = sim_model.scene_info()
    task = tasks.get_task("stack_block_on_block2")
    zb = info.rest_z["block2"]
    on = _set(_set(_base(), "block2", [0.19, -0.06, zb]), "block", [0.195, -0.055, zb + 0.04])
    assert tasks.success(task, jnp.zeros(2), on)
    beside = _set(_set(_base(), "block2", [0.19, -0.06, zb]), "block", [0.19, 0.0, zb])
    assert not tasks.success(task, jnp.zeros(2), beside)
    hovering = _set(_set(_base(), "block2", [0.19, -0.06, zb]), "block", [0.19, -0.06, zb + 0.08])
    assert not tasks.success(task, jnp.zeros(2), hovering)


def test_drawer_success():
    info = sim_model.scene_info()
    op, cl = tasks.get_task("open_drawer"), tasks.get_task("close_drawer")
    for q, o, c in ((0.0, False, True), (0.03, False, False), (0.07, True, False)):
        s = _base().at[info.drawer_qadr].set(q)
        assert bool(tasks.success(op, jnp.zeros(2), s)) == o
        assert bool(tasks.success(cl, jnp.zeros(2), s)) == c


def test_layout_deterministic_and_clear():
    task = tasks.get_task("static_distractors/pick_rock_left")
    f = jax.jit(lambda k: layout.sample_layout(k, task))
    a, b, c = f(jax.random.key(3)), f(jax.random.key(3)), f(jax.random.key(4))
    np.testing.assert_array_equal(a.qpos0, b.qpos0)
    assert np.abs(np.asarray(a.qpos0 - c.qpos0)).max() > 1e-3
    # the target and the start are free of clutter; all distractors are on the board
    for lay in (a, c):
        for d in sim_model.DISTRACTORS:
            p = np.asarray(tasks.body_pos(lay.qpos0, d))
            assert abs(p[0] - 0.2) < 0.25 and abs(p[1]) < 0.5 and p[2] < 0.05
            assert np.linalg.norm(p[:2] - np.asarray(lay.target_xy)) > 0.05
            assert np.linalg.norm(p[:2] - np.asarray(lay.start_xy)) > 0.05


def test_task_spec_arrays():
    t = tasks.get_task("dynamic_distractor/pick_ball_left")
    sp = tasks.spec(t)
    assert int(sp.kind) == tasks.KINDS.index("pick_place") == tasks.PICK_PLACE
    assert sim_model.FREE_BODIES[int(sp.obj)] == "ball"
    np.testing.assert_array_equal(sp.direction, [0.0, 1.0])
    assert tasks.DISTRACTOR_MODES[int(sp.distractors)] == "dynamic" and not bool(sp.appearance)
    assert int(sp.max_steps) == t.max_steps
    st = tasks.spec(tasks.get_task("ood_tasks/stack_rock_on_block2"))
    assert (sim_model.FREE_BODIES[int(st.obj)], sim_model.FREE_BODIES[int(st.base)]) == ("rock", "block2")
    both = tasks.stack_specs([t, tasks.get_task("ood_env/close_drawer")])
    assert both.kind.tolist() == [tasks.PICK_PLACE, tasks.DRAWER_CLOSE] and both.appearance.tolist() == [False, True]
    assert tasks.batch_spec(t, 3).direction.shape == (3, 2)
    with pytest.raises(ValueError, match="envs"):
        tasks.batch_spec(both, 3)
    with pytest.raises(TypeError, match="tasks.Task"):
        tasks.spec("pick_ball_left")


def test_mixed_batch_layouts_equal_single_task_layouts():
    """One program, a batch mixing four kinds and three suites: each row is the layout its own
    task gives alone (same key), and the program compiled once for the two batches."""
    from evla_jax.sim import cpu_env

    names = ["pick_block_away", "static_distractors/stack_block_on_block2", "ood_env/open_drawer",
             "dynamic_distractor/close_drawer"]
    ts = [tasks.get_task(n) for n in names]
    keys = jax.random.split(jax.random.key(9), len(ts))
    reset = cpu_env._task_fns()[0]
    mixed = reset(keys, tasks.stack_specs(ts))
    size0 = reset._cache_size()
    for i, t in enumerate(ts):
        alone = reset(keys, tasks.batch_spec(t, len(ts)))
        for a, b in zip(jax.tree.leaves(mixed), jax.tree.leaves(alone)):
            np.testing.assert_array_equal(np.asarray(a)[i], np.asarray(b)[i])
    assert reset._cache_size() == size0  # four more tasks, no new executable
    info = sim_model.scene_info()
    q = np.asarray(mixed.qpos0)
    assert 0.0 <= q[2, info.drawer_qadr] <= 0.005 and 0.055 <= q[3, info.drawer_qadr] <= 0.075
    assert np.abs(np.asarray(mixed.mover_amp[3])).max() > 0 and np.abs(np.asarray(mixed.mover_amp[:3])).max() == 0
    look = mixed.appearance
    assert not np.allclose(look.geom_rgb[2], look.geom_rgb[0]) and np.allclose(look.geom_rgb[1], look.geom_rgb[0])


class _CompileCounter:
    """Counts XLA backend compilations (jax.monitoring's compile-duration event) while active."""

    EVENT = "/jax/core/compile/backend_compile_duration"

    def __init__(self):
        self.n, self.on = 0, False
        jax.monitoring.register_event_duration_secs_listener(self._listen)

    def _listen(self, event, duration, **kw):
        if self.on and event == self.EVENT:
            self.n += 1


_COUNTER = _CompileCounter()


def test_two_tasks_share_one_executable_on_the_cpu_path():
    """The CPU env's layout, success and expert programs: the first task compiles them, a second
    task of another kind, suite and object compiles nothing."""
    from evla_jax.sim import cpu_env

    def episode_start(name):
        env = cpu_env.CpuEnv(tasks.get_task(name), 2, render=False, nthread=1)
        try:
            env.reset(jax.random.split(jax.random.key(0), 2))
            env.expert_init(jax.random.split(jax.random.key(1), 2))
            env.step(env.expert_action())
        finally:
            env.close()

    episode_start("pick_rock_left")  # compiles (or finds) the programs for batch 2
    _COUNTER.n, _COUNTER.on = 0, True
    try:
        episode_start("ood_env/stack_block_on_block2")
        episode_start("dynamic_distractor/open_drawer")
    finally:
        _COUNTER.on = False
    assert _COUNTER.n == 0, f"{_COUNTER.n} compilations for two new tasks"
