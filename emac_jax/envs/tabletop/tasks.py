"""Tasks per domain (text, sampling, success from physics) and the question labels (embodied VQA q1-q4,
manipulation affordance and failure detection), all computed from the physics state.

Task table rows are `(family, a, b)`:
  tamp:          family 0 = p1 "how to grasp the X ?", family 1 = p2 "how to stack the X on the Y ?".
  push:          family 0 = task 1 (block closest to corner a to the other block of its colour),
                 family 1 = task 2 (sort the blocks by colours into corners), family 2 = task 3 (push the blocks
                 on side a (0 left, 1 right) together without bringing over any from the other side).
  manipulation:  family 0 = one RT-1 skill, `a` its action-dictionary id.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from emac_jax.envs.tabletop import physics, skills
from emac_jax.envs.tabletop.scene import TABLE_X, SceneInfo
from emac_jax.envs.tabletop.text import encode

__all__ = ["TaskTable", "make_tasks", "sample_task", "task_success", "q1_region", "q2_on_top", "q3_feasible",
           "q4_stack", "affordance", "TASK_LEN"]

TASK_LEN = 40
CORNER_NAMES = ("top left", "top right", "bottom left", "bottom right")
# pushing success: blocks "together" within PUSH_TOUCH m centre to centre (tasks 1, 3), "in the corner" within
# PUSH_CORNER m of it (task 2)
PUSH_TOUCH, PUSH_CORNER = 0.1, 0.16


@dataclasses.dataclass(frozen=True)
class TaskTable:
    """`rows`: int32[T, 3] (family, a, b); `tokens`: int32[T, TASK_LEN]; `lengths`: int32[T]; `texts`."""

    rows: np.ndarray
    tokens: np.ndarray
    lengths: np.ndarray
    texts: tuple[str, ...]


def make_tasks(info: SceneInfo, domain: str, dictionary: skills.ActionDictionary) -> TaskTable:
    names = [o.name for o in info.spec.objects]
    n = len(names)
    rows, texts = [], []
    if domain == "tamp":
        for i in range(n):
            rows.append((0, i, 0))
            texts.append(f"how to grasp the {names[i]} ?")
        for i in range(n):
            for j in range(n):
                if i != j:
                    rows.append((1, i, j))
                    texts.append(f"how to stack the {names[i]} on the {names[j]} ?")
    elif domain == "push":
        for c, cn in enumerate(CORNER_NAMES):
            rows.append((0, c, 0))
            texts.append(f"there is a block that is closest to the {cn} corner . push that block to the other "
                         "block of the same color .")
        rows.append((1, 0, 0))
        texts.append("how to sort the blocks by colors into corners ?")
        for s, (a, b) in enumerate((("left", "right"), ("right", "left"))):
            rows.append((2, s, 0))
            texts.append(f"how to push all the blocks that are on the {a} side together , without bringing over "
                         f"any of the blocks that are on the {b} side ?")
    else:
        for k, t in enumerate(dictionary.texts):
            rows.append((0, k, 0))
            texts.append(t)
    toks = np.stack([encode(t, TASK_LEN) for t in texts])
    lens = np.array([len(encode(t)) for t in texts], np.int32)
    return TaskTable(np.array(rows, np.int32), toks, lens, tuple(texts))


# ------------------------------------------------------------------------------------------------- relations
def q1_region(data: mjx.Data, info: SceneInfo) -> jax.Array:
    """int32[N]: q1, each object's third of the table (0 left, 1 centre, 2 right)."""
    x = physics.object_pos(data, info)[:, 0]
    return jnp.clip(jnp.floor((x + TABLE_X) / (2 * TABLE_X / 3)), 0, 2).astype(jnp.int32)


def q2_on_top(data: mjx.Data, info: SceneInfo) -> jax.Array:
    """bool[N, N]: q2, `[i, j]` when object i is on top of object j (directly)."""
    return physics.on_top(data, info)


def q4_stack(data: mjx.Data, info: SceneInfo) -> tuple[jax.Array, jax.Array]:
    """q4: (top int32[N], count int32[N]): the top block of each object's stack and how many blocks it has."""
    on = q2_on_top(data, info)
    n = info.num_objects
    pres = physics.present(data, info)
    # above[i]: the block resting on i (or -1).
    has_above = jnp.any(on, 0)
    above = jnp.where(has_above, jnp.argmax(on, 0), -1)
    has_below = jnp.any(on, 1)
    below = jnp.where(has_below, jnp.argmax(on, 1), -1)
    top = jnp.arange(n)
    base = jnp.arange(n)
    for _ in range(n):
        top = jnp.where(above[top] >= 0, above[top], top)
        base = jnp.where(below[base] >= 0, below[base], base)
    # count: blocks whose base is the same as mine.
    count = jnp.sum((base[None, :] == base[:, None]) & pres[None, :], -1)
    return top.astype(jnp.int32), jnp.where(pres, count, 0).astype(jnp.int32)


def q3_feasible(data: mjx.Data, info: SceneInfo, table: jax.Array, plan: jax.Array) -> jax.Array:
    """bool[]: q3, whether the TAMP plan (int32[P] action ids, -1 padding) can be executed from this state,
    by the skills' symbolic preconditions over the relations read from physics (pick needs an empty hand and a
    clear present block; place X on Y needs X held and Y clear; place on the table needs X held)."""
    on = q2_on_top(data, info)
    pres = physics.present(data, info)
    held = physics.held_object(data, info)
    n = info.num_objects

    def step(carry, act):
        on, held, ok = carry
        valid = act >= 0
        kind, a, b = table[jnp.maximum(act, 0)]
        clear = ~jnp.any(on, 0) & pres & (jnp.arange(n) != held)
        pick = kind == skills.K["pick"]
        p_on = kind == skills.K["place_on"]
        p_tab = kind == skills.K["place_table"]
        can = jnp.select(
            [pick, p_on, p_tab],
            [(held < 0) & clear[a], (held == a) & clear[b] & (a != b), held == a],
            False,
        )
        on2 = jnp.where(pick, on.at[a].set(False), on)
        on2 = jnp.where(p_on, on2.at[a, b].set(True), on2)
        held2 = jnp.where(pick, a, jnp.where(p_on | p_tab, -1, held))
        return (jnp.where(valid, on2, on), jnp.where(valid, held2, held), ok & (can | ~valid)), None

    (_, _, ok), _ = jax.lax.scan(step, (on, held, jnp.bool_(True)), plan)
    return ok


def affordance(data: mjx.Data, info: SceneInfo, table: jax.Array) -> jax.Array:
    """bool[A]: "can the policy do <skill> here?" for every dictionary entry, from the physics state: the
    arguments are possible and the skill's precondition holds (objects to move are clear and not held by a
    closed drawer; upright needs a lying can, knock over a standing one; open needs a closed drawer, close an
    open one; into the drawer needs it open; pick from R needs the object in R)."""
    cont = skills.containment(data, info)
    on = physics.on_top(data, info)
    clear = ~jnp.any(on, 0)
    up = physics.upright(data, info)
    opening = physics.drawer_opening(data, info)
    is_open = opening > 0.05
    K = skills.K

    def one(entry):
        kind, a, b = entry[0], entry[1], entry[2]
        ok = skills.possible(data, info, entry, cont)
        movable = clear[a] & ~(cont[a, 1] & ~is_open)
        pre = jnp.select(
            [kind == K["pick"], kind == K["move_near"], kind == K["upright"], kind == K["knock"],
             kind == K["open"], kind == K["close"], kind == K["place_into"], kind == K["pick_from"]],
            [movable, movable, movable & ~up[a], up[a], ~is_open, is_open,
             movable & ~cont[a, jnp.clip(b, 0, 1)] & jnp.where(b == 1, is_open, True),
             movable & jnp.where(b == 1, is_open, True)],
            movable,
        )
        return ok & pre

    return jax.vmap(one)(table)


# ------------------------------------------------------------------------------------------------ sampling
def sample_task(rng: jax.Array, data: mjx.Data, info: SceneInfo, tasks: TaskTable, domain: str,
                table: jax.Array, family: jax.Array | int | None = None) -> jax.Array:
    """int32[]: a task id valid in this scene (its objects present, not already achieved).

    `family` (int or traced int32[]; None or -1: any) restricts the draw to that task family's rows (tamp 0 p1,
    1 p2; push 0-2 tasks 1-3), e.g. for evaluations with as many episodes of each family; a scene where that family
    has no valid row draws from all families, as without it. Within the family the weights are the same."""
    rows = jnp.asarray(tasks.rows)
    pres = physics.present(data, info)
    fam, a, b = rows[:, 0], rows[:, 1], rows[:, 2]
    if domain == "tamp":
        on = physics.on_top(data, info)
        covered = jnp.any(on, 0)
        ok = pres[a] & jnp.where(fam == 1, pres[b] & ~on[a, jnp.clip(b, 0)], True)
        # p1 prefers covered blocks (the interesting case), p2 is uniform over valid pairs.
        w = jnp.where((fam == 0) & covered[a], 4.0, 1.0)
        w = jnp.where(fam == 0, w / jnp.maximum(jnp.sum(jnp.where(ok & (fam == 0), w, 0.0)), 1e-6),
                      1.0 / jnp.maximum(jnp.sum(ok & (fam == 1)), 1))
        logits = jnp.where(ok, jnp.log(w), -jnp.inf)
    elif domain == "push":
        # the three tasks equally often (task 1 has a row per corner, task 3 one per side), rows uniform within,
        # none already achieved in this layout (e.g. task 3 on a side with one block), unless all are
        pos, cont = physics.object_pos(data, info), skills.containment(data, info)
        achieved = jax.vmap(lambda r: task_success(data, pos, cont, info, domain, r, task_args(data, info, r),
                                                   table))(rows)
        ok = ~achieved | jnp.all(achieved)
        per_family = jnp.zeros(3).at[fam].add(ok.astype(jnp.float32))  # open rows per family
        logits = jnp.where(ok, -jnp.log(jnp.maximum(per_family[fam], 1.0)), -jnp.inf)
    else:
        aff = affordance(data, info, table)
        logits = jnp.where(aff[a], 0.0, -jnp.inf)
    if family is not None:
        family = jnp.asarray(family, jnp.int32)
        only = jnp.where(fam == family, logits, -jnp.inf)
        logits = jnp.where((family >= 0) & jnp.any(only > -jnp.inf), only, logits)
    return jax.random.categorical(rng, logits).astype(jnp.int32)


def task_args(data0: mjx.Data, info: SceneInfo, row: jax.Array) -> jax.Array:
    """int32[4]: per-task arguments fixed at reset (push task 1: the block closest to the corner and its
    partner of the same colour)."""
    pos = physics.object_pos(data0, info)
    pres = physics.present(data0, info)
    corner = jnp.asarray(skills.CORNER_XY)[jnp.clip(row[1], 0, 3)]
    d = jnp.where(pres, jnp.linalg.norm(pos[:, :2] - corner, axis=-1), jnp.inf)
    a = jnp.argmin(d)
    col = jnp.asarray(colour_ids(info))
    partner = jnp.argmax((col == col[a]) & (jnp.arange(info.num_objects) != a) & pres)
    return jnp.stack([a, partner, 0, 0]).astype(jnp.int32)


def colour_ids(info: SceneInfo) -> np.ndarray:
    cols = list(dict.fromkeys(o.colour for o in info.spec.objects))
    return np.array([cols.index(o.colour) for o in info.spec.objects], np.int32)


def task_success(data: mjx.Data, data0_pos: jax.Array, cont0: jax.Array, info: SceneInfo, domain: str,
                 row: jax.Array, args: jax.Array, table: jax.Array) -> jax.Array:
    """bool[]: the episode's task is achieved in `data` (physics), given the start positions float32[N, 3] and
    start containment bool[N, 2]."""
    fam, a, b = row[0], row[1], row[2]
    pos = physics.object_pos(data, info)
    pres = physics.present(data, info)
    if domain == "tamp":
        held = physics.held_object(data, info)
        ext = physics.object_extent(data, info)
        grasped = (held == a) & (pos[a, 2] - ext[a, 2] > 0.03)
        stacked = physics.on_top(data, info)[a, b] & physics.resting(data, info)[a]
        return jnp.where(fam == 0, grasped, stacked)
    if domain == "push":
        col = jnp.asarray(colour_ids(info))
        # task 1: the two blocks of the colour touch (within PUSH_TOUCH m centre to centre).
        t1 = jnp.linalg.norm(pos[args[0], :2] - pos[args[1], :2]) < PUSH_TOUCH
        # task 2: each colour's blocks together in one quadrant, colours in distinct quadrants; a quadrant's index
        # is its corner's in `skills.CORNER_XY` (0 top left, 1 top right, 2 bottom left, 3 bottom right)
        quad = (pos[:, 0] > 0).astype(jnp.int32) + 2 * (pos[:, 1] < 0).astype(jnp.int32)
        same = col[:, None] == col[None, :]
        both = pres[:, None] & pres[None, :]
        t2 = jnp.all(jnp.where(same & both, quad[:, None] == quad[None, :], True))
        t2 &= jnp.all(jnp.where(~same & both, quad[:, None] != quad[None, :], True))
        t2 &= jnp.all(jnp.where(pres, jnp.linalg.norm(pos[:, :2] - jnp.asarray(skills.CORNER_XY)[quad], axis=-1)
                                < PUSH_CORNER, True))
        # task 3: the side's blocks within PUSH_TOUCH m of their centroid; no block changed side.
        side0 = data0_pos[:, 0] > 0
        mine = pres & (side0 == (a == 1))
        cen = jnp.sum(jnp.where(mine[:, None], pos[:, :2], 0.0), 0) / jnp.maximum(jnp.sum(mine), 1)
        together = jnp.all(jnp.where(mine, jnp.linalg.norm(pos[:, :2] - cen, axis=-1) < PUSH_TOUCH, True))
        kept = jnp.all(jnp.where(pres, (pos[:, 0] > 0) == side0, True))
        t3 = together & kept
        return jnp.select([fam == 0, fam == 1], [t1, t2], t3)
    # manipulation: the skill's own success test against the start state.
    entry = table[a]
    return skills.succeeded(data0_pos, cont0, data, info, entry)
