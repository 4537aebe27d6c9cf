"""The previous renderer (`mjx.ray` per pixel, issue 18 replaced it), kept only so that
benchmarks/sim.py can time it beside evla_jax/sim/render.py in one process and report the pixel
difference old vs new. Not used by the env, collection or evaluation.
"""

from __future__ import annotations

import types

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from evla_jax.sim import layout as sim_layout, model as sim_model
from evla_jax.sim.render import BACKGROUND, FOVY, WRIST_OFFSET, ray_dirs, to_uint8  # noqa: F401

WRIST_FOVY = 80.0


def _normal(gtype, size, pl):
    """Outward normal in the geom frame at local point pl, per geom type."""
    sphere = pl / (jnp.linalg.norm(pl) + 1e-9)
    cap = pl - jnp.array([0.0, 0.0, 1.0]) * jnp.clip(pl[2], -size[1], size[1])
    cap = cap / (jnp.linalg.norm(cap) + 1e-9)
    r = jnp.abs(pl) / jnp.maximum(size, 1e-6)
    ax = jnp.argmax(r)
    box = jnp.zeros(3).at[ax].set(jnp.sign(pl[ax]))
    plane = jnp.array([0.0, 0.0, 1.0])
    return jnp.select(
        [gtype == int(mujoco.mjtGeom.mjGEOM_PLANE), gtype == int(mujoco.mjtGeom.mjGEOM_CAPSULE),
         gtype == int(mujoco.mjtGeom.mjGEOM_BOX)],
        [plane, cap, box], sphere)


def trace(mx: mjx.Model, geom_xpos, geom_xmat, cam_pos, cam_mat, dirs):
    """Ray-cast the pixels of one image: (dist [P], geom id [P], world dirs [P,3])."""
    d = types.SimpleNamespace(geom_xpos=geom_xpos, geom_xmat=geom_xmat)
    world = dirs @ cam_mat.T
    dist, gid = jax.vmap(lambda v: mjx.ray(mx, d, cam_pos, v))(world)
    return dist, gid, world


def shade(mx: mjx.Model, geom_xpos, geom_xmat, look: sim_layout.Appearance, cam_pos, dist, gid, world, flat=False):
    """Colours [P,3] in [0,1] for traced pixels."""
    hit = gid >= 0
    g = jnp.maximum(gid, 0)
    rgb = look.geom_rgb[g]
    if not flat:
        p = cam_pos + dist[:, None] * world
        R, x = geom_xmat[g], geom_xpos[g]
        pl = jnp.einsum("pji,pj->pi", R, p - x)
        nl = jax.vmap(_normal)(jnp.asarray(mx.geom_type)[g], jnp.asarray(mx.geom_size)[g], pl)
        n = jnp.einsum("pij,pj->pi", R, nl)
        n = jnp.where(jnp.sum(n * world, -1, keepdims=True) > 0, -n, n)
        lam = jnp.maximum(0.0, n @ look.light_dir)
        rgb = rgb * (look.ambient + look.light * lam)[:, None]
        info = sim_model.scene_info()
        textured = (g == info.geom_ids["board"]) | (g == info.geom_ids["table"])
        cell = jnp.floor(p[:, 0] / look.texture_period) + jnp.floor(p[:, 1] / look.texture_period)
        checker = jnp.mod(cell, 2.0)
        rgb = rgb * (1.0 - jnp.where(textured, look.texture * checker, 0.0))[:, None]
    return jnp.where(hit[:, None], rgb, jnp.asarray(BACKGROUND))


def render(mx: mjx.Model, geom_xpos, geom_xmat, look: sim_layout.Appearance, height: int, width: int,
           flat: bool = False):
    """One third-person image, uint8 [H, W, 3]. vmap over geom poses and `look` for a batch."""
    dirs = jnp.asarray(ray_dirs(height, width, FOVY))
    dist, gid, world = trace(mx, geom_xpos, geom_xmat, look.cam_pos, look.cam_mat, dirs)
    rgb = shade(mx, geom_xpos, geom_xmat, look, look.cam_pos, dist, gid, world, flat)
    return to_uint8(rgb).reshape(height, width, 3)


def wrist_camera(eef_p, eef_R):
    """Wrist camera pose from the eef pose: looks along the approach direction (-eef z)."""
    return eef_p + eef_R @ jnp.asarray(WRIST_OFFSET), eef_R


def render_wrist(mx, geom_xpos, geom_xmat, look, eef_p, eef_R, height: int, width: int):
    cam_p, cam_R = wrist_camera(eef_p, eef_R)
    dist, gid, world = trace(mx, geom_xpos, geom_xmat, cam_p, cam_R, jnp.asarray(ray_dirs(height, width, WRIST_FOVY)))
    rgb = shade(mx, geom_xpos, geom_xmat, look, cam_p, dist, gid, world)
    return to_uint8(rgb).reshape(height, width, 3)


def segmentation(mx, geom_xpos, geom_xmat, look, height: int, width: int):
    """Geom id per pixel ([H, W] int32, -1 for background) and depth along the ray (for tests)."""
    dirs = jnp.asarray(ray_dirs(height, width, FOVY))
    dist, gid, _ = trace(mx, geom_xpos, geom_xmat, look.cam_pos, look.cam_mat, dirs)
    return gid.reshape(height, width), dist.reshape(height, width)
