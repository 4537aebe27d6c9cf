"""The training randomization of the scene's look (sim/layout.py, tasks.APPEARANCE_TRAIN*): every
parameter it draws lies outside the range ood_env draws it from, so the ood_env suite stays unseen;
ood_env's own episodes are unchanged by the training modes' existence; collection applies the mode."""

import dataclasses

import jax
import numpy as np
import pytest

from evla_jax.sim import kinematics, layout, model as sim_model, tasks

N = 256


def _looks(mode, seed=0, task="pick_block_away"):
    t = dataclasses.replace(tasks.get_task(task), appearance=mode)
    keys = jax.random.split(jax.random.key(seed), N)
    return jax.tree.map(np.asarray, jax.vmap(lambda k: layout.sample_layout(k, t))(keys).appearance)


def _params(look):
    """The drawn parameters of each look [N], in the units of layout.OOD_RANGES (independent of
    how layout.py draws them: recovered from the rendered-side values)."""
    base = jax.tree.map(np.asarray, layout.default_appearance())
    info = sim_model.scene_info()
    surf = [info.geom_ids[g] for g in ("board", "table", "floor", "cabinet")]
    other = [g for g in range(info.ngeom) if g not in surf]
    rgb_b, rgb = base.geom_rgb[other], look.geom_rgb[:, other]
    ok = (rgb_b > 0.1) & (rgb < 0.999) & (rgb > 0.001)  # not clipped: the scale is recoverable
    scale = np.where(ok, rgb / np.where(ok, rgb_b, 1.0), np.nan)
    rot = look.cam_mat @ base.cam_mat.T
    euler = np.asarray(kinematics.mat_to_euler(rot))
    return dict(scale=scale, surface=look.geom_rgb[:, surf], light=look.light, ambient=look.ambient,
                texture=look.texture, cam_offset=look.cam_pos - base.cam_pos, cam_rot=euler)


def _inside(x, lo_hi):
    lo, hi = lo_hi
    return (x >= lo - 1e-6) & (x <= hi + 1e-6)


def test_ood_env_draws_inside_its_documented_ranges():
    p, r = _params(_looks(tasks.APPEARANCE_OOD)), layout.OOD_RANGES
    s = p["scale"][np.isfinite(p["scale"])]
    assert s.size > 100 and _inside(s, r["geom_scale"]).all()
    assert _inside(p["surface"], r["surface_channel"]).all()
    for k in ("light", "ambient", "texture"):
        assert _inside(p[k], r[k]).all(), k
    assert _inside(p["cam_offset"], r["cam_offset"]).all()
    assert _inside(p["cam_rot"], r["cam_rot"]).all()


def test_training_looks_are_disjoint_from_ood_env():
    p, r = _params(_looks(tasks.APPEARANCE_TRAIN, seed=1)), layout.OOD_RANGES
    s = p["scale"][np.isfinite(p["scale"])]
    assert s.size > 100 and not _inside(s, (r["geom_scale"][0] + 1e-4, r["geom_scale"][1] - 1e-4)).any()
    # a surface colour: at least one channel outside ood_env's (which draws all three inside)
    assert (~_inside(p["surface"], r["surface_channel"])).any(axis=-1).all()
    assert not _inside(p["light"], r["light"]).any() and not _inside(p["ambient"], r["ambient"]).any()
    # texture: off (the default look's) or beyond ood_env's amplitudes
    assert ((p["texture"] == 0) | (p["texture"] > r["texture"][1])).all() and (p["texture"] > 0).mean() > 0.3
    # the camera: outside ood_env's cube of offsets and of rotations
    assert (np.abs(p["cam_offset"]).max(-1) > r["cam_offset"][1]).all()
    assert (np.abs(p["cam_rot"]).max(-1) > r["cam_rot"][1]).all()
    # and they vary: a randomization, not one fixed look
    assert np.std(p["light"]) > 0.1 and np.std(p["surface"][:, 0, 0]) > 0.2


def test_train_half_is_default_or_training_look_in_about_equal_parts():
    look, base = _looks(tasks.APPEARANCE_TRAIN_HALF, seed=2), jax.tree.map(np.asarray, layout.default_appearance())
    default = np.all(np.isclose(look.geom_rgb, base.geom_rgb), axis=(1, 2)) & np.isclose(look.light, base.light)
    assert 0.35 < default.mean() < 0.65
    assert (~_inside(look.light[~default], layout.OOD_RANGES["light"])).all()


def test_ood_env_episodes_do_not_depend_on_the_training_modes():
    """mode 1 draws its look from the layout key exactly as before the training modes: the look is
    layout._random_appearance of the same sub-key, the other modes' draws are not mixed in."""
    key = jax.random.key(11)
    got = layout.sample_layout(key, tasks.get_task("ood_env/pick_ball_right")).appearance
    want = layout._random_appearance(jax.random.split(key, 10)[9])
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    default = layout.sample_layout(key, tasks.get_task("pick_ball_right")).appearance
    for a, b in zip(jax.tree.leaves(default), jax.tree.leaves(layout.default_appearance())):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_collection_applies_the_configured_look_and_rejects_ood():
    from configs import sim as sim_configs
    from evla_jax.recipes import pipeline

    c = sim_configs.get_config("cpu")
    assert {int(t.appearance) for t in pipeline._collect_tasks(c)} == {tasks.APPEARANCE_DEFAULT}
    assert "appearance" not in pipeline.collect_record(c)  # datasets recorded before the option still match
    with c.collect.unlocked():
        c.collect.appearance = "train_half"
    got = pipeline._collect_tasks(c)
    assert {int(t.appearance) for t in got} == {tasks.APPEARANCE_TRAIN_HALF}
    assert [t.name for t in got] == sim_configs.CPU_TASKS.split(",")
    assert pipeline.collect_record(c)["appearance"] == "train_half"
    c.collect.appearance = "ood"
    with pytest.raises(ValueError, match="collect.appearance='ood'"):
        pipeline._collect_tasks(c)
    with pytest.raises(ValueError, match="appearance"):
        dataclasses.replace(tasks.get_task("pick_block_away"), appearance=7)
