"""The renderer after issue 41's CPU cuts (fewer normal formulas, rsqrt, the mesh face by index)
against the frozen renderer of cfd5be6 (benchmarks/render_prev.py): the same images, third person
and wrist, on layouts of four suites (the bounds are those sim.py's render stage reports)."""

import os
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from evla_jax.sim import kinematics, layout, model as sim_model, render, tasks

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "benchmarks"))
import render_prev  # noqa: E402


@pytest.mark.slow  # four renderer compiles: ~4 min on the shared 2-core CI machine under load
def test_new_renderer_matches_the_previous_one():
    m, info = sim_model.load_model(), sim_model.scene_info()
    d = mujoco.MjData(m)
    names = ["real/pick_rock_away", "static_distractors/pick_rock_left", "ood_env/open_drawer",
             "dynamic_distractor/stack_block_on_block2"]
    S = 32
    fns = {}
    for mod in (render, render_prev):
        fns[mod.__name__] = (jax.jit(lambda gx, gm, look, mod=mod: mod.render(None, gx, gm, look, S, S)),
                             jax.jit(lambda gx, gm, look, q, mod=mod: mod.render_wrist(None, gx, gm, look,
                                                                                     *kinematics.fk(q), S, S)))
    for i, n in enumerate(names):
        lay = layout.sample_layout(jax.random.key(200 + i), tasks.get_task(n))
        d.qpos[:] = np.asarray(lay.qpos0)
        d.mocap_pos[0] = np.asarray(layout.mover_pos(lay, 1.0))
        mujoco.mj_forward(m, d)
        args = (jnp.asarray(d.geom_xpos, jnp.float32), jnp.asarray(d.geom_xmat.reshape(-1, 3, 3), jnp.float32),
                lay.appearance)
        q = jnp.asarray(d.qpos[list(info.arm_qadr)], jnp.float32)
        for k in range(2):
            a = (args + (q,)) if k else args
            new = np.asarray(fns[render.__name__][k](*a)).astype(int)
            old = np.asarray(fns[render_prev.__name__][k](*a)).astype(int)
            diff = np.abs(new - old)
            assert diff.mean() < 0.5 and (diff.max(-1) > 30).mean() < 0.002, (n, k, diff.mean())
    seg, _ = render.segmentation(None, *args[:2], args[2], S, S)
    assert len(np.unique(np.asarray(seg))) > 5  # a real scene: many geoms in view, so the check can fail
