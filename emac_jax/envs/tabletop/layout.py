"""Random initial scenes: which objects take part, where they stand, which are stacked (jittable).

Objects are placed on a jittered grid of cells (so that no two footprints overlap), or, for blocks, on top of a
clear block; cans stand or lie; in the manipulation domain one block may start inside the bowl and the drawer
may start open. Objects not in the episode are parked off the table.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from emac_jax.envs.tabletop.scene import PARK_X, SceneInfo

__all__ = ["sample_layout", "cells"]

_Q_UP = np.array([1.0, 0.0, 0.0, 0.0], np.float32)
_Q_LYING = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0], np.float32)  # 90 deg about x


def cells(info: SceneInfo) -> np.ndarray:
    """float32[C, 2]: the grid of candidate places (cell centres) of the scene."""
    if info.spec.drawer:
        xs, ys = np.arange(-0.24, 0.25, 0.12), np.array([-0.15, -0.03, 0.09])
        grid = np.array([(x, y) for y in ys for x in xs if not (x > 0.1 and y > -0.05)], np.float32)
    else:
        xs, ys = np.arange(-0.27, 0.28, 0.09), np.arange(-0.15, 0.13, 0.09)
        grid = np.array([(x, y) for y in ys for x in xs], np.float32)
    return grid


def sample_layout(rng: jax.Array, model_qpos0: jax.Array, info: SceneInfo, cfg: ml_collections.ConfigDict):
    """Samples an initial configuration.

    Args:
      rng: PRNG key.
      model_qpos0: float32[nq], the model's reference qpos (the drawer's value is overwritten).
      info: the scene's static indices.
      cfg: the domain config (`min_objects`, `max_objects`, `stack_prob`, `max_stack`, `upright_prob`,
        `in_bowl_prob`, `drawer_open_prob`).
    Returns:
      (qpos float32[nq], bowl_pos float32[K, 3], active bool[N]).
    """
    n = info.num_objects
    grid = jnp.asarray(cells(info))
    n_bowls = len(info.bowl_mocap)
    if grid.shape[0] < n + n_bowls:
        raise ValueError(f"the scene has {n} objects and {n_bowls} bowls but only {grid.shape[0]} cells")
    k_perm, k_cell, k_jit, k_num, k_stack, k_up, k_bowl, k_dr, k_yaw = jax.random.split(rng, 9)
    lo, hi = min(cfg.min_objects, n), min(cfg.max_objects, n)
    n_active = jax.random.randint(k_num, (), lo, hi + 1)
    perm = jax.random.permutation(k_perm, n)
    cell_perm = jax.random.permutation(k_cell, grid.shape[0])
    jitter = jax.random.uniform(k_jit, (n, 2), minval=-0.01, maxval=0.01)
    half = jnp.asarray(info.obj_half)
    is_can = jnp.asarray([o.kind == "can" for o in info.spec.objects])
    stand = jax.random.uniform(k_up, (n,)) < cfg.upright_prob
    lying = is_can & ~stand
    h = jnp.where(lying, half[:, 1], half[:, 2])  # world half height
    bowl_pos = jnp.concatenate([grid[cell_perm[n : n + n_bowls]], jnp.zeros((n_bowls, 1))], -1)
    into_bowl = (jax.random.uniform(k_bowl) < cfg.in_bowl_prob) & (n_bowls > 0)
    u_stack = jax.random.uniform(k_stack, (n, 2))

    pos = jnp.zeros((n, 3))
    clear = jnp.zeros((n,), bool)
    level = jnp.zeros((n,), jnp.int32)
    top = jnp.zeros((n,))
    for k in range(n):  # static: objects in the order `perm`
        i = perm[k]
        active = k < n_active
        cand = clear & ~is_can & (level < cfg.max_stack - 1) & ~is_can[i]
        j = jnp.argmax(jnp.where(cand, u_stack[:, 1], -1.0))
        do_stack = active & jnp.any(cand) & (u_stack[i, 0] < cfg.stack_prob)
        in_b = active & (k == 0) & into_bowl & ~is_can[i]
        xy_table = grid[cell_perm[k]] + jitter[i]
        xy_bowl = bowl_pos[0, :2] if n_bowls else xy_table
        xy = jnp.where(do_stack, pos[j, :2] + 0.3 * jitter[i], jnp.where(in_b, xy_bowl, xy_table))
        z = jnp.where(do_stack, top[j] + h[i] + 0.0005, h[i] + 0.0005 + jnp.where(in_b, 0.006, 0.0))
        park = jnp.stack([PARK_X + 0.2 * i, 0.0 * h[i], h[i] + 0.0005])
        p = jnp.where(active, jnp.concatenate([xy, z[None]]), park)
        pos = pos.at[i].set(p)
        top = top.at[i].set(p[2] + h[i])
        level = level.at[i].set(jnp.where(do_stack, level[j] + 1, 0))
        # j first: with no candidate j falls back to 0, and writing it after i would undo i == 0's own entry
        clear = clear.at[j].set(jnp.where(do_stack, False, clear[j])).at[i].set(active & ~in_b)
    active = jnp.zeros((n,), bool).at[perm].set(jnp.arange(n) < n_active)
    yaw = jax.random.uniform(k_yaw, (n,), minval=-0.3, maxval=0.3) * (cfg.domain == "push")
    q_yaw = jnp.stack([jnp.cos(yaw / 2), jnp.zeros(n), jnp.zeros(n), jnp.sin(yaw / 2)], -1)
    quat = jnp.where(lying[:, None], jnp.asarray(_Q_LYING)[None], q_yaw)
    qpos = jnp.asarray(model_qpos0)
    idx = jnp.asarray(info.obj_qadr)[:, None] + jnp.arange(7)[None, :]
    qpos = qpos.at[idx].set(jnp.concatenate([pos, quat], -1))
    if info.drawer_qadr >= 0:
        opened = jax.random.uniform(k_dr) < cfg.drawer_open_prob
        qpos = qpos.at[info.drawer_qadr].set(jnp.where(opened, 0.12, 0.0))
    return qpos, bowl_pos, active
