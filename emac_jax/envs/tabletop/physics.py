"""Jittable physics helpers on `mjx.Data`: object poses, the gripper controller (grasp, release, slip), and
geometric relations (on top of, inside a bowl, drawer open) read from the physics state.

Everything here is written for one environment; batch with `jax.vmap`. `info` is the static `SceneInfo`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from mujoco import mjx

from emac_jax.envs.tabletop.scene import PARK_X, TABLE_X, TABLE_Y, TIP_RADIUS, SceneInfo

__all__ = [
    "object_pos",
    "object_mat",
    "object_extent",
    "tip_pos",
    "held_object",
    "drawer_held",
    "drawer_opening",
    "apply_gripper",
    "control_step",
    "on_top",
    "in_bowl",
    "present",
    "resting",
    "upright",
]

WORKSPACE_LO = jnp.array([-TABLE_X, -TABLE_Y, TIP_RADIUS])
WORKSPACE_HI = jnp.array([TABLE_X, TABLE_Y, 0.35])
CAPTURE_XY = 0.012  # how far outside an object's footprint the tip may be and still grasp it, m
CAPTURE_Z = (-0.012, 0.015)  # tip bottom minus object top must lie in this range to grasp, m
SLIP_DIST = 0.045  # a held object further than this from its place under the tip slips out, m
HANDLE_OFFSET = jnp.array([0.0, -0.092, 0.015])
HANDLE_CAPTURE = 0.025


def object_pos(data: mjx.Data, info: SceneInfo) -> jax.Array:
    """float32[N, 3]: object centres (world)."""
    return data.xpos[info.obj_body]


def object_mat(data: mjx.Data, info: SceneInfo) -> jax.Array:
    """float32[N, 3, 3]: object rotation matrices (world)."""
    return data.xmat[info.obj_body]


def object_extent(data: mjx.Data, info: SceneInfo) -> jax.Array:
    """float32[N, 3]: world-axis half extents of each object's (rotated) collision box (full float32 on a GPU too,
    whose default matmul precision is TF32)."""
    return jnp.einsum("nij,nj->ni", jnp.abs(object_mat(data, info)), jnp.asarray(info.obj_half),
                      precision=jax.lax.Precision.HIGHEST)


def tip_pos(data: mjx.Data, info: SceneInfo) -> jax.Array:
    """float32[3]: the gripper tip's centre (the mocap target)."""
    return data.mocap_pos[info.gripper_mocap]


def held_object(data: mjx.Data, info: SceneInfo) -> jax.Array:
    """int32[]: index of the held object, or -1 when the gripper holds none."""
    act = data.eq_active[info.obj_eq]
    return jnp.where(jnp.any(act), jnp.argmax(act), -1).astype(jnp.int32)


def drawer_held(data: mjx.Data, info: SceneInfo) -> jax.Array:
    """bool[]: whether the gripper holds the drawer handle (False for scenes without a drawer)."""
    if info.drawer_eq < 0:
        return jnp.bool_(False)
    return data.eq_active[info.drawer_eq]


def drawer_opening(data: mjx.Data, info: SceneInfo) -> jax.Array:
    """float32[]: how far the drawer is pulled out, m (0 without a drawer)."""
    if info.drawer_qadr < 0:
        return jnp.float32(0.0)
    return data.qpos[info.drawer_qadr]


def present(data: mjx.Data, info: SceneInfo) -> jax.Array:
    """bool[N]: objects in the episode (not parked off the table)."""
    return object_pos(data, info)[:, 0] < PARK_X - 0.5


def _handle_pos(data: mjx.Data, info: SceneInfo) -> jax.Array:
    """float32[3]: the drawer handle's centre (world); the drawer slides along -y as it opens."""
    return jnp.asarray(info.drawer_pos) + HANDLE_OFFSET - jnp.array([0.0, 1.0, 0.0]) * drawer_opening(data, info)


def apply_gripper(data: mjx.Data, grip: jax.Array, info: SceneInfo) -> jax.Array:
    """Grasp, release and slip: returns the new `eq_active` (bool[neq]).

    A closing gripper (`grip` True) that holds nothing grasps the highest object whose top is just under the
    tip and whose footprint (plus `CAPTURE_XY`) contains it, or else the drawer handle within
    `HANDLE_CAPTURE`; nothing in reach means nothing is grasped. An open gripper releases everything. A held
    object pulled more than `SLIP_DIST` away from its place under the tip (it hit something, was dragged)
    slips out.
    """
    tip = tip_pos(data, info)
    pos = object_pos(data, info)
    ext = object_extent(data, info)
    top = pos[:, 2] + ext[:, 2]
    gap = tip[2] - TIP_RADIUS - top
    inside = jnp.all(jnp.abs(tip[:2] - pos[:, :2]) < ext[:, :2] + CAPTURE_XY, axis=-1)
    ok = inside & (gap > CAPTURE_Z[0]) & (gap < CAPTURE_Z[1]) & present(data, info)
    best = jnp.argmax(jnp.where(ok, top, -jnp.inf))
    any_ok = jnp.any(ok)
    eq = data.eq_active
    held = held_object(data, info)
    holding = (held >= 0) | drawer_held(data, info)
    n = info.num_objects
    new_obj = jnp.where(holding, eq[info.obj_eq], any_ok & (jnp.arange(n) == best))
    # Slip: distance from where the weld wants the held object.
    want = tip[None, :] - jnp.stack([jnp.zeros(n), jnp.zeros(n), jnp.asarray(info.tip_offset)], -1)
    slipped = jnp.linalg.norm(pos - want, axis=-1) > SLIP_DIST
    new_obj = new_obj & ~slipped & grip
    eq = eq.at[info.obj_eq].set(new_obj)
    if info.drawer_eq >= 0:
        near = jnp.linalg.norm(tip - _handle_pos(data, info)) < HANDLE_CAPTURE
        d_new = jnp.where(holding, eq[info.drawer_eq], near & ~any_ok) & grip
        eq = eq.at[info.drawer_eq].set(d_new)
    return eq


def control_step(
    model: mjx.Model, data: mjx.Data, target: jax.Array, grip: jax.Array, info: SceneInfo, n_substeps: int
) -> mjx.Data:
    """One control step: set the gripper target (clipped to the workspace), update grasps, and run
    `n_substeps` physics steps.

    Args:
      target: float32[3], desired tip position (world).
      grip: bool[], close (True) or open the gripper.
    Returns:
      the `mjx.Data` after `n_substeps` calls of `mjx.step`.
    """
    target = jnp.clip(target, WORKSPACE_LO, WORKSPACE_HI)
    data = data.replace(mocap_pos=data.mocap_pos.at[info.gripper_mocap].set(target))
    data = data.replace(eq_active=apply_gripper(data, grip, info))

    def body(d, _):
        return mjx.step(model, d), None

    data, _ = jax.lax.scan(body, data, None, length=n_substeps)
    return data


def on_top(data: mjx.Data, info: SceneInfo, tol: float = 0.012) -> jax.Array:
    """bool[N, N]: `on_top[i, j]` when object i rests directly on object j (i's bottom at j's top and their
    footprints overlapping at i's centre)."""
    pos = object_pos(data, info)
    ext = object_extent(data, info)
    bottom = pos[:, 2] - ext[:, 2]
    top = pos[:, 2] + ext[:, 2]
    touch = jnp.abs(bottom[:, None] - top[None, :]) < tol
    over = jnp.all(jnp.abs(pos[:, None, :2] - pos[None, :, :2]) < ext[None, :, :2] + 0.25 * ext[:, None, :2], -1)
    n = info.num_objects
    pr = present(data, info)
    return touch & over & ~jnp.eye(n, dtype=bool) & pr[:, None] & pr[None, :]


def in_bowl(data: mjx.Data, info: SceneInfo) -> jax.Array:
    """bool[N, K]: object i's centre lies over bowl k's floor, below its rim plus the object's height."""
    if len(info.bowl_mocap) == 0:
        return jnp.zeros((info.num_objects, 0), bool)
    pos = object_pos(data, info)
    ext = object_extent(data, info)
    bowl = data.mocap_pos[info.bowl_mocap]
    inside = jnp.all(jnp.abs(pos[:, None, :2] - bowl[None, :, :2]) < jnp.asarray(info.bowl_half), -1)
    low = (pos[:, None, 2] - ext[:, None, 2]) < bowl[None, :, 2] + 0.02
    return inside & low & present(data, info)[:, None]


def resting(data: mjx.Data, info: SceneInfo, vtol: float = 0.05) -> jax.Array:
    """bool[N]: the object moves slower than `vtol` m/s and is not held."""
    dadr = jnp.asarray(info.obj_dadr)
    v = data.qvel[dadr[:, None] + jnp.arange(3)[None, :]]
    held = held_object(data, info)
    return (jnp.linalg.norm(v, axis=-1) < vtol) & (jnp.arange(info.num_objects) != held)


def upright(data: mjx.Data, info: SceneInfo) -> jax.Array:
    """bool[N]: the object's local z axis points up within 30 degrees."""
    return object_mat(data, info)[:, 2, 2] > 0.866
