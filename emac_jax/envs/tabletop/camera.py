"""A camera inside jit: RGB, depth and segmentation of primitive geoms by ray casting.

For every pixel a ray leaves the MJCF camera through the pixel centre (perspective, vertical field of view
`fovy`, aspect W/H, the MuJoCo/OpenGL convention: the camera looks along its -z axis, y up). Each ray is
intersected analytically with every visible geom (plane rectangle, box, sphere, capsule, cylinder) in the
geom's frame; the nearest hit gives the segmentation (geom id, -1 for background), the depth (distance along
the camera's viewing axis, as MuJoCo's depth renderer reports it) and the colour (the geom's rgba, Lambert
shaded by the model's directional lights plus the headlight).

Visible geoms are those of groups 0-2 (MuJoCo's default `geomgroup`) with non-zero alpha. One frame is
`render(cam, data)`; `jax.vmap` it over a batch of `mjx.Data`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

__all__ = ["Camera", "make_camera", "render"]

_INF = 1e9


@dataclasses.dataclass(frozen=True)
class Camera:
    """Static description of one camera and the scene's visible geoms (numpy, closed over by jit).

    Attributes:
      cam_id: MJCF camera id.
      height, width: image size in pixels.
      rays: float32[H*W, 3], ray directions in the camera frame (z = -1, so that t is depth).
      geom_ids: int32[Gv], the visible geoms, grouped by type (see `groups`).
      groups: tuple of (geom type, start, stop) slices of `geom_ids`.
      size: float32[Gv, 3], geom sizes; rgb: float32[Gv, 3], geom colours.
      lights: float32[L, 3] directions the directional lights shine to (world), with diffuse float32[L].
      zfar: depth reported for background pixels, m.
    """

    cam_id: int
    height: int
    width: int
    rays: np.ndarray
    geom_ids: np.ndarray
    groups: tuple
    size: np.ndarray
    rgb: np.ndarray
    lights: np.ndarray
    diffuse: np.ndarray
    zfar: float


_TYPES = tuple(
    int(t)
    for t in (
        mujoco.mjtGeom.mjGEOM_PLANE,
        mujoco.mjtGeom.mjGEOM_SPHERE,
        mujoco.mjtGeom.mjGEOM_CAPSULE,
        mujoco.mjtGeom.mjGEOM_CYLINDER,
        mujoco.mjtGeom.mjGEOM_BOX,
    )
)


def make_camera(model: mujoco.MjModel, camera: str | int = 0, height: int = 64, width: int | None = None) -> Camera:
    """Builds the static `Camera` for `model`'s camera `camera` at `height` x `width` pixels."""
    width = height if width is None else width
    if not (16 <= height <= 1024 and 16 <= width <= 1024):
        raise ValueError(f"image size {height}x{width} is out of range; use 16..1024 pixels per side")
    cam_id = model.camera(camera).id
    t = np.tan(np.deg2rad(model.cam_fovy[cam_id]) / 2)
    aspect = width / height
    xs = (2 * (np.arange(width) + 0.5) / width - 1) * t * aspect
    ys = (1 - 2 * (np.arange(height) + 0.5) / height) * t
    gx, gy = np.meshgrid(xs, ys)
    rays = np.stack([gx, gy, -np.ones_like(gx)], -1).reshape(-1, 3).astype(np.float32)
    ids, groups = [], []
    for ty in _TYPES:
        sel = [
            g for g in range(model.ngeom)
            if model.geom_type[g] == ty and model.geom_group[g] < 3 and model.geom_rgba[g, 3] > 0
        ]
        groups.append((int(ty), len(ids), len(ids) + len(sel)))
        ids += sel
    bad = [g for g in range(model.ngeom) if model.geom_type[g] not in _TYPES and model.geom_group[g] < 3]
    if bad:
        raise ValueError(f"geoms {bad} have types the camera cannot draw; use plane/sphere/capsule/cylinder/box")
    ids = np.array(ids, np.int32)
    dirl = [model.light_dir[i] for i in range(model.nlight) if int(model.light_type[i]) == int(mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)]
    dif = [model.light_diffuse[i, 0] for i in range(model.nlight) if int(model.light_type[i]) == int(mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)]
    return Camera(
        cam_id=cam_id,
        height=height,
        width=width,
        rays=rays,
        geom_ids=ids,
        groups=tuple(groups),
        size=model.geom_size[ids].astype(np.float32),
        rgb=model.geom_rgba[ids, :3].astype(np.float32),
        lights=np.array(dirl, np.float32).reshape(-1, 3),
        diffuse=np.array(dif, np.float32).reshape(-1),
        zfar=float(model.vis.map.zfar * model.stat.extent),
    )


def _quadratic(a, b, c):
    """Smallest root > 0 of a t^2 + 2 b t + c (inf when none): float32[...]."""
    disc = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    t0 = (-b - sq) / a
    t1 = (-b + sq) / a
    t = jnp.where(t0 > 1e-6, t0, jnp.where(t1 > 1e-6, t1, _INF))
    return jnp.where(disc >= 0, t, _INF)


# The ray tests below take vectors as (x, y, z) triples of arrays (structure of arrays): the ray origin o and the
# geom size s as float32[G, 1] each, the ray direction d as float32[G, P] each, all in the geom's frame; they
# return the hit distance t float32[G, P] (inf for a miss). A trailing axis of 3 would leave XLA's CPU backend
# nothing to vectorise over (it vectorises the minor axis) and cost a GPU strided loads.


def _nonzero(x):
    return jnp.where(jnp.abs(x) < 1e-12, 1e-12, x)


def _dot(u, v):
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def _rotate_back(rot, v):
    """R^T v for a rotation held as rows of entries, rot[j][i] = R[j, i]: a world vector in the frame of R."""
    return tuple(rot[0][i] * v[0] + rot[1][i] * v[1] + rot[2][i] * v[2] for i in range(3))


def _hit_plane(o, d, s):
    t = -o[2] / _nonzero(d[2])
    ok = (t > 1e-6) & (o[2] > 0)  # drawn from its front side only
    for i in (0, 1):  # a size of 0 is an infinite extent
        ok &= (s[i] <= 0) | (jnp.abs(o[i] + t * d[i]) <= s[i])
    return jnp.where(ok, t, _INF)


def _hit_sphere(o, d, s):
    return _quadratic(_dot(d, d), _dot(o, d), _dot(o, o) - s[0] * s[0])


def _hit_box(o, d, s):
    tn = tf = None
    for i in range(3):  # slabs
        inv = 1.0 / _nonzero(d[i])
        t1, t2 = (-s[i] - o[i]) * inv, (s[i] - o[i]) * inv
        lo, hi = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
        tn = lo if tn is None else jnp.maximum(tn, lo)
        tf = hi if tf is None else jnp.minimum(tf, hi)
    t = jnp.where(tn > 1e-6, tn, tf)
    return jnp.where((tf >= tn) & (tf > 1e-6), t, _INF)


def _hit_side(o, d, r, hl):
    """Infinite cylinder of radius r about z, clipped to |z| <= hl."""
    a = d[0] ** 2 + d[1] ** 2
    b = o[0] * d[0] + o[1] * d[1]
    c = o[0] ** 2 + o[1] ** 2 - r * r
    t = _quadratic(jnp.maximum(a, 1e-12), b, c)
    z = o[2] + t * d[2]
    return jnp.where(jnp.abs(z) <= hl, t, _INF)


def _hit_capsule(o, d, s):
    r, hl = s[0], s[1]
    t = _hit_side(o, d, r, hl)
    dd = _dot(d, d)
    for sign in (-1.0, 1.0):  # the end spheres
        oc = (o[0], o[1], o[2] - sign * hl)
        t = jnp.minimum(t, _quadratic(dd, _dot(oc, d), _dot(oc, oc) - r * r))
    return t


def _hit_cylinder(o, d, s):
    r, hl = s[0], s[1]
    t = _hit_side(o, d, r, hl)
    dz = _nonzero(d[2])
    for sign in (-1.0, 1.0):  # the end discs
        tc = (sign * hl - o[2]) / dz
        px, py = o[0] + tc * d[0], o[1] + tc * d[1]
        ok = (tc > 1e-6) & (px * px + py * py <= r * r)
        t = jnp.minimum(t, jnp.where(ok, tc, _INF))
    return t


_HIT = {
    int(mujoco.mjtGeom.mjGEOM_PLANE): _hit_plane,
    int(mujoco.mjtGeom.mjGEOM_SPHERE): _hit_sphere,
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): _hit_capsule,
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): _hit_cylinder,
    int(mujoco.mjtGeom.mjGEOM_BOX): _hit_box,
}


def _normal(ty, q, s):
    """Local-frame unit normals, a triple of float32[P], at hit points q (a triple of float32[P]) on geoms of
    type ty int32[P] and size s (a triple of float32[P])."""
    zero, one = jnp.zeros_like(q[0]), jnp.ones_like(q[0])
    r, hl = s[0], s[1]
    radial = jnp.sqrt(q[0] ** 2 + q[1] ** 2)
    cap = (jnp.abs(q[2]) - hl) > (radial - r)
    rel = jnp.stack([jnp.abs(q[i]) / jnp.maximum(s[i], 1e-9) for i in range(3)], 0)
    ax = jnp.argmax(rel, 0)
    n = tuple(jnp.where(ax == i, jnp.sign(q[i]), 0.0) for i in range(3))  # box: the face of the largest ratio
    for t, v in (
        (mujoco.mjtGeom.mjGEOM_PLANE, (zero, zero, one)),
        (mujoco.mjtGeom.mjGEOM_SPHERE, q),
        (mujoco.mjtGeom.mjGEOM_CAPSULE, (q[0], q[1], q[2] - jnp.clip(q[2], -hl, hl))),
        (mujoco.mjtGeom.mjGEOM_CYLINDER, (jnp.where(cap, zero, q[0]), jnp.where(cap, zero, q[1]),
                                          jnp.where(cap, jnp.sign(q[2]), zero))),
    ):
        n = tuple(jnp.where(ty == int(t), v[i], n[i]) for i in range(3))
    norm = jnp.maximum(jnp.sqrt(_dot(n, n)), 1e-9)
    return tuple(x / norm for x in n)


def _pick(k, table):
    """table[:, k]: float32[F, P] from table float32[F, G] and k int32[P], as G selects: a scene has tens of
    visible geoms at most, and XLA's CPU backend runs a gather one element at a time."""
    out = jnp.zeros(table.shape[:1] + k.shape, table.dtype)
    for g in range(table.shape[1]):
        out = jnp.where(k == g, table[:, g:g + 1], out)
    return out


def render(cam: Camera, geom_xpos: jax.Array, geom_xmat: jax.Array, cam_xpos: jax.Array, cam_xmat: jax.Array):
    """Renders one frame.

    Args:
      cam: the static `Camera`.
      geom_xpos: float32[ngeom, 3], geom_xmat: float32[ngeom, 3, 3] (from `mjx.Data`).
      cam_xpos: float32[ncam, 3], cam_xmat: float32[ncam, 3, 3].
    Returns:
      rgb uint8[H, W, 3], depth float32[H, W] (m along the view axis; `cam.zfar` for background),
      seg int32[H, W] (geom id, -1 for background).
    """
    ids = jnp.asarray(cam.geom_ids)
    n_geoms = len(cam.geom_ids)
    origin = cam_xpos[cam.cam_id]
    # Full float32 in the two small products: a GPU's default takes TF32 (a 10-bit mantissa) for them, which
    # flipped silhouette pixels and changed depth in half the pixels on an H200 (experiments/results/tabletop.md).
    hi = jax.lax.Precision.HIGHEST
    dirs = jnp.matmul(jnp.asarray(cam.rays), cam_xmat[cam.cam_id].T, precision=hi)  # float32[P, 3], world
    dw = tuple(dirs[:, j] for j in range(3))
    pos = geom_xpos[ids]  # [Gv, 3]
    mat = geom_xmat[ids]  # [Gv, 3, 3]
    o_loc = jnp.einsum("gji,gj->gi", mat, origin[None] - pos, precision=hi)  # [Gv, 3]
    size = jnp.asarray(cam.size)
    ts = []
    for ty, a, b in cam.groups:
        if b > a:
            d = _rotate_back([[mat[a:b, j, i, None] for i in range(3)] for j in range(3)], dw)  # in each geom's frame
            o = tuple(o_loc[a:b, i, None] for i in range(3))
            s = tuple(size[a:b, i, None] for i in range(3))
            ts.append(_HIT[ty](o, d, s))
    if not ts:
        rgb = jnp.zeros((cam.height, cam.width, 3), jnp.uint8)
        return rgb, jnp.full((cam.height, cam.width), cam.zfar), jnp.full((cam.height, cam.width), -1, jnp.int32)
    t_all = jnp.concatenate(ts, 0)  # [Gv, P]
    k = jnp.argmin(t_all, 0)
    t = jnp.min(t_all, 0)
    hit = t < _INF / 2
    gtype = np.concatenate([np.full(b - a, ty) for ty, a, b in cam.groups]).astype(np.float32)
    # What the shading needs of the nearest geom, per pixel: its rotation, the ray origin in its frame, its size,
    # colour, type and id.
    table = jnp.concatenate(
        [mat.reshape(n_geoms, 9), o_loc, size, jnp.asarray(np.c_[cam.rgb, gtype, cam.geom_ids])], 1).T
    row = _pick(k, table)  # [20, P]
    rot = [[row[3 * j + i] for i in range(3)] for j in range(3)]  # rot[j][i] = mat[k][j, i]
    d_loc = _rotate_back(rot, dw)
    q = tuple(jnp.where(hit, row[9 + i] + t * d_loc[i], 0.0) for i in range(3))
    n_loc = _normal(row[18].astype(jnp.int32), q, tuple(row[12 + i] for i in range(3)))
    n_world = [_dot(rot[i], n_loc) for i in range(3)]
    norm = jnp.sqrt(_dot(dw, dw))
    view = tuple(x / norm for x in dw)
    n_world = [jnp.where(_dot(n_world, view) > 0, -x, x) for x in n_world]
    shade = 0.1 + 0.4 * jnp.abs(_dot(n_world, view))  # headlight: ambient + diffuse
    for li in range(cam.lights.shape[0]):
        ldir = cam.lights[li] / np.linalg.norm(cam.lights[li])
        shade = shade + cam.diffuse[li] * jnp.maximum(0.0, -_dot(n_world, ldir))
    shade = jnp.clip(shade, 0.0, 1.0)
    rgb = jnp.stack([jnp.where(hit, row[15 + i] * shade, 0.0) for i in range(3)], -1)
    rgb = jnp.round(jnp.clip(rgb, 0, 1) * 255).astype(jnp.uint8)
    seg = jnp.where(hit, row[19].astype(jnp.int32), -1)
    depth = jnp.where(hit, t, cam.zfar)
    hw = (cam.height, cam.width)
    return rgb.reshape(hw + (3,)), depth.reshape(hw), seg.reshape(hw)


def render_data(cam: Camera, data) -> tuple[jax.Array, jax.Array, jax.Array]:
    """`render` on an `mjx.Data` (or `mujoco.MjData` with numpy arrays)."""
    return render(cam, data.geom_xpos, data.geom_xmat.reshape(-1, 3, 3), data.cam_xpos, data.cam_xmat.reshape(-1, 3, 3))
