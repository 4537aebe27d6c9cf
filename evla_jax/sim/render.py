"""The scene's renderer: analytic ray-primitive intersection, dense over pixels x geoms, then shading.

Why this renderer: it runs wherever JAX runs (the GPU for MJX, XLA CPU for the MuJoCo C path),
needs only geom poses (`geom_xpos` [G,3], `geom_xmat` [G,3,3]), so both physics paths give the
SAME image for the same state; MJX's own `mjx.render` needs MuJoCo Warp (warp-lang, ~150 MB),
which cannot travel to the GPU machine. It replaces `mjx.ray` per pixel (a generic ray caster that
tests every geom type for every geom) with code made for this scene: the geoms are grouped by type
once, from the model (`scene_geoms`), and each group is intersected in closed form for all pixels
at once: planes, spheres, capsules, boxes (slabs), convex meshes (their hull planes, which for a
vertex-only MJCF mesh are its faces), cylinders if a scene has them. Culling: a geom whose bounding
sphere lies wholly outside the camera's view frustum (parked bodies behind the camera, a wrist
camera's far side) is dropped before the per-pixel work (its distance is +inf).

tests/sim/test_render.py checks it against MuJoCo: `mj_ray` per pixel (geom ids and depth), and
the OpenGL renderer (segmentation, depth, flat colours) for the third-person and the wrist camera.

Shading: Lambert with one directional light plus ambient, analytic normals (plane, sphere,
capsule, box, cylinder; a mesh's face normal), an optional checker texture on the board and table
(OOD environments). No shadows, no specular. Pure functions, no state; nothing here steps physics.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from evla_jax.sim import layout as sim_layout, model as sim_model

BACKGROUND = (0.55, 0.60, 0.68)
WRIST_FOVY = 80.0
WRIST_OFFSET = (0.045, 0.0, 0.035)  # wrist camera in the eef frame: beside the palm, behind the pads
_T = mujoco.mjtGeom
_INF = 1e10  # "no hit" distance (finite so that min / argmin and products stay NaN-free)


def _camera_fovy() -> float:
    m = sim_model.load_model()
    return float(m.cam_fovy[m.camera("phone").id])


FOVY = _camera_fovy()


@dataclasses.dataclass(frozen=True)
class SceneGeoms:
    """The model's geoms grouped by type (static numpy): ids per group, sizes, mesh hull planes."""

    ngeom: int
    plane: np.ndarray  # geom ids
    sphere: np.ndarray
    capsule: np.ndarray
    cylinder: np.ndarray
    box: np.ndarray
    mesh: np.ndarray
    size: np.ndarray  # [G,3] geom_size
    rbound: np.ndarray  # [G] bounding-sphere radius (0 for an infinite plane)
    gtype: np.ndarray  # [G]
    hull: np.ndarray  # [n_mesh, K, 4] outward unit normal n and offset d (n.x <= d inside), per mesh geom
    mesh_slot: np.ndarray  # [G] row of `hull` for mesh geoms (0 otherwise)


def _hull_planes(m: mujoco.MjModel, gid: int) -> np.ndarray:
    """Face planes of a convex mesh in its geom frame ([K,4]: n, d), one per face, outward."""
    mid = m.geom_dataid[gid]
    v = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]].astype(np.float64)
    f = m.mesh_face[m.mesh_faceadr[mid]:m.mesh_faceadr[mid] + m.mesh_facenum[mid]]
    centre = v.mean(0)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    d = np.einsum("ki,ki->k", n, v[f[:, 0]])
    flip = d < n @ centre
    n[flip], d[flip] = -n[flip], -d[flip]
    if np.any(v @ n.T > d + 1e-6):
        raise ValueError(f"mesh geom {gid} is not convex: the renderer intersects meshes through their hull "
                         "planes; give MuJoCo only the vertices (it then builds the convex hull)")
    return np.concatenate([n, d[:, None]], 1)


@functools.lru_cache(maxsize=None)
def scene_geoms() -> SceneGeoms:
    m = sim_model.load_model()
    t = np.asarray(m.geom_type)
    known = {int(_T.mjGEOM_PLANE), int(_T.mjGEOM_SPHERE), int(_T.mjGEOM_CAPSULE), int(_T.mjGEOM_CYLINDER),
             int(_T.mjGEOM_BOX), int(_T.mjGEOM_MESH)}
    bad = [g for g in range(m.ngeom) if int(t[g]) not in known]
    if bad:
        raise ValueError(f"geoms {bad} have types {t[bad].tolist()}: the renderer draws planes, spheres, "
                         "capsules, cylinders, boxes and convex meshes; change the MJCF or add the type here")
    ids = lambda k: np.flatnonzero(t == int(k)).astype(np.int32)  # noqa: E731
    mesh = ids(_T.mjGEOM_MESH)
    hull = [_hull_planes(m, g) for g in mesh]
    K = max([len(h) for h in hull], default=1)
    # pad with copies of the first plane (a repeated plane changes nothing)
    hull = np.stack([np.concatenate([h, np.repeat(h[:1], K - len(h), 0)]) for h in hull]) if hull \
        else np.zeros((0, 1, 4))
    slot = np.zeros(m.ngeom, np.int32)
    slot[mesh] = np.arange(len(mesh))
    rb = np.array(m.geom_rbound, np.float64)
    plane = ids(_T.mjGEOM_PLANE)
    for g in plane:
        if m.geom_size[g, 0] > 0 and m.geom_size[g, 1] > 0:
            rb[g] = float(np.hypot(m.geom_size[g, 0], m.geom_size[g, 1]))
        else:
            rb[g] = 0.0  # infinite: never culled
    return SceneGeoms(ngeom=m.ngeom, plane=plane, sphere=ids(_T.mjGEOM_SPHERE), capsule=ids(_T.mjGEOM_CAPSULE),
                      cylinder=ids(_T.mjGEOM_CYLINDER), box=ids(_T.mjGEOM_BOX), mesh=mesh,
                      size=np.array(m.geom_size, np.float32), rbound=rb.astype(np.float32), gtype=t.astype(np.int32),
                      hull=hull.astype(np.float32), mesh_slot=slot)


def ray_dirs(height: int, width: int, fovy_deg: float) -> np.ndarray:
    """Unit ray directions in the camera frame ([H*W, 3]; camera looks along -z, y up, row 0 on top)."""
    t = np.tan(np.deg2rad(fovy_deg) / 2)
    u = ((np.arange(width) + 0.5) / width * 2 - 1) * t * width / height
    v = (1 - (np.arange(height) + 0.5) / height * 2) * t
    uu, vv = np.meshgrid(u, v)
    d = np.stack([uu, vv, -np.ones_like(uu)], -1).reshape(-1, 3)
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


# ---------------------------------------------------------------- intersections: geoms [K] x rays [P]
# Structure of arrays: a vector is a tuple of 3 arrays; geom quantities have shape [K,1], ray
# quantities [1,P] or [K,P]. Everything is elementwise, so XLA fuses each group into one loop that
# vectorises along the pixels (a [P,K,3] layout with reductions over the last axis was 3x slower).
# Each function returns the entry distance [K,P] (_INF for a miss) for the ray origin o and the
# world ray directions w.

def _col(a):
    return [a[..., i][:, None] for i in range(3)]


def _guard(x):
    return jnp.where(jnp.abs(x) < 1e-12, 1e-12, x)


def _frame(o, w, x, R):
    """Ray origin ([K,1] each) and directions ([K,P] each) in the frames of geoms x [K,3], R [K,3,3]."""
    rel = [o[j] - x[:, j] for j in range(3)]
    ol = [sum(R[:, j, i] * rel[j] for j in range(3))[:, None] for i in range(3)]
    dl = [sum(R[:, j, i][:, None] * w[j][None] for j in range(3)) for i in range(3)]
    return ol, dl


def _hit_sphere(o, w, c, r):
    oc = [(o[j] - c[:, j])[:, None] for j in range(3)]
    b = sum(oc[j] * w[j][None] for j in range(3))
    disc = b * b - (sum(v * v for v in oc) - (r * r)[:, None])
    t = -b - jnp.sqrt(jnp.maximum(disc, 0.0))
    return jnp.where((disc >= 0) & (t > 0), t, _INF)


def _hit_plane(o, w, x, R, size):
    ol, dl = _frame(o, w, x, R)
    t = -ol[2] / _guard(dl[2])
    sx, sy = size[:, 0:1], size[:, 1:2]
    inside = ((sx <= 0) | (jnp.abs(ol[0] + t * dl[0]) <= sx)) & ((sy <= 0) | (jnp.abs(ol[1] + t * dl[1]) <= sy))
    return jnp.where((t > 0) & (ol[2] > 0) & inside, t, _INF)  # seen from above only, as MuJoCo draws it


def _side(ol, dl, r, h):
    """Entry distance into the side of the finite cylinder |z| <= h, radius r, around local z."""
    a = dl[0] * dl[0] + dl[1] * dl[1]
    b = ol[0] * dl[0] + ol[1] * dl[1]
    c = ol[0] * ol[0] + ol[1] * ol[1] - r * r
    disc = b * b - a * c
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / jnp.maximum(a, 1e-12)
    z = ol[2] + t * dl[2]
    return jnp.where((disc >= 0) & (a > 1e-12) & (t > 0) & (jnp.abs(z) <= h), t, _INF)


def _hit_capsule(o, w, x, R, size):
    r, h = size[:, 0], size[:, 1]
    ol, dl = _frame(o, w, x, R)
    t = _side(ol, dl, r[:, None], h[:, None])
    for s in (-1.0, 1.0):  # the two end spheres, centred at +-h on the axis
        t = jnp.minimum(t, _hit_sphere(o, w, x + s * h[:, None] * R[:, :, 2], r))
    return t


def _hit_cylinder(o, w, x, R, size):
    r, h = size[:, 0:1], size[:, 1:2]
    ol, dl = _frame(o, w, x, R)
    t = _side(ol, dl, r, h)
    for s in (-1.0, 1.0):  # the flat caps at z = +-h, entered from outside
        tc = (s * h - ol[2]) / _guard(dl[2])
        px, py = ol[0] + tc * dl[0], ol[1] + tc * dl[1]
        ok = (tc > 0) & (px * px + py * py <= r * r) & (s * ol[2] > h)
        t = jnp.minimum(t, jnp.where(ok, tc, _INF))
    return t


def _hit_box(o, w, x, R, size):
    ol, dl = _frame(o, w, x, R)
    tmin, tmax = None, None
    for i in range(3):  # slabs
        inv = 1.0 / _guard(dl[i])
        s = size[:, i:i + 1]
        ta, tb = (-s - ol[i]) * inv, (s - ol[i]) * inv
        lo, hi = jnp.minimum(ta, tb), jnp.maximum(ta, tb)
        tmin = lo if tmin is None else jnp.maximum(tmin, lo)
        tmax = hi if tmax is None else jnp.minimum(tmax, hi)
    return jnp.where((tmax >= tmin) & (tmin > 0), tmin, _INF)


def _hit_mesh(o, w, x, R, hull):
    """Convex polytopes given by hull planes [K,F,4] (n.x <= d inside): entry = the last plane entered."""
    ol, dl = _frame(o, w, x, R)
    rows = []
    for k in range(hull.shape[0]):  # few meshes; the F planes of each are vectorised
        n, dd = hull[k, :, :3], hull[k, :, 3:4]
        num = dd - sum(n[:, i:i + 1] * ol[i][k] for i in range(3))  # [F,1]
        den = sum(n[:, i:i + 1] * dl[i][k][None] for i in range(3))  # [F,P]
        t = num / _guard(den)
        enter = jnp.max(jnp.where(den < 0, t, -_INF), 0)
        leave = jnp.min(jnp.where(den > 0, t, _INF), 0)
        out = jnp.any((jnp.abs(den) < 1e-12) & (num < 0), 0)
        rows.append(jnp.where((enter <= leave) & (enter > 0) & ~out, enter, _INF))
    return jnp.stack(rows)


def _visible(geoms: SceneGeoms, gx, cam_pos, cam_mat, fovy_deg, aspect):
    """[G] bool: the geom's bounding sphere reaches into the view frustum (infinite planes: always)."""
    c = (gx - cam_pos) @ cam_mat  # camera frame; the camera looks along -z
    r = jnp.asarray(geoms.rbound)
    ty = np.tan(np.deg2rad(fovy_deg) / 2)
    tx = ty * aspect
    depth = -c[:, 2]
    # signed distance outside the side planes x = +-tx * depth, y = +-ty * depth
    out_x = (jnp.abs(c[:, 0]) - tx * depth) / np.sqrt(1 + tx * tx)
    out_y = (jnp.abs(c[:, 1]) - ty * depth) / np.sqrt(1 + ty * ty)
    return ((depth > -r) & (out_x < r) & (out_y < r)) | (r <= 0)


def trace(geom_xpos, geom_xmat, cam_pos, cam_mat, dirs, fovy_deg: float, aspect: float = 1.0):
    """Ray-cast the pixels of one image: (dist [P] (-1 = background), geom id [P] (-1), world dirs [P,3])."""
    g = scene_geoms()
    dirs = np.asarray(dirs, np.float32)
    w = [sum(cam_mat[i, j] * dirs[:, j] for j in range(3)) for i in range(3)]  # [P] each
    o = [cam_pos[i] for i in range(3)]
    gx, gm, size = geom_xpos, geom_xmat, jnp.asarray(g.size)
    vis = _visible(g, gx, cam_pos, cam_mat, fovy_deg, aspect)
    parts, order = [], []
    for ids, fn in ((g.plane, lambda i: _hit_plane(o, w, gx[i], gm[i], size[i])),
                    (g.sphere, lambda i: _hit_sphere(o, w, gx[i], size[i, 0])),
                    (g.capsule, lambda i: _hit_capsule(o, w, gx[i], gm[i], size[i])),
                    (g.cylinder, lambda i: _hit_cylinder(o, w, gx[i], gm[i], size[i])),
                    (g.box, lambda i: _hit_box(o, w, gx[i], gm[i], size[i])),
                    (g.mesh, lambda i: _hit_mesh(o, w, gx[i], gm[i], jnp.asarray(g.hull)))):
        if len(ids):
            parts.append(jnp.where(vis[ids][:, None], fn(ids), _INF))  # culled geoms are never hit
            order.append(ids)
    # nearest hit: a float min over each group's rows, then the geom id as a float max over the rows
    # that reach it (XLA CPU vectorises float reductions over the geom axis; an argmin, a variadic
    # reduce, or integer keys ran 3-7x slower here)
    dist = functools.reduce(jnp.minimum, [jnp.min(t, 0) for t in parts])
    ids = [jnp.max(jnp.where(t == dist[None], jnp.asarray(i, jnp.float32)[:, None], -1.0), 0)
           for t, i in zip(parts, order)]
    hit = dist < 0.5 * _INF
    gid = jnp.where(hit, functools.reduce(jnp.maximum, ids), -1.0).astype(jnp.int32)
    return jnp.where(hit, dist, -1.0), gid, jnp.stack(w, -1)


def _normals(geoms: SceneGeoms, g, gtype, s, inv_s, pl, R):
    """World-frame outward unit normals (3 x [P]) at local points pl (3 x [P]) of geoms g [P] of types
    gtype [P], sizes s and their inverses inv_s (3 x [P]), frames R (R[i][j]: [P]). Only the types the
    scene has are computed; a sphere is a capsule of half-length 0 (one formula for both)."""
    is_ = lambda k: gtype == int(k)  # noqa: E731
    zero, one = jnp.zeros_like(pl[0]), jnp.ones_like(pl[0])
    h = jnp.where(is_(_T.mjGEOM_CAPSULE), s[1], 0.0)
    rnd = [pl[0], pl[1], pl[2] - jnp.clip(pl[2], -h, h)]
    k = jax.lax.rsqrt(sum(x * x for x in rnd) + 1e-18)
    nl = [c * k for c in rnd]  # spheres, capsules (and whatever type is left)
    if len(geoms.box):
        r = [jnp.abs(pl[i]) * inv_s[i] for i in range(3)]
        ax0, ax1 = (r[0] >= r[1]) & (r[0] >= r[2]), r[1] >= r[2]
        box = [jnp.where(ax0, jnp.sign(pl[0]), zero), jnp.where(~ax0 & ax1, jnp.sign(pl[1]), zero),
               jnp.where(~ax0 & ~ax1, jnp.sign(pl[2]), zero)]
        nl = [jnp.where(is_(_T.mjGEOM_BOX), b, n) for b, n in zip(box, nl)]
    if len(geoms.cylinder):
        kk = jax.lax.rsqrt(pl[0] * pl[0] + pl[1] * pl[1] + 1e-18)
        on_cap = jnp.abs(pl[2]) * inv_s[1] > jnp.sqrt(pl[0] ** 2 + pl[1] ** 2) * inv_s[0]
        cyl = [jnp.where(on_cap, zero, pl[0] * kk), jnp.where(on_cap, zero, pl[1] * kk),
               jnp.where(on_cap, jnp.sign(pl[2]), zero)]
        nl = [jnp.where(is_(_T.mjGEOM_CYLINDER), c, n) for c, n in zip(cyl, nl)]
    for m, gi in enumerate(geoms.mesh):  # the face the point lies on: the largest n.x - d (its index)
        hl = geoms.hull[m]
        top, best = None, None
        for f in range(hl.shape[0]):  # unrolled running max: elementwise, no gather until the end
            sd = sum(float(hl[f, i]) * pl[i] for i in range(3)) - float(hl[f, 3])
            if top is None:
                top, best = sd, jnp.zeros(sd.shape, jnp.int32)
            else:
                up = sd > top
                top, best = jnp.maximum(top, sd), jnp.where(up, f, best)
        nf = jnp.take(jnp.asarray(hl[:, :3]), best, axis=0, mode="clip")
        nl = [jnp.where(g == gi, nf[:, i], nl[i]) for i in range(3)]
    plane = is_(_T.mjGEOM_PLANE)
    nl = [jnp.where(plane, z, n) for z, n in zip((zero, zero, one), nl)]
    return [sum(R[i][j] * nl[j] for j in range(3)) for i in range(3)]


def shade(geom_xpos, geom_xmat, look: sim_layout.Appearance, cam_pos, dist, gid, world, flat=False):
    """Colours [P,3] in [0,1] for traced pixels (world: ray directions [P,3])."""
    geoms = scene_geoms()
    hit = gid >= 0
    g = jnp.maximum(gid, 0)
    # one gather from one table (XLA CPU is slow at many small gathers):
    # rgb 3, pos 3, frame 9, size 3, 1 / size 3, type 1
    inv = 1.0 / np.maximum(geoms.size, 1e-6)
    table = jnp.concatenate([look.geom_rgb, geom_xpos, geom_xmat.reshape(-1, 9), jnp.asarray(geoms.size),
                             jnp.asarray(inv, jnp.float32), jnp.asarray(geoms.gtype, jnp.float32)[:, None]], 1)
    v = jnp.take(table, g, axis=0, mode="clip")
    rgb = v[:, 0:3]
    if not flat:
        w = [world[:, i] for i in range(3)]
        p = [cam_pos[i] + dist * w[i] for i in range(3)]
        x = [v[:, 3 + i] for i in range(3)]
        R = [[v[:, 6 + 3 * i + j] for j in range(3)] for i in range(3)]
        rel = [p[j] - x[j] for j in range(3)]
        pl = [sum(R[j][i] * rel[j] for j in range(3)) for i in range(3)]
        n = _normals(geoms, g, jnp.round(v[:, 21]).astype(jnp.int32), [v[:, 15 + i] for i in range(3)],
                     [v[:, 18 + i] for i in range(3)], pl, R)
        away = sum(n[i] * w[i] for i in range(3)) > 0  # seen from behind (inside a geom): flip
        lam = jnp.maximum(0.0, jnp.where(away, -1.0, 1.0) * sum(n[i] * look.light_dir[i] for i in range(3)))
        rgb = rgb * (look.ambient + look.light * lam)[:, None]
        info = sim_model.scene_info()
        textured = (g == info.geom_ids["board"]) | (g == info.geom_ids["table"])
        cell = jnp.floor(p[0] / look.texture_period) + jnp.floor(p[1] / look.texture_period)
        checker = jnp.mod(cell, 2.0)
        rgb = rgb * (1.0 - jnp.where(textured, look.texture * checker, 0.0))[:, None]
    return jnp.where(hit[:, None], rgb, jnp.asarray(BACKGROUND))


def _check(mx, geom_xpos):
    ng = scene_geoms().ngeom
    if geom_xpos.shape[-2] != ng:
        raise ValueError(f"geom_xpos has {geom_xpos.shape[-2]} geoms, the scene {ng}: render poses of "
                         "evla_jax/sim/assets/scene.xml (model.load_model())")
    del mx  # kept in the signature for the callers; the geom tables come from the same MJCF


def _image(geom_xpos, geom_xmat, look, cam_pos, cam_mat, fovy, height, width, flat):
    dirs = ray_dirs(height, width, fovy)
    dist, gid, world = trace(geom_xpos, geom_xmat, cam_pos, cam_mat, dirs, fovy, width / height)
    rgb = shade(geom_xpos, geom_xmat, look, cam_pos, dist, gid, world, flat)
    return to_uint8(rgb).reshape(height, width, 3)


def render(mx, geom_xpos, geom_xmat, look: sim_layout.Appearance, height: int, width: int,
           flat: bool = False):
    """One third-person image, uint8 [H, W, 3]. vmap over geom poses and `look` for a batch.
    `mx` (an mjx.Model of the scene, or None) is not read: the geom tables come from the MJCF."""
    _check(mx, geom_xpos)
    return _image(geom_xpos, geom_xmat, look, look.cam_pos, look.cam_mat, FOVY, height, width, flat)


def wrist_camera(eef_p, eef_R):
    """Wrist camera pose from the eef pose: looks along the approach direction (-eef z)."""
    return eef_p + eef_R @ jnp.asarray(WRIST_OFFSET), eef_R


def render_wrist(mx, geom_xpos, geom_xmat, look, eef_p, eef_R, height: int, width: int, flat: bool = False):
    """The wrist camera's image, uint8 [H, W, 3] (camera from the eef pose: `wrist_camera`)."""
    _check(mx, geom_xpos)
    cam_p, cam_R = wrist_camera(eef_p, eef_R)
    return _image(geom_xpos, geom_xmat, look, cam_p, cam_R, WRIST_FOVY, height, width, flat)


def to_uint8(rgb):
    return jnp.clip(jnp.round(rgb * 255.0), 0, 255).astype(jnp.uint8)


def segmentation(mx, geom_xpos, geom_xmat, look, height: int, width: int, cam_pos=None, cam_mat=None,
                 fovy: float | None = None):
    """Geom id per pixel ([H, W] int32, -1 for background) and depth along the ray (-1 for background),
    for the third-person camera of `look` or a given camera (tests)."""
    _check(mx, geom_xpos)
    cam_pos = look.cam_pos if cam_pos is None else cam_pos
    cam_mat = look.cam_mat if cam_mat is None else cam_mat
    fovy = FOVY if fovy is None else fovy
    dist, gid, _ = trace(geom_xpos, geom_xmat, cam_pos, cam_mat, ray_dirs(height, width, fovy), fovy,
                         width / height)
    return gid.reshape(height, width), dist.reshape(height, width)
