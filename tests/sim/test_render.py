"""The ray-cast renderer against MuJoCo's own: C ray casting per pixel, and the OpenGL renderer
(segmentation, depth, flat colours) where an OpenGL backend (OSMesa / EGL) is installed (skipped
without one here; a failure in CI, which installs libosmesa6)."""

import ctypes.util
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from evla_jax.sim import layout, model as sim_model, render, tasks
from tests.require import require

H = W = 48


@pytest.fixture(scope="module")
def scene():
    m = sim_model.load_model()
    task = tasks.get_task("static_distractors/pick_rock_left")
    lay = layout.sample_layout(jax.random.key(5), task)
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(lay.qpos0)
    mujoco.mj_forward(m, d)
    mx = mjx.put_model(m)
    look = lay.appearance
    seg, dist = jax.jit(render.segmentation, static_argnums=(4, 5))(
        mx, d.geom_xpos, d.geom_xmat.reshape(-1, 3, 3), look, H, W)
    return m, d, mx, look, np.asarray(seg), np.asarray(dist)


def _cam(m):
    cam = m.camera("phone")
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, cam.quat)
    return np.array(cam.pos), R.reshape(3, 3)


def test_rays_match_mujoco_c(scene):
    m, d, _, _, seg, dist = scene
    pos, R = _cam(m)
    dirs = render.ray_dirs(H, W, float(m.cam_fovy[m.camera("phone").id])) @ R.T
    gid = np.zeros(1, np.int32)
    ref_id, ref_d = np.zeros(H * W, int), np.zeros(H * W)
    for i, v in enumerate(dirs.astype(np.float64)):
        ref_d[i] = mujoco.mj_ray(m, d, pos, v, None, 1, -1, gid)
        ref_id[i] = gid[0]
    agree = (ref_id == seg.ravel()).mean()
    assert agree > 0.995, agree
    both = (ref_id == seg.ravel()) & (ref_id >= 0)
    np.testing.assert_allclose(dist.ravel()[both], ref_d[both], rtol=1e-4, atol=1e-4)
    # the scene is really in view: the board, the arm and the task object all show
    ids = set(seg.ravel().tolist())
    info = sim_model.scene_info()
    assert {info.geom_ids["board"], info.geom_ids["rock"], info.geom_ids["palm"]} <= ids


_GL_SCRIPT = r"""
import sys, numpy as np, mujoco
from evla_jax.sim import model as sim_model
qpos, H, W, out = np.load(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
m = sim_model.load_model()
d = mujoco.MjData(m); d.qpos[:] = qpos; mujoco.mj_forward(m, d)
r = mujoco.Renderer(m, H, W)
r.enable_segmentation_rendering(); r.update_scene(d, camera="phone"); s = r.render()
seg = np.where(s[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), s[..., 0], -1)
m.light_active[:] = 0; m.vis.headlight.ambient[:] = 1.0; m.vis.headlight.diffuse[:] = 0.0
r2 = mujoco.Renderer(m, H, W); r2.update_scene(d, camera="phone")
np.savez(out, seg=seg, rgb=r2.render())
"""


def _gl_render(qpos, tmp_path):
    """MuJoCo's OpenGL renderer in a subprocess (MUJOCO_GL must be set before mujoco is imported)."""
    backend = os.environ.get("MUJOCO_GL", "osmesa")
    lib = {"osmesa": "OSMesa", "egl": "EGL", "glfw": "glfw"}.get(backend)
    require(lib is not None and ctypes.util.find_library(lib),
            f"no OpenGL backend library for MUJOCO_GL={backend!r} (lib{lib}): apt-get install libosmesa6")
    np.save(tmp_path / "qpos.npy", qpos)
    env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=os.environ.get("PYOPENGL_PLATFORM", backend))
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    r = subprocess.run([sys.executable, "-c", _GL_SCRIPT, str(tmp_path / "qpos.npy"), str(H), str(W),
                        str(tmp_path / "gl.npz")], env=env, capture_output=True, text=True, timeout=300)
    # the backend's library is there, so a failure (a broken context included) is a failure
    assert r.returncode == 0, f"MuJoCo's OpenGL renderer (MUJOCO_GL={backend}) failed:\n{r.stderr[-2000:]}"
    g = np.load(tmp_path / "gl.npz")
    return g["seg"], g["rgb"]


def test_matches_mujoco_opengl(scene, tmp_path):
    m, d, mx, look, seg, _ = scene
    gl_seg, gl_rgb = _gl_render(np.array(d.qpos), tmp_path)
    assert (gl_seg == seg).mean() > 0.98
    # flat colours: MuJoCo with only an ambient headlight of 1 draws each geom's rgba
    ours = np.asarray(render.render(mx, jnp.asarray(d.geom_xpos), jnp.asarray(d.geom_xmat.reshape(-1, 3, 3)),
                                    look, H, W, flat=True)).astype(float)
    same = (gl_seg == seg) & (seg >= 0)
    assert np.abs(ours - gl_rgb.astype(float))[same].mean() < 3.0  # 0..255 scale


def test_shaded_image_properties(scene):
    m, d, mx, look, seg, _ = scene
    img = np.asarray(render.render(mx, jnp.asarray(d.geom_xpos), jnp.asarray(d.geom_xmat.reshape(-1, 3, 3)),
                                   look, H, W))
    assert img.dtype == np.uint8 and img.shape == (H, W, 3)
    info = sim_model.scene_info()
    board = seg == info.geom_ids["board"]
    # the board faces the light: Lambert gives (ambient + light * n.l) * rgb on its top
    n_l = float(look.light_dir[2])
    expect = np.asarray(look.geom_rgb[info.geom_ids["board"]]) * (float(look.ambient) + float(look.light) * n_l)
    np.testing.assert_allclose(img[board].mean(0), np.clip(expect, 0, 1) * 255, atol=2.0)
    assert (img[seg < 0] == np.round(np.array(render.BACKGROUND) * 255)).all()
