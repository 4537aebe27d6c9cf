"""The analytic ray caster against MuJoCo's own: C ray casting per pixel (geom ids, depth), and the
OpenGL renderer (segmentation, depth, flat colours) for the third-person and the wrist camera where
an OpenGL backend (OSMesa / EGL) is available; hand-computed intersections per primitive type."""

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
if len(sys.argv) > 5:  # move the camera: pos (3), quat (4), fovy
    c = np.array([float(x) for x in sys.argv[5:13]]); i = m.camera("phone").id
    m.cam_pos[i], m.cam_quat[i], m.cam_fovy[i] = c[:3], c[3:7], c[7]
    m.vis.map.znear = 0.001  # the fingers are 3-5 cm from the wrist camera
d = mujoco.MjData(m); d.qpos[:] = qpos; mujoco.mj_forward(m, d)
r = mujoco.Renderer(m, H, W)
r.enable_segmentation_rendering(); r.update_scene(d, camera="phone"); s = r.render()
seg = np.where(s[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), s[..., 0], -1)
m.light_active[:] = 0; m.vis.headlight.ambient[:] = 1.0; m.vis.headlight.diffuse[:] = 0.0
r2 = mujoco.Renderer(m, H, W); r2.update_scene(d, camera="phone")
np.savez(out, seg=seg, rgb=r2.render())
"""


def _gl_render(qpos, tmp_path, camera=()):
    """MuJoCo's OpenGL renderer in a subprocess (MUJOCO_GL must be set before mujoco is imported);
    camera: () for the scene's camera, or pos (3) + quat (4) + fovy to move it."""
    backend = os.environ.get("MUJOCO_GL", "osmesa")
    lib = {"osmesa": "OSMesa", "egl": "EGL", "glfw": "glfw"}.get(backend)
    require(lib is not None and ctypes.util.find_library(lib),
            f"no OpenGL backend library for MUJOCO_GL={backend!r} (lib{lib}): apt-get install libosmesa6")
    np.save(tmp_path / "qpos.npy", qpos)
    env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=os.environ.get("PYOPENGL_PLATFORM", backend))
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    r = subprocess.run([sys.executable, "-c", _GL_SCRIPT, str(tmp_path / "qpos.npy"), str(H), str(W),
                        str(tmp_path / "gl.npz"), *[repr(float(c)) for c in camera]], env=env, capture_output=True,
                       text=True, timeout=300)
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


def _wrist_state():
    """The expert's grasp approach: the eef 5 cm above the rock, so the wrist camera sees the fingers,
    the rock, the board and a distractor."""
    from evla_jax.sim import kinematics
    m = sim_model.load_model()
    info = sim_model.scene_info()
    task = tasks.get_task("static_distractors/pick_rock_left")
    lay = layout.sample_layout(jax.random.key(5), task)
    q = np.array(lay.qpos0)
    rock = q[info.free_qadr["rock"]:info.free_qadr["rock"] + 3]
    arm = kinematics.ik(jnp.asarray(rock + [0.0, 0.0, 0.05]), jnp.eye(3), jnp.asarray(layout.home_joints()), iters=50)
    q[list(info.arm_qadr)] = np.asarray(arm)
    d = mujoco.MjData(m)
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    return m, d, lay.appearance


def test_wrist_camera_matches_mujoco_opengl(tmp_path):
    m, d, look = _wrist_state()
    eef = m.site("eef").id
    p, R = d.site_xpos[eef].copy(), d.site_xmat[eef].reshape(3, 3).copy()
    cam_p, cam_R = (np.asarray(x) for x in render.wrist_camera(jnp.asarray(p), jnp.asarray(R)))
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, cam_R.ravel())
    gx, gm = jnp.asarray(d.geom_xpos), jnp.asarray(d.geom_xmat.reshape(-1, 3, 3))
    seg, _ = render.segmentation(None, gx, gm, look, H, W, cam_pos=jnp.asarray(cam_p), cam_mat=jnp.asarray(cam_R),
                                 fovy=render.WRIST_FOVY)
    seg = np.asarray(seg)
    info = sim_model.scene_info()
    assert {info.geom_ids[n] for n in ("finger_l", "finger_r", "rock", "board")} <= set(seg.ravel().tolist())
    gl_seg, gl_rgb = _gl_render(np.array(d.qpos), tmp_path, [*cam_p, *quat, render.WRIST_FOVY])
    assert (gl_seg == seg).mean() > 0.98
    # the wrist image of render_wrist: the camera from the arm's forward kinematics, flat colours
    from evla_jax.sim import kinematics
    qa = jnp.asarray(d.qpos[list(info.arm_qadr)], jnp.float32)
    fk_p, fk_R = kinematics.fk(qa)
    np.testing.assert_allclose(np.asarray(fk_p), p, atol=1e-4)
    ours = np.asarray(render.render_wrist(None, gx, gm, look, fk_p, fk_R, H, W, flat=True)).astype(float)
    same = (gl_seg == seg) & (seg >= 0)
    assert np.abs(ours - gl_rgb.astype(float))[same].mean() < 3.0


def _one_geom_scene(kind):
    """Poses of the scene with every geom far away except one at the origin, rotated."""
    G = sim_model.scene_info().ngeom
    gx = np.full((G, 3), 50.0, np.float32)
    gm = np.tile(np.eye(3, dtype=np.float32), (G, 1, 1))
    gid = sim_model.scene_info().geom_ids[kind]
    gx[gid] = 0.0
    c, s = np.cos(0.3), np.sin(0.3)
    gm[gid] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32)  # a yaw of 0.3 rad
    return gid, gx, gm


@pytest.mark.parametrize("kind", ["ball", "block", "mover"])
def test_primitive_depth_by_hand(kind):
    """A camera 0.5 m above one geom (yawed 0.3 rad) looking straight down: the centre pixel sees that
    geom at depth 0.5 - its top (sphere r, box half height, capsule along z: r + half length)."""
    gid, gx, gm = _one_geom_scene(kind)
    r, s1, s2 = (float(v) for v in sim_model.load_model().geom_size[gid])
    top = {"ball": r, "block": s2, "mover": r + s1}[kind]
    seg, dist = render.segmentation(None, jnp.asarray(gx), jnp.asarray(gm), layout.default_appearance(), 9, 9,
                                    cam_pos=jnp.array([0.0, 0.0, 0.5]), cam_mat=jnp.eye(3), fovy=10.0)
    assert int(seg[4, 4]) == gid
    np.testing.assert_allclose(float(dist[4, 4]), 0.5 - top, rtol=1e-5)
    assert int(seg[0, 0]) == -1  # a 10 degree view at 0.5 m: the corners see past a 2-12 cm geom


def test_cylinder_and_box_intersections_by_hand():
    """The cylinder (no geom of this scene uses one) and box routines on hand cases: a ray down the
    axis meets the cap at 1 - h, a ray from the side meets the wall at 1 - r, a ray that passes
    beside misses; a box rotated 90 degrees about z swaps its x and y extents."""
    I = jnp.eye(3)[None]
    x = jnp.zeros((1, 3))
    size = jnp.array([[0.1, 0.2, 0.0]])
    rays = jnp.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    origins = [jnp.array([0.0, 0.0, 1.0]), jnp.array([1.0, 0.0, 0.0]), jnp.array([1.0, 0.0, 0.25])]
    got = [float(render._hit_cylinder(list(o), [rays[i:i + 1, j] for j in range(3)], x, I, size)[0, 0])
           for i, o in enumerate(origins)]
    np.testing.assert_allclose(got[:2], [0.8, 0.9], rtol=1e-6)
    assert got[2] >= render._INF
    Rz = jnp.array([[[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]])
    box = jnp.array([[0.3, 0.1, 0.05]])
    t = render._hit_box([1.0, 0.0, 0.0], [jnp.array([-1.0]), jnp.array([0.0]), jnp.array([0.0])], x, Rz, box)
    np.testing.assert_allclose(float(t[0, 0]), 1.0 - 0.1, rtol=1e-6)  # world x sees the box's local y half size
