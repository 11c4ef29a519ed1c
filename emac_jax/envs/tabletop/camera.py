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


def _hit_plane(o, d, size):
    t = -o[..., 2] / jnp.where(jnp.abs(d[..., 2]) < 1e-12, 1e-12, d[..., 2])
    p = o + t[..., None] * d
    inf_x = size[:, None, 0] <= 0
    inf_y = size[:, None, 1] <= 0
    ok = (t > 1e-6) & (o[..., 2] > 0)  # drawn from its front side only
    ok &= inf_x | (jnp.abs(p[..., 0]) <= size[:, None, 0])
    ok &= inf_y | (jnp.abs(p[..., 1]) <= size[:, None, 1])
    return jnp.where(ok, t, _INF)


def _hit_sphere(o, d, size):
    r = size[:, None, 0]
    return _quadratic(jnp.sum(d * d, -1), jnp.sum(o * d, -1), jnp.sum(o * o, -1) - r * r)


def _hit_box(o, d, size):
    h = size[:, None, :]
    inv = 1.0 / jnp.where(jnp.abs(d) < 1e-12, 1e-12, d)
    t1 = (-h - o) * inv
    t2 = (h - o) * inv
    tn = jnp.max(jnp.minimum(t1, t2), -1)
    tf = jnp.min(jnp.maximum(t1, t2), -1)
    t = jnp.where(tn > 1e-6, tn, tf)
    return jnp.where((tf >= tn) & (tf > 1e-6), t, _INF)


def _hit_side(o, d, r, hl):
    """Infinite cylinder of radius r about z, clipped to |z| <= hl."""
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = o[..., 0] * d[..., 0] + o[..., 1] * d[..., 1]
    c = o[..., 0] ** 2 + o[..., 1] ** 2 - r * r
    t = _quadratic(jnp.maximum(a, 1e-12), b, c)
    z = o[..., 2] + t * d[..., 2]
    return jnp.where(jnp.abs(z) <= hl, t, _INF)


def _hit_capsule(o, d, size):
    r, hl = size[:, None, 0], size[:, None, 1]
    t = _hit_side(o, d, r, hl)
    for s in (-1.0, 1.0):
        oc = o - jnp.stack([jnp.zeros_like(hl), jnp.zeros_like(hl), s * hl], -1)
        t = jnp.minimum(t, _quadratic(jnp.sum(d * d, -1), jnp.sum(oc * d, -1), jnp.sum(oc * oc, -1) - r * r))
    return t


def _hit_cylinder(o, d, size):
    r, hl = size[:, None, 0], size[:, None, 1]
    t = _hit_side(o, d, r, hl)
    dz = jnp.where(jnp.abs(d[..., 2]) < 1e-12, 1e-12, d[..., 2])
    for s in (-1.0, 1.0):
        tc = (s * hl - o[..., 2]) / dz
        p = o + tc[..., None] * d
        ok = (tc > 1e-6) & (p[..., 0] ** 2 + p[..., 1] ** 2 <= r * r)
        t = jnp.minimum(t, jnp.where(ok, tc, _INF))
    return t


_HIT = {
    int(mujoco.mjtGeom.mjGEOM_PLANE): _hit_plane,
    int(mujoco.mjtGeom.mjGEOM_SPHERE): _hit_sphere,
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): _hit_capsule,
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): _hit_cylinder,
    int(mujoco.mjtGeom.mjGEOM_BOX): _hit_box,
}


def _normal(ty, q, size):
    """Local-frame unit normals float32[P, 3] at hit points q float32[P, 3] on geoms of type ty int32[P]."""
    r, hl = size[:, 0:1], size[:, 1:2]
    n_plane = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), q.shape)
    n_sphere = q
    n_caps = q - jnp.concatenate([jnp.zeros_like(q[:, :2]), jnp.clip(q[:, 2:3], -hl, hl)], -1)
    radial = jnp.sqrt(q[:, 0:1] ** 2 + q[:, 1:2] ** 2)
    cap = (jnp.abs(q[:, 2:3]) - hl) > (radial - r)
    n_cyl = jnp.where(cap, jnp.concatenate([jnp.zeros_like(q[:, :2]), jnp.sign(q[:, 2:3])], -1),
                      jnp.concatenate([q[:, :2], jnp.zeros_like(q[:, 2:3])], -1))
    rel = jnp.abs(q) / jnp.maximum(size, 1e-9)
    ax = jnp.argmax(rel, -1)
    n_box = jax.nn.one_hot(ax, 3) * jnp.sign(q)
    n = n_box
    for t, v in (
        (mujoco.mjtGeom.mjGEOM_PLANE, n_plane),
        (mujoco.mjtGeom.mjGEOM_SPHERE, n_sphere),
        (mujoco.mjtGeom.mjGEOM_CAPSULE, n_caps),
        (mujoco.mjtGeom.mjGEOM_CYLINDER, n_cyl),
    ):
        n = jnp.where((ty == int(t))[:, None], v, n)
    return n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-9)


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
    origin = cam_xpos[cam.cam_id]
    rmat = cam_xmat[cam.cam_id]
    dirs = jnp.asarray(cam.rays) @ rmat.T  # float32[P, 3] world
    pos = geom_xpos[ids]  # [Gv, 3]
    mat = geom_xmat[ids]  # [Gv, 3, 3]
    o_loc = jnp.einsum("gji,gj->gi", mat, origin[None] - pos)  # [Gv, 3]
    d_loc = jnp.einsum("gji,pj->gpi", mat, dirs)  # [Gv, P, 3]
    size = jnp.asarray(cam.size)
    ts = []
    for ty, a, b in cam.groups:
        if b > a:
            ts.append(_HIT[ty](jnp.broadcast_to(o_loc[a:b, None, :], d_loc[a:b].shape), d_loc[a:b], size[a:b]))
    p = cam.rays.shape[0]
    if not ts:
        t_all = jnp.full((1, p), _INF)
    else:
        t_all = jnp.concatenate(ts, 0)  # [Gv, P]
    k = jnp.argmin(t_all, 0)
    t = jnp.take_along_axis(t_all, k[None], 0)[0]
    hit = t < _INF / 2
    seg = jnp.where(hit, ids[k] if len(cam.geom_ids) else -1, -1)
    depth = jnp.where(hit, t, cam.zfar)
    gtype = jnp.asarray(np.concatenate([np.full(b - a, ty) for ty, a, b in cam.groups]).astype(np.int32))
    q = o_loc[k] + t[:, None] * d_loc[k, jnp.arange(p)]
    n_loc = _normal(gtype[k], jnp.where(hit[:, None], q, 0.0), size[k])
    n_world = jnp.einsum("pij,pj->pi", mat[k], n_loc)
    view = dirs / jnp.linalg.norm(dirs, axis=-1, keepdims=True)
    n_world = jnp.where(jnp.sum(n_world * view, -1, keepdims=True) > 0, -n_world, n_world)
    shade = 0.1 + 0.4 * jnp.abs(jnp.sum(n_world * view, -1))  # headlight: ambient + diffuse
    for li in range(cam.lights.shape[0]):
        ldir = jnp.asarray(cam.lights[li]) / np.linalg.norm(cam.lights[li])
        shade = shade + cam.diffuse[li] * jnp.maximum(0.0, -jnp.sum(n_world * ldir, -1))
    rgb = jnp.asarray(cam.rgb)[k] * jnp.clip(shade, 0.0, 1.0)[:, None]
    rgb = jnp.where(hit[:, None], rgb, 0.0)
    rgb = jnp.round(jnp.clip(rgb, 0, 1) * 255).astype(jnp.uint8)
    hw = (cam.height, cam.width)
    return rgb.reshape(hw + (3,)), depth.reshape(hw), seg.reshape(hw).astype(jnp.int32)


def render_data(cam: Camera, data) -> tuple[jax.Array, jax.Array, jax.Array]:
    """`render` on an `mjx.Data` (or `mujoco.MjData` with numpy arrays)."""
    return render(cam, data.geom_xpos, data.geom_xmat.reshape(-1, 3, 3), data.cam_xpos, data.cam_xmat.reshape(-1, 3, 3))
