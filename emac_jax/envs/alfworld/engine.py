"""The rules of ALFWorld's PDDL domain as pure functions over arrays, and the feedback text they produce.

`init_game(scene)` is the initial `GameState`; `game_step(scene, gs, action, text, layout)` applies one command
id and returns the new state, the feedback tokens and the admissible mask. Every rule is a masked update
(`jnp.where`); a command that is not admissible changes nothing and answers `Nothing happens.`.

TextWorld details the twin reproduces: deleting `inReceptacle(o, r)` (a pickup) leaves an explicit fact
`not_inreceptacle(o, r)`, which `look` lists (`Next to it, you see ...`) once per such fact at the agent's
location; `not_istoggled` is never created, so an untoggled lamp is "nothing special".

The three object relations (inReceptacle, not_inreceptacle, objectAtLocation) are bit-packed (`bits.py`): a step reads
and writes a few words per object instead of gathering and scattering bools. `GameState.in_recep` and the others
still read as bool arrays.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from . import bits
from .commands import KINDS, Layout, admissible_mask
from .scene import OBJ_STATIC, STATE_COLS, Scene, TextSpec
from .text import assemble, render_list

__all__ = ["GameState", "init_game", "game_step", "symbolic_step", "intro_text", "goal_reached", "goal_objects"]

_K = {k: i for i, k in enumerate(KINDS)}
_S = {k: i for i, k in enumerate(OBJ_STATIC)}
_P = {k: i for i, k in enumerate(STATE_COLS)}
_SEG = 24  # static length of a literal/entity segment of a template


@struct.dataclass
class GameState:
    """Dynamic state of one game (R, O, NL from `Limits`; W_R, W_L = ceil(R / 32), ceil(NL / 32)).

    Attributes:
      loc: int32[] agent location; held: int32[] held object (-1 none); opened: bool[R];
      in_recep_bits: uint32[O, W_R] inReceptacle, packed (`bits.py`; read it as `in_recep`, bool[O, R]);
      not_in_bits: uint32[O, W_R] TextWorld's not_inreceptacle facts (`not_in`, bool[O, R]);
      obj_at_bits: uint32[O, W_L] objectAtLocation (`obj_at`, bool[O, NL]);
      props: bool[O, len(STATE_COLS)]; won: bool[];
      num_receptacles, num_locations: R and NL (static).
    """

    loc: jax.Array
    held: jax.Array
    opened: jax.Array
    in_recep_bits: jax.Array
    not_in_bits: jax.Array
    obj_at_bits: jax.Array
    props: jax.Array
    won: jax.Array
    num_receptacles: int = struct.field(pytree_node=False)
    num_locations: int = struct.field(pytree_node=False)

    @property
    def in_recep(self):
        """bool[O, R] inReceptacle (unpacked)."""
        return bits.unpack(self.in_recep_bits, self.num_receptacles)

    @property
    def not_in(self):
        """bool[O, R] not_inreceptacle (unpacked)."""
        return bits.unpack(self.not_in_bits, self.num_receptacles)

    @property
    def obj_at(self):
        """bool[O, NL] objectAtLocation (unpacked)."""
        return bits.unpack(self.obj_at_bits, self.num_locations)


def init_game(scene: Scene) -> GameState:
    gs = GameState(loc=scene.agent_loc, held=jnp.int32(-1), opened=jnp.zeros_like(scene.recep_valid),
                   in_recep_bits=scene.in_recep_bits, not_in_bits=jnp.zeros_like(scene.in_recep_bits),
                   obj_at_bits=scene.obj_at_bits, props=scene.props, won=jnp.bool_(False),
                   num_receptacles=scene.recep_valid.shape[-1], num_locations=scene.loc_name.shape[-1])
    return gs.replace(won=goal_reached(scene, gs))


def _count_dtype(n: int):
    """The narrowest integer type that counts to n (XLA's CPU backend sums int8 lanes 4x faster than int32)."""
    return jnp.int8 if n < 128 else jnp.int32


def goal_objects(scene: Scene, gs: GameState):
    """bool[O]: objects of the goal's type and static conditions whose state has the goal's properties (clean, hot,
    cool, sliced) in `gs`."""
    return scene.obj_goal & jnp.all(gs.props[:, :4] | ~scene.goal_props[None, :], axis=1)


def goal_reached(scene: Scene, gs: GameState):
    """bool[]: the PDDL goal holds in `gs`."""
    good = goal_objects(scene, gs)
    count = jnp.sum(gs.in_recep & good[:, None], axis=0, dtype=_count_dtype(good.shape[0]))
    place = jnp.any(scene.recep_goal & (count >= scene.goal_count))
    return jnp.where(scene.goal_light, _light_goal(scene, gs), place)


def _here_bits(scene: Scene, gs: GameState):
    """uint32[W_R]: the receptacles at the agent's location, packed."""
    return bits.pack(scene.recep_valid & (scene.recep_loc == gs.loc))


def _light_goal(scene: Scene, gs: GameState):
    """bool[]: a light goal's condition (a lit lamp at the agent's location, a goal object in hand)."""
    in_here = bits.any_in(gs.in_recep_bits, _here_bits(scene, gs))
    lamp = scene.obj_lamp & gs.props[:, _P["istoggled"]] & in_here
    holds = (gs.held >= 0) & scene.obj_goal[jnp.maximum(gs.held, 0)]
    return jnp.any(lamp) & holds


def _goal_after(scene: Scene, gs: GameState, new: GameState, kind, o, ok, max_memberships: int):
    """bool[]: won after a step, checked incrementally.

    A place goal can only become true in a receptacle holding the object the step changed: the put, heated,
    cooled or cleaned (held) object, or the sliced one. Such an object is in at most `max_memberships`
    receptacles (a load-time limit), so those columns are all that need counting. Light goals are checked in
    full (cheap: lamps at the agent's location).
    """
    changed = jnp.where(kind == _K["slice"], o, jnp.maximum(gs.held, 0))
    can_change = ok & ((kind == _K["put"]) | (kind == _K["heat"]) | (kind == _K["cool"]) | (kind == _K["clean"])
                       | (kind == _K["slice"]))
    cols, col_ok = bits.first_set(new.in_recep_bits[changed], max_memberships)
    good = goal_objects(scene, new)
    count = jnp.sum(bits.columns(new.in_recep_bits, cols) & good[:, None], axis=0, dtype=_count_dtype(good.shape[0]))
    place = can_change & jnp.any(col_ok & scene.recep_goal[cols] & (count >= scene.goal_count))
    return gs.won | jnp.where(scene.goal_light, _light_goal(scene, new), place)


def _apply(scene: Scene, gs: GameState, kind, o, r, ok):
    """The effect of the (admissible, if ok) command of `kind` on object o / receptacle r: O(1) scatters."""
    is_ = lambda k: ok & (kind == _K[k])  # noqa: E731
    take, put = is_("take"), is_("put")
    h = jnp.maximum(gs.held, 0)
    loc = jnp.where(is_("goto"), scene.recep_loc[r], gs.loc)
    opened = gs.opened.at[r].set(jnp.where(is_("open"), True, jnp.where(is_("close"), False, gs.opened[r])))
    mo = jnp.where(take, o, h)  # the object moved by take/put
    moves = take | put
    in_recep = bits.assign(gs.in_recep_bits, mo, r, put, moves)
    not_in = bits.assign(gs.not_in_bits, mo, r, take, moves)
    obj_at = bits.assign(gs.obj_at_bits, mo, gs.loc, put, moves)
    held = jnp.where(take, o, jnp.where(put, -1, gs.held))
    # state properties: heat/cool/clean act on the held object, use/slice on o
    target = jnp.where(is_("use") | is_("slice"), o, h)
    row = gs.props[target]
    col = jnp.arange(len(STATE_COLS))
    c = lambda name: col == _P[name]  # noqa: E731
    row = jnp.where(is_("heat") & c("ishot"), True, jnp.where(is_("heat") & c("iscool"), False, row))
    row = jnp.where(is_("cool") & c("iscool"), True, jnp.where(is_("cool") & c("ishot"), False, row))
    row = jnp.where((is_("clean") & c("isclean")) | (is_("use") & c("istoggled")) | (is_("slice") & c("issliced")),
                    True, row)
    props = gs.props.at[target].set(row)
    return gs.replace(loc=loc, held=held, opened=opened, in_recep_bits=in_recep, not_in_bits=not_in,
                      obj_at_bits=obj_at, props=props)


# ---- feedback text -----------------------------------------------------------------------------------------------
# List kinds filling a template's LIST slot.
_L_NONE, _L_IN_R, _L_HELD, _L_INNER, _L_HERE_PLAIN, _L_HERE, _L_ALL = range(7)


def _variants(spec: TextSpec):
    """[(name, template, list kind)] of every feedback a step can print (RECEP expanded)."""
    recep = (("open", spec.recep_open, _L_IN_R), ("closed", spec.recep_closed, _L_NONE),
             ("on", spec.recep_on, _L_IN_R))
    sub = lambda t, rt: tuple(q for x in t for q in (rt if x == "RECEP" else (x,)))  # noqa: E731
    out = [("nothing", spec.nothing, _L_NONE)]
    out += [(f"goto_{n}", sub(spec.goto, t), k) for n, t, k in recep]
    out += [("open", sub(spec.open, spec.recep_open), _L_IN_R)]
    out += [(n, getattr(spec, n), _L_NONE) for n in ("close", "take", "put", "heat", "cool", "clean", "slice")]
    out += [(f"exr_{n}", t, k) for n, t, k in recep]
    out += [("inv_some", spec.inv_some, _L_HELD), ("inv_none", spec.inv_none, _L_NONE)]
    out += [("look_facing", spec.look_facing, _L_HERE_PLAIN), ("look_middle", spec.look_middle, _L_HERE)]
    out += [(f"exo_{i}", t, _L_INNER if "LIST" in t else _L_NONE) for i, (_, t) in enumerate(spec.examine_alts)]
    out += [(f"tog_{i}", t, _L_NONE) for i, (_, t) in enumerate(spec.toggle_alts)]
    return out


_SLOT_CODES = {"L": (-1, -2), "R": (-3, -4), "O": (-5, -6), "K": (-7, -8)}


def _segment_table(templates):
    """Static tables: int32[V, 3, _SEG] segment codes (token id >= 0, entity slot < 0), int32[V, 3] lengths.

    Each template is split at its list slots (LIST/APPL/FLOOR) into three segments; an entity slot is two codes
    (its name and its number token)."""
    table = np.zeros((len(templates), 3, _SEG), np.int32)
    lens = np.zeros((len(templates), 3), np.int32)
    for v, template in enumerate(templates):
        segs, cur = [], []
        for x in template:
            if x in ("LIST", "APPL", "FLOOR"):
                segs.append(cur)
                cur = []
            elif isinstance(x, str):
                cur += list(_SLOT_CODES[x])
            else:
                cur.append(int(x))
        segs.append(cur)
        for i, seg in enumerate(segs):
            if len(seg) > _SEG:
                raise ValueError(f"a template segment has {len(seg)} tokens, over {_SEG}; raise engine._SEG.")
            table[v, i, :len(seg)] = seg
            lens[v, i] = len(seg)
    return table, lens


def _first_alt(alts, props_row):
    """Index of the first alternative whose need-true mask holds for props_row (bool[len(OBJ_PROPS)])."""
    hits = jnp.stack([jnp.all(props_row | ~jnp.asarray(nt)) for nt, _ in alts])
    return jnp.argmax(hits)


def _obj_props(scene, gs, o):
    """bool[len(phrases.OBJ_PROPS)] of object o: isreceptacleobject, isclean, ishot, iscool, issliced,
    toggleable, istoggled, not_istoggled (never set), sliceable."""
    s, p = scene.obj_static[o], gs.props[o]
    return jnp.stack([s[_S["isreceptacleobject"]], p[_P["isclean"]], p[_P["ishot"]], p[_P["iscool"]],
                      p[_P["issliced"]], s[_S["toggleable"]], p[_P["istoggled"]], jnp.bool_(False),
                      s[_S["sliceable"]]])


def _lists(scene, gs, spec, list_kind, r, o, max_tokens):
    """(list1 tokens, len, list2 tokens, len): list1 per `list_kind`, list2 the `look` floor list."""
    R, O = scene.recep_valid.shape[0], scene.obj_valid.shape[0]
    here = scene.recep_valid & (scene.recep_loc == gs.loc)
    objs = jnp.select(
        [list_kind == _L_IN_R, list_kind == _L_HELD, list_kind == _L_INNER],
        [bits.column(gs.in_recep_bits, r), jnp.arange(O) == gs.held, (scene.inner_of == o) & scene.obj_valid],
        jnp.zeros((O,), bool))
    receps = jnp.select([list_kind == _L_HERE_PLAIN, list_kind == _L_HERE, list_kind == _L_ALL],
                        [here, here, scene.recep_valid], jnp.zeros((R,), bool))
    # A list names objects or receptacles, never both: one candidate axis of max(O, R) serves either.
    of_receps = list_kind >= _L_HERE_PLAIN
    c = max(O, R)
    pick = lambda o_side, r_side: jnp.where(  # noqa: E731
        of_receps, jnp.pad(r_side, (0, c - R)), jnp.pad(o_side, (0, c - O)))
    kw = dict(sep=spec.sep, last_sep=spec.last_sep, empty=spec.empty, join=spec.item_join, max_tokens=max_tokens)
    l1, n1 = render_list(pick(scene.obj_name, scene.recep_name), pick(scene.obj_num, scene.recep_num),
                         pick(scene.obj_indef, jnp.full((R,), spec.indef, jnp.int32)), pick(objs, receps),
                         width=jnp.where(list_kind == _L_HERE_PLAIN, 3, 5), **kw)
    # the floor list: each not_inreceptacle fact at a receptacle here, for objects at this location
    cnt = bits.count_in(gs.not_in_bits, bits.pack(here)) * bits.column(gs.obj_at_bits, gs.loc)
    l2, n2 = render_list(scene.obj_name, scene.obj_num, scene.obj_indef, cnt, width=5,
                         repeat=scene.loc_slots.shape[1], **kw)
    return l1, n1, l2, n2


def _text(scene, gs, spec, variant_templates, v, list_kind, ents, r, o, max_tokens, tail=()):
    table, lens = _segment_table(variant_templates)
    codes = jnp.asarray(table)[v]                                  # [3, _SEG]
    seg = jnp.where(codes < 0, ents[jnp.maximum(-codes - 1, 0)], codes)
    seg_len = jnp.asarray(lens)[v]
    l1, n1, l2, n2 = _lists(scene, gs, spec, list_kind, r, o, max_tokens)
    has1 = list_kind != _L_NONE
    has2 = jnp.asarray(["FLOOR" in t for t in variant_templates])[v]
    parts = [(seg[0], seg_len[0]), (l1, jnp.where(has1, n1, 0)), (seg[1], seg_len[1]),
             (l2, jnp.where(has2, n2, 0)), (seg[2], seg_len[2])] + list(tail)
    return assemble(parts, max_tokens)


def _ents(scene, gs, r, o, k):
    """int32[8]: name and number tokens of the L (location), R, O and K (held tool) slots."""
    return jnp.stack([scene.loc_name[gs.loc], scene.loc_num[gs.loc], scene.recep_name[r], scene.recep_num[r],
                      scene.obj_name[o], scene.obj_num[o], scene.obj_name[k], scene.obj_num[k]]).astype(jnp.int32)


def _resolve(scene: Scene, gs: GameState, action, layout: Layout):
    """(kind, object argument, receptacle, object the feedback names) of a command id in state gs."""
    lim = layout.limits
    kind, arg = layout.split(action)
    is_take = kind == _K["take"]
    take_o, take_j = layout.take_split(arg)
    slot_r = scene.loc_slots[gs.loc, jnp.where(is_take, jnp.clip(take_j, 0, lim.max_per_location - 1), 0)]
    r = jnp.where(is_take, slot_r, jnp.clip(arg, 0, lim.max_receptacles - 1))
    r = jnp.maximum(r, 0)
    o_arg = jnp.clip(jnp.where(is_take, take_o, arg), 0, lim.max_objects - 1)
    uses_held = (kind == _K["put"]) | (kind == _K["heat"]) | (kind == _K["cool"]) | (kind == _K["clean"])
    o = jnp.where(uses_held, jnp.maximum(gs.held, 0), o_arg)
    return kind, o_arg, r, o


def symbolic_step(scene: Scene, gs: GameState, action, layout: Layout, adm=None):
    """The rules only (no text): (new GameState, admissible bool[A], valid bool[]).

    `adm`: the admissible mask of `gs` if the caller has it (the previous step's output), saving its recomputation.
    """
    ok = (admissible_mask(scene, gs, layout) if adm is None else adm)[action]
    kind, o_arg, r, _ = _resolve(scene, gs, action, layout)
    new = _apply(scene, gs, kind, o_arg, r, ok)
    new = new.replace(won=_goal_after(scene, gs, new, kind, o_arg, ok, layout.limits.max_memberships))
    return new, admissible_mask(scene, new, layout), ok


def game_step(scene: Scene, gs: GameState, action, spec: TextSpec, layout: Layout, adm=None):
    """One command.

    Args:
      scene: one game's `Scene`; gs: its `GameState`; action: int32[] command id.
      spec: the batch's `TextSpec` (static); layout: the command `Layout` (static).
      adm: bool[A], the admissible mask of `gs` if the caller has it (else recomputed).
    Returns:
      (new GameState, text int32[L], text_len int32[], admissible bool[A], valid bool[] the command was admissible).
    """
    lim = layout.limits
    ok = (admissible_mask(scene, gs, layout) if adm is None else adm)[action]
    kind, o_arg, r, o = _resolve(scene, gs, action, layout)
    held_before = jnp.maximum(gs.held, 0)
    new = _apply(scene, gs, kind, o_arg, r, ok)
    new = new.replace(won=_goal_after(scene, gs, new, kind, o_arg, ok, lim.max_memberships))

    variants = _variants(spec)
    names = [n for n, _, _ in variants]
    vid = {n: i for i, n in enumerate(names)}
    recep_v = jnp.where(scene.recep_openable[r], jnp.where(new.opened[r], 0, 1), 2)
    exo_alt = _first_alt(spec.examine_alts, _obj_props(scene, new, o))
    tog_alt = _first_alt(spec.toggle_alts, _obj_props(scene, new, o))
    here_any = jnp.any(scene.recep_valid & (scene.recep_loc == new.loc))
    table = {
        "look": jnp.where(here_any, vid["look_facing"], vid["look_middle"]),
        "inventory": jnp.where(new.held >= 0, vid["inv_some"], vid["inv_none"]),
        "goto": vid["goto_open"] + recep_v, "open": vid["open"], "close": vid["close"],
        "examine_r": vid["exr_open"] + recep_v, "put": vid["put"], "heat": vid["heat"], "cool": vid["cool"],
        "clean": vid["clean"], "take": vid["take"], "use": vid["tog_0"] + tog_alt, "slice": vid["slice"],
        "examine_o": vid["exo_0"] + exo_alt, "noop": vid["nothing"]}
    per_kind = jnp.stack([jnp.asarray(table[k], jnp.int32) for k in KINDS])
    v = jnp.where(ok, per_kind[kind], vid["nothing"])
    list_kind = jnp.asarray([k for _, _, k in variants], jnp.int32)[v]
    ents = _ents(scene, new, r, o, held_before)
    tokens, length = _text(scene, new, spec, [t for _, t, _ in variants], v, list_kind, ents, r, o,
                           lim.max_text)
    return new, tokens, length, admissible_mask(scene, new, layout), ok


def intro_text(scene: Scene, gs: GameState, spec: TextSpec, layout: Layout):
    """(tokens int32[L], length int32[]) of the first observation: welcome line, `look` text (all appliances when
    in the middle of the room), the task."""
    lim = layout.limits
    here_any = jnp.any(scene.recep_valid & (scene.recep_loc == gs.loc))
    pre, post = spec.intro[: spec.intro.index("LOOK")], spec.intro[spec.intro.index("LOOK") + 1:]
    if post[-1:] != ("TASK",):
        raise ValueError("the intro rule must end with #task#")
    post = post[:-1]
    templates = [tuple(pre) + spec.look_facing + tuple(post), tuple(pre) + spec.look_middle + tuple(post)]
    v = jnp.where(here_any, 0, 1)
    list_kind = jnp.where(here_any, _L_HERE_PLAIN, _L_ALL)
    ents = _ents(scene, gs, 0, 0, 0)
    task = (scene.task, scene.task_len)
    return _text(scene, gs, spec, templates, v, list_kind, ents, 0, 0, lim.max_text, tail=(task,))
