"""The action dictionary: textual skills <-> int32 ids <-> waypoint controllers, and skill success from physics.

Every entry is `(kind, a, b)`: a skill kind (`KINDS`) and up to two arguments (object indices, a region, a
corner, a direction or a receptacle, per kind). A controller turns the physics state at the start of the skill
into `NSEG` waypoints (tip position float32[3] and gripper bool) with per-kind segment lengths; the skill
environment follows them with linear interpolation for `SKILL_STEPS` control steps in a `lax.scan`. The
controllers are open loop and can fail physically: a grasp on a covered block takes the block on top, a block
released on a stack lands on its top, pushed objects rotate and slide, held objects slip when dragged into
others.

Preconditions (`possible`) only reject impossible arguments: an object that is not in the scene, placing
without holding the object, picking while holding something. Those skills do not move anything and read as
`nothing happens`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from emac_jax.envs.tabletop import physics
from emac_jax.envs.tabletop.layout import cells
from emac_jax.envs.tabletop.scene import TABLE_X, TABLE_Y, TIP_RADIUS, SceneInfo

__all__ = ["KINDS", "ActionDictionary", "make_dictionary", "waypoints", "possible", "succeeded", "NSEG"]

KINDS = (
    "pick",  # pick a
    "place_on",  # place a on b
    "place_table",  # place a on the table b (0 left, 1 centre, 2 right)
    "push_to",  # push a to b
    "push_corner",  # push a to the corner b (0 top left, 1 top right, 2 bottom left, 3 bottom right)
    "push_dir",  # push a b (0 left, 1 right, 2 forward, 3 back)
    "move_near",  # move a near b
    "open",  # open the drawer
    "close",  # close the drawer
    "upright",  # place a upright
    "knock",  # knock a over
    "place_into",  # place a into receptacle b (0 bowl, 1 drawer)
    "pick_from",  # pick a from receptacle b and place it on the table
)
K = {k: i for i, k in enumerate(KINDS)}
REGIONS = ("left", "centre", "right")
CORNERS = (("top", "left"), ("top", "right"), ("bottom", "left"), ("bottom", "right"))
DIRECTIONS = ("left", "right", "forward", "back")
RECEPTACLES = ("bowl", "drawer")
NSEG = 8
SKILL_STEPS = 96
CORNER_XY = np.array([[-1, 1], [1, 1], [-1, -1], [1, -1]], np.float32) * np.array(
    [TABLE_X - 0.07, TABLE_Y - 0.07], np.float32
)
_DIR_XY = np.array([[-1, 0], [1, 0], [0, 1], [0, -1]], np.float32)

# Segment lengths (control steps) per kind: pick only, pick-and-place, pushes, drawer.
_PICK = (18, 10, 4, 10, 2, 2, 2, 2)
_PP = (16, 10, 4, 10, 30, 10, 4, 10)
_PUSH = (18, 10, 2, 52, 8, 2, 2, 2)
_DRAWER = (18, 10, 4, 30, 4, 10, 2, 2)


def _durations(kind: str) -> tuple[int, ...]:
    if kind == "pick":
        return _PICK
    if kind in ("open", "close"):
        return _DRAWER
    if kind.startswith("push") or kind == "knock":
        return _PUSH
    return _PP


_DUR = np.array([_durations(k) for k in KINDS], np.int32)
assert (_DUR.sum(-1) <= SKILL_STEPS).all()


@dataclasses.dataclass(frozen=True)
class ActionDictionary:
    """The domain's skills. `table`: int32[A, 3] rows (kind, a, b); `texts`: the A skill strings."""

    table: np.ndarray
    texts: tuple[str, ...]

    @property
    def size(self) -> int:
        return len(self.texts)

    def id(self, text: str) -> int:
        """Id of skill `text` (exact match)."""
        try:
            return self.texts.index(text)
        except ValueError:
            raise KeyError(f"{text!r} is not in the action dictionary; e.g. {self.texts[:3]}") from None


def make_dictionary(info: SceneInfo, domain: str) -> ActionDictionary:
    """The action dictionary of `domain` over the scene's objects."""
    names = [o.name for o in info.spec.objects]
    n = len(names)
    rows, texts = [], []

    def add(kind, a, b, text):
        rows.append((K[kind], a, b))
        texts.append(text)

    pairs = [(i, j) for i in range(n) for j in range(n) if i != j]
    if domain == "tamp":
        for i in range(n):
            add("pick", i, 0, f"pick the {names[i]}")
        for i, j in pairs:
            add("place_on", i, j, f"place the {names[i]} on the {names[j]}")
        for i in range(n):
            for r, reg in enumerate(REGIONS):
                add("place_table", i, r, f"place the {names[i]} on the table {reg}")
    elif domain == "push":
        for i, j in pairs:
            add("push_to", i, j, f"push the {names[i]} to the {names[j]}")
        for i in range(n):
            for c, (v, h) in enumerate(CORNERS):
                add("push_corner", i, c, f"push the {names[i]} to the {v} {h} corner")
        for i in range(n):
            for d, dr in enumerate(DIRECTIONS):
                add("push_dir", i, d, f"push the {names[i]} {dr}")
    elif domain == "manipulation":
        for i in range(n):
            add("pick", i, 0, f"pick the {names[i]}")
        for i, j in pairs:
            add("move_near", i, j, f"move the {names[i]} near the {names[j]}")
        for i in range(n):
            if info.spec.objects[i].kind == "can":
                add("upright", i, 0, f"place the {names[i]} upright")
                add("knock", i, 0, f"knock the {names[i]} over")
        add("open", 0, 0, "open the drawer")
        add("close", 0, 0, "close the drawer")
        for i in range(n):
            for r, rec in enumerate(RECEPTACLES):
                add("place_into", i, r, f"place the {names[i]} into the {rec}")
                add("pick_from", i, r, f"pick the {names[i]} from the {rec} and place it on the table")
    else:
        raise ValueError(f"unknown tabletop domain {domain!r}; use tamp, push or manipulation")
    return ActionDictionary(np.array(rows, np.int32), tuple(texts))


def _stack_top(data: mjx.Data, info: SceneInfo, xy: jax.Array) -> jax.Array:
    """float32[]: the highest object top whose footprint contains `xy` (0 for bare table)."""
    pos = physics.object_pos(data, info)
    ext = physics.object_extent(data, info)
    under = jnp.all(jnp.abs(pos[:, :2] - xy) < ext[:, :2], -1) & physics.present(data, info)
    return jnp.max(jnp.where(under, pos[:, 2] + ext[:, 2], 0.0))


def free_spot(data: mjx.Data, info: SceneInfo, exclude: jax.Array, region: jax.Array | int = -1) -> jax.Array:
    """float32[2]: the grid cell farthest from every present object but `exclude` (and bowls), in `region`
    (0 left, 1 centre, 2 right third of the table; -1 anywhere)."""
    grid = jnp.asarray(cells(info))
    pos = physics.object_pos(data, info)
    mask = physics.present(data, info) & (jnp.arange(info.num_objects) != exclude)
    d = jnp.linalg.norm(grid[:, None] - pos[None, :, :2], axis=-1)
    d = jnp.min(jnp.where(mask[None], d, 1.0), -1)
    if len(info.bowl_mocap):
        db = jnp.linalg.norm(grid[:, None] - data.mocap_pos[info.bowl_mocap][None, :, :2], axis=-1)
        d = jnp.minimum(d, jnp.min(db, -1) - 0.05)
    reg = jnp.clip(jnp.floor((grid[:, 0] + TABLE_X) / (2 * TABLE_X / 3)), 0, 2)
    ok = (region < 0) | (reg == region)
    return grid[jnp.argmax(jnp.where(ok, d, -1.0))]


def _handle(data, info):
    return jnp.asarray(info.drawer_pos) + physics.HANDLE_OFFSET - jnp.array([0.0, 1.0, 0.0]) * physics.drawer_opening(
        data, info
    )


def waypoints(data: mjx.Data, info: SceneInfo, entry: jax.Array, hover: float, rng: jax.Array, noise: float):
    """Controller of one dictionary entry, from the physics state at the skill's start.

    Args:
      entry: int32[3] (kind, a, b).
    Returns:
      way float32[NSEG, 3] tip targets, grip bool[NSEG], dur int32[NSEG] control steps per segment.
    """
    kind, a, b = entry[0], entry[1], entry[2]
    pos = physics.object_pos(data, info)
    ext = physics.object_extent(data, info)
    half = jnp.asarray(info.obj_half)
    tip0 = physics.tip_pos(data, info)
    r = TIP_RADIUS
    xa = pos[a]
    pres = physics.present(data, info)
    highest = jnp.max(jnp.where(pres, pos[:, 2] + ext[:, 2], 0.0))
    hov = jnp.maximum(hover, highest + 2 * half[a, 2] + r + 0.015)  # carry a held object over every stack

    def up(xy, z=hov):
        return jnp.concatenate([xy, jnp.atleast_1d(z)])

    # Grasp: descend onto the highest top under a's centre (a real gripper stops on contact).
    grasp_z = _stack_top(data, info, xa[:2]) + r + 0.002
    hold_h = 2 * half[a, 2]  # a held object hangs upright under the tip

    def place_at(xy, floor):
        return floor + hold_h + r + 0.004

    # Destinations (xy, floor height) per kind.
    yb = pos[b]
    bowl = data.mocap_pos[info.bowl_mocap[0]] if len(info.bowl_mocap) else jnp.zeros(3)
    drawer_c = jnp.asarray(info.drawer_pos) - jnp.array([0.0, 1.0, 0.0]) * physics.drawer_opening(data, info)
    rec_xy = jnp.where(b == 0, bowl[:2], drawer_c[:2])
    rec_floor = jnp.where(b == 0, 0.006, 0.015)
    spot_any = free_spot(data, info, a)
    spot_reg = free_spot(data, info, a, b)
    side = jnp.where(yb[0] > 0, -1.0, 1.0)
    near_xy = yb[:2] + jnp.array([side, 0.0]) * (ext[b, 0] + ext[a, 0] + 0.03)
    dest_xy = jnp.select(
        [kind == K["place_on"], kind == K["place_table"], kind == K["move_near"], kind == K["place_into"],
         kind == K["upright"]],
        [yb[:2], spot_reg, near_xy, rec_xy, xa[:2]],
        spot_any,
    )
    dest_floor = jnp.select(
        [kind == K["place_on"], kind == K["place_into"], kind == K["upright"]],
        [_stack_top(data, info, yb[:2]), rec_floor, 0.0],
        0.0,
    )
    place_z = place_at(dest_xy, dest_floor)
    pick_way = jnp.stack([up(xa[:2]), up(xa[:2], grasp_z), up(xa[:2], grasp_z), up(xa[:2])])
    place_way = jnp.stack([up(dest_xy), up(dest_xy, place_z), up(dest_xy, place_z), up(dest_xy)])
    # place_on / place_table act on the held object: start above it where it is.
    place_only = (kind == K["place_on"]) | (kind == K["place_table"])
    first = jnp.where(place_only, jnp.stack([tip0] * 4), pick_way)
    pp_way = jnp.concatenate([first, place_way])
    pp_grip = jnp.array([False, False, True, True, True, True, False, False])
    pp_grip = jnp.where(place_only, jnp.array([True] * 6 + [False, False]), pp_grip)
    pick_only_grip = jnp.array([False, False, True, True, True, True, True, True])
    pick_only_way = jnp.concatenate([pick_way, jnp.stack([up(xa[:2])] * 4)])

    # Pushes: approach behind a (opposite the goal), go down, push through, lift.
    goal = jnp.select(
        [kind == K["push_to"], kind == K["push_corner"], kind == K["push_dir"], kind == K["knock"]],
        [yb[:2], jnp.asarray(CORNER_XY)[jnp.clip(b, 0, 3)], xa[:2] + 0.1 * jnp.asarray(_DIR_XY)[jnp.clip(b, 0, 3)],
         xa[:2] + jnp.array([0.12, 0.0])],
        xa[:2],
    )
    u = goal - xa[:2]
    dist = jnp.linalg.norm(u)
    u = u / jnp.maximum(dist, 1e-6)
    reach_a = jnp.max(ext[a, :2]) + r + 0.015
    stop = jnp.where(kind == K["push_to"], jnp.max(ext[b, :2]) + 2 * jnp.max(ext[a, :2]) + 0.005, 0.0)
    stop = stop + jnp.where(kind == K["knock"], -0.05, 0.0)
    start_xy = xa[:2] - u * reach_a
    end_xy = xa[:2] + u * jnp.maximum(dist - stop, 0.0) - u * (reach_a - 0.012)
    push_z = jnp.where(kind == K["knock"], pos[a, 2] + ext[a, 2] - 0.012, jnp.minimum(r + 0.004, pos[a, 2]))
    push_way = jnp.stack(
        [up(start_xy), up(start_xy, push_z), up(start_xy, push_z), up(end_xy, push_z), up(end_xy),
         up(end_xy), up(end_xy), up(end_xy)]
    )
    push_grip = jnp.zeros(NSEG, bool)

    # Drawer: grasp the handle, pull out (open) or push in (close), release, lift.
    hnd = _handle(data, info)
    closed_y = jnp.asarray(info.drawer_pos)[1] + physics.HANDLE_OFFSET[1]
    hnd_to = hnd.at[1].set(jnp.where(kind == K["open"], closed_y - 0.125, closed_y + 0.005))
    front = hnd + jnp.array([0.0, 0.0, 0.06])
    dr_way = jnp.stack([front, hnd, hnd, hnd_to, hnd_to, hnd_to + jnp.array([0, 0, 0.06]), hnd_to + jnp.array([0, 0, 0.06]),
                        hnd_to + jnp.array([0, 0, 0.06])])
    dr_grip = jnp.array([False, False, True, True, False, False, False, False])

    is_push = (kind == K["push_to"]) | (kind == K["push_corner"]) | (kind == K["push_dir"]) | (kind == K["knock"])
    is_drawer = (kind == K["open"]) | (kind == K["close"])
    way = jnp.where(is_push, push_way, jnp.where(is_drawer, dr_way, jnp.where(kind == K["pick"], pick_only_way, pp_way)))
    grip = jnp.where(is_push, push_grip, jnp.where(is_drawer, dr_grip, jnp.where(kind == K["pick"], pick_only_grip, pp_grip)))
    nz = noise * jax.random.normal(rng, (NSEG, 2))
    way = way.at[:, :2].add(nz)
    dur = jnp.asarray(_DUR)[kind]
    return way, grip, dur


def possible(data: mjx.Data, info: SceneInfo, entry: jax.Array, start_in: jax.Array) -> jax.Array:
    """bool[]: the skill's arguments make sense in this state (else it fails at once: `nothing happens`).

    `start_in` bool[N, 2]: object in the bowl / drawer (for `pick_from`).
    """
    kind, a, b = entry[0], entry[1], entry[2]
    pres = physics.present(data, info)
    held = physics.held_object(data, info)
    empty = (held < 0) & ~physics.drawer_held(data, info)
    a_ok = pres[a]
    b_obj = pres[b] & (a != b)
    need_b = (kind == K["place_on"]) | (kind == K["push_to"]) | (kind == K["move_near"])
    holding_a = held == a
    places = (kind == K["place_on"]) | (kind == K["place_table"])
    has_drawer = info.drawer_qadr >= 0
    drawer_kind = (kind == K["open"]) | (kind == K["close"]) | (((kind == K["place_into"]) | (kind == K["pick_from"])) & (b == 1))
    ok = a_ok | (kind == K["open"]) | (kind == K["close"])
    ok &= jnp.where(need_b, b_obj, True)
    ok &= jnp.where(places, holding_a, empty | ((held == a) & ~((kind == K["pick"]))))
    ok &= jnp.where(drawer_kind, has_drawer, True)
    ok &= jnp.where(kind == K["pick_from"], start_in[a, jnp.clip(b, 0, 1)], True)
    return ok


def containment(data: mjx.Data, info: SceneInfo) -> jax.Array:
    """bool[N, 2]: object i in the bowl (column 0) / in the drawer (column 1)."""
    n = info.num_objects
    bowl = physics.in_bowl(data, info)
    col0 = bowl[:, 0] if bowl.shape[1] else jnp.zeros(n, bool)
    if info.drawer_qadr < 0:
        return jnp.stack([col0, jnp.zeros(n, bool)], -1)
    pos = physics.object_pos(data, info)
    c = jnp.asarray(info.drawer_pos) - jnp.array([0.0, 1.0, 0.0]) * physics.drawer_opening(data, info)
    inside = jnp.all(jnp.abs(pos[:, :2] - c[:2]) < 0.078, -1) & (pos[:, 2] < 0.1) & physics.present(data, info)
    return jnp.stack([col0, inside], -1)


def succeeded(p0: jax.Array, cont0: jax.Array, after: mjx.Data, info: SceneInfo, entry: jax.Array) -> jax.Array:
    """bool[]: whether the skill `entry` achieved its effect in `after`, given the object positions
    float32[N, 3] and `containment` bool[N, 2] before it."""
    kind, a, b = entry[0], entry[1], entry[2]
    p1 = physics.object_pos(after, info)
    ext1 = physics.object_extent(after, info)
    held = physics.held_object(after, info)
    rest = physics.resting(after, info)
    on = physics.on_top(after, info)
    bottom = p1[:, 2] - ext1[:, 2]
    on_table = (bottom < 0.006) & rest
    cont1 = containment(after, info)
    reg = jnp.clip(jnp.floor((p1[a, 0] + TABLE_X) / (2 * TABLE_X / 3)), 0, 2)
    dxy = jnp.linalg.norm(p1[a, :2] - p1[b, :2])
    corner = jnp.asarray(CORNER_XY)[jnp.clip(b, 0, 3)]
    disp = jnp.dot(p1[a, :2] - p0[a, :2], jnp.asarray(_DIR_XY)[jnp.clip(b, 0, 3)],
                   precision=jax.lax.Precision.HIGHEST)
    opening = physics.drawer_opening(after, info)
    up = physics.upright(after, info)
    near_lim = jnp.max(ext1[a, :2]) + jnp.max(ext1[b, :2]) + 0.06
    res = jnp.select(
        [
            kind == K["pick"],
            kind == K["place_on"],
            kind == K["place_table"],
            kind == K["push_to"],
            kind == K["push_corner"],
            kind == K["push_dir"],
            kind == K["move_near"],
            kind == K["open"],
            kind == K["close"],
            kind == K["upright"],
            kind == K["knock"],
            kind == K["place_into"],
            kind == K["pick_from"],
        ],
        [
            (held == a) & (bottom[a] > 0.03),
            on[a, b] & rest[a] & (held != a),
            on_table[a] & (reg == b),
            dxy < near_lim + 0.02,
            jnp.linalg.norm(p1[a, :2] - corner) < 0.1,
            disp > 0.05,
            (dxy < near_lim) & on_table[a],
            opening > 0.1,
            opening < 0.02,
            up[a] & rest[a] & (held != a),
            ~up[a],
            cont1[a, jnp.clip(b, 0, 1)] & rest[a] & (held != a),
            cont0[a, jnp.clip(b, 0, 1)] & ~cont1[a, jnp.clip(b, 0, 1)] & on_table[a],
        ],
        False,
    )
    return res
