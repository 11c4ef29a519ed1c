"""Scripted privileged experts: `expert_action(senv, state) -> int32[]`, one environment (vmap for batches).

They read the physics state (relations, what is held, start positions) and replan every step, so they recover
from physical failures (a slipped block, a wrong block grasped):
  tamp p1 (grasp X): put down whatever is held that is not X, unstack the top of X's stack, then pick X.
  tamp p2 (stack X on Y): clear X's and Y's stacks, pick X, place it on Y.
  push task 1: push the block to its partner; task 2: push every block to its colour's corner; task 3: push
  the side's blocks to the one nearest their centroid.
  manipulation: the task's own skill.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State

from emac_jax.envs.core import select
from emac_jax.envs.tabletop import physics, skills, tasks
from emac_jax.envs.tabletop.skill_env import SkillEnv

__all__ = ["expert_action", "id_lookup", "push_rule", "push_anchor"]


def id_lookup(senv: SkillEnv) -> np.ndarray:
    """int32[len(KINDS), N, max(N, 4)]: dictionary id of (kind, a, b), -1 where the entry does not exist."""
    n = senv.info.num_objects
    lut = -np.ones((len(skills.KINDS), n, max(n, 4)), np.int32)
    for idx, (k, a, b) in enumerate(senv.dictionary.table):
        lut[k, a, b] = idx
    return lut


def _tamp(senv: SkillEnv, state: State, lut: jax.Array) -> jax.Array:
    data = state.pipeline_state
    info = senv.info
    row = jnp.asarray(senv.tasks.rows)[state.info["task"]]
    fam, x, y = row[0], row[1], row[2]
    held = physics.held_object(data, info)
    top, _ = tasks.q4_stack(data, info)
    on = physics.on_top(data, info)
    clear = ~jnp.any(on, 0)
    region = jnp.where(physics.object_pos(data, info)[x, 0] > 0, 0, 2)  # put things down away from X
    K = skills.K
    h = jnp.maximum(held, 0)
    put_down = lut[K["place_table"], h, region]
    pick_top_x = lut[K["pick"], top[x], 0]
    pick_top_y = lut[K["pick"], top[y], 0]
    pick_x = lut[K["pick"], x, 0]
    place_xy = lut[K["place_on"], x, y]
    p1 = jnp.select([(held >= 0) & (held != x), ~clear[x]], [put_down, pick_top_x], pick_x)
    p2 = jnp.select(
        [held == x, held >= 0, ~clear[x], ~clear[y]],
        [jnp.where(clear[y], place_xy, put_down), put_down, pick_top_x, pick_top_y],
        pick_x,
    )
    return jnp.where(fam == 0, p1, p2)


def push_anchor(xy: jax.Array, mine: jax.Array) -> jax.Array:
    """int32[]: task 3's anchor, the side's block (`mine` bool[N]) nearest the side's centroid (xy float32[N, 2])."""
    cen = jnp.sum(jnp.where(mine[:, None], xy, 0.0), 0) / jnp.maximum(jnp.sum(mine), 1)
    return jnp.argmin(jnp.where(mine, jnp.linalg.norm(xy - cen, axis=-1), jnp.inf))


def push_rule(senv: SkillEnv, lut: jax.Array, fam, args, xy, pres, mine, anchor):
    """The pushing expert's choice for task family `fam` given block positions xy float32[N, 2]: `(action, moved,
    goal)`, the dictionary id (-1 if absent), the block it pushes and where the push aims (float32[2]).

    Task 1: push block args[0] to its partner args[1]. Task 2: colour c goes to corner c; push the block farthest
    from its corner. Task 3: push the side's (`mine`) block farthest from `anchor` to the anchor."""
    K = skills.K
    col = jnp.asarray(tasks.colour_ids(senv.info)) % 4
    corner = jnp.asarray(skills.CORNER_XY)[col]
    a, b = args[0], args[1]
    worst = jnp.argmax(jnp.where(pres, jnp.linalg.norm(xy - corner, axis=-1), -1.0))
    others = mine & (jnp.arange(senv.info.num_objects) != anchor)
    far = jnp.argmax(jnp.where(others, jnp.linalg.norm(xy - xy[anchor], axis=-1), -1.0))
    first, second = fam == 0, fam == 1
    act = jnp.select([first, second], [lut[K["push_to"], a, b], lut[K["push_corner"], worst, col[worst]]],
                     lut[K["push_to"], far, anchor])
    moved = jnp.select([first, second], [a, worst], far)
    goal = jnp.select([first, second], [xy[b], corner[worst]], xy[anchor])
    return act, moved, goal


def _push(senv: SkillEnv, state: State, lut: jax.Array) -> jax.Array:
    data = state.pipeline_state
    info = senv.info
    row = jnp.asarray(senv.tasks.rows)[state.info["task"]]
    xy = physics.object_pos(data, info)[:, :2]
    pres = physics.present(data, info)
    mine = pres & ((state.info["pos0"][:, 0] > 0) == (row[1] == 1))
    act, _, _ = push_rule(senv, lut, row[0], state.info["task_args"], xy, pres, mine, push_anchor(xy, mine))
    return act


def expert_action(senv: SkillEnv, state: State) -> jax.Array:
    """int32[]: the expert's next dictionary id for one environment's `state`."""
    lut = jnp.asarray(id_lookup(senv))
    if senv.domain == "tamp":
        act = _tamp(senv, state, lut)
    elif senv.domain == "push":
        act = _push(senv, state, lut)
    else:
        act = jnp.asarray(senv.tasks.rows)[state.info["task"], 1]
    return jnp.maximum(act, 0).astype(jnp.int32)


def rollout(senv: SkillEnv, rng: jax.Array, num_steps: int | None = None, policy=None):
    """Runs one episode of `policy(state) -> int32[]` (default: the expert) for `num_steps` skills (default
    `max_skill_steps`); the state freezes once done. Returns (success bool[], skills used int32[],
    skills that succeeded int32[])."""
    policy = policy or (lambda s: expert_action(senv, s))
    num_steps = num_steps or senv.config.max_skill_steps

    def body(carry, _):
        state, won, used, good = carry
        nxt = senv.step(state, policy(state))
        live = state.done == 0
        state = select(live, nxt, state)
        won = won | (live & nxt.info["task_success"])
        return (state, won, used + live, good + (live & nxt.info["skill_success"])), None

    s0 = senv.reset(rng)
    (_, won, used, good), _ = jax.lax.scan(body, (s0, jnp.bool_(False), jnp.int32(0), jnp.int32(0)), None,
                                           length=num_steps)
    return won, used, good
