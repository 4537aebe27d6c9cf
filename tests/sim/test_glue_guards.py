"""Glue between the task tables and the predicates/layouts that no other test pinned (issue 45):
a pick-and-place counts as placed only once the gripper has let go, and the dynamic-distractor
suite gets its moving body but none of the static suite's clutter. Each test fails on the one-line
bug named in its docstring (planted and checked by hand, see docs/reliability.md)."""

import jax
import jax.numpy as jnp
import numpy as np

from evla_jax.sim import kinematics, layout, model as sim_model, tasks


def _set(q, body, xyz):
    a = sim_model.scene_info().free_qadr[body]
    return q.at[a:a + 3].set(jnp.asarray(xyz, jnp.float32)).at[a + 3:a + 7].set(jnp.array([1.0, 0, 0, 0]))


def _arm_at(q, target):
    """The arm's joints moved (IK from home) so that the end effector is at `target`."""
    info = sim_model.scene_info()
    home = jnp.asarray(layout.home_joints(), jnp.float32)
    R = kinematics.fk(home)[1]
    joints = kinematics.ik(jnp.asarray(target, jnp.float32), R, home)
    return q.at[jnp.asarray(info.arm_qadr)].set(joints)


def _fingers(q, value):
    return q.at[jnp.asarray(sim_model.scene_info().finger_qadr)].set(value)


def test_a_block_at_its_target_still_in_the_closed_gripper_is_not_placed():
    """Bug guarded: `& not_held` dropped from `placed` in sim/tasks.py:success."""
    info = sim_model.scene_info()
    task = tasks.get_task("real/pick_block_left")
    start = jnp.array([0.2, -0.04])
    u = np.asarray(tasks.DIRECTIONS["left"])
    z = info.rest_z["block"]
    spot = np.array([*(np.asarray(start) + 0.08 * u), z])  # on the board, 8 cm along: the place

    @jax.jit
    def check(start, spot):  # one program: eagerly, each op would dispatch on its own
        q = _arm_at(_set(jnp.asarray(sim_model.parked_qpos(), jnp.float32), "block", spot), spot)
        holding, released = _fingers(q, 0.02), _fingers(q, sim_model.FINGER_OPEN)
        return (tasks.eef_pos(q), tasks.held(holding, "block"), tasks.held(released, "block"),
                tasks.success(task, start, released), tasks.success(task, start, holding))

    eef, held_h, held_r, placed_released, placed_holding = check(start, jnp.asarray(spot, jnp.float32))
    assert np.linalg.norm(np.asarray(eef) - spot) < 0.02  # the IK reached it
    assert bool(held_h) and not bool(held_r)
    assert bool(placed_released)  # let go at the target: placed
    assert not bool(placed_holding)  # still gripped: not yet placed


def test_the_dynamic_suite_has_its_mover_and_no_static_clutter():
    """Bug guarded: sim/layout.py placing the static clutter for the dynamic suite too (e.g.
    `sp.distractors == 1` written `sp.distractors >= 1`)."""
    parked = jnp.asarray(sim_model.parked_qpos(), jnp.float32)

    def distractor_x(q):
        return jnp.stack([tasks.body_pos(q, d)[0] for d in sim_model.DISTRACTORS])

    sample = jax.jit(lambda k, sp: layout.sample_layout(k, sp))  # one program: the spec is data
    for name in ("pick_ball_left", "open_drawer", "stack_block_on_block2"):
        for suite, clutter, moving in (("dynamic_distractor", False, True), ("static_distractors", True, False),
                                       ("real", False, False)):
            lay = sample(jax.random.key(5), tasks.spec(tasks.get_task(f"{suite}/{name}")))
            moved = np.abs(np.asarray(distractor_x(lay.qpos0) - distractor_x(parked))) > 0.5  # off the floor
            assert moved.all() == clutter and moved.any() == clutter, (suite, name, moved)
            assert (np.abs(np.asarray(lay.mover_amp)).max() > 0) == moving, (suite, name)
