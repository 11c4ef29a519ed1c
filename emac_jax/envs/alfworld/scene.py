"""Games as arrays: static `Limits`, the per-game `Scene` pytree, and `load_games`.

`load_games(paths)` parses every `game.tw-pddl`, builds one `Vocab` over all of them, and stacks their scenes
into one batched `Scene` (leading axis = game). Shapes depend only on `Limits`, so one compiled step serves any mix
of games. A game that does not fit raises `SceneLimitError` naming the file, the limit and the value to set;
nothing is ever truncated silently.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from . import bits
from .info import GameInfo, compile_info
from .pddl import GameFormatError, parse_game_file
from .phrases import Phrases
from .vocab import Vocab, split_words

__all__ = ["Limits", "Scene", "SceneLimitError", "TextSpec", "GameSet", "load_games", "build_vocab",
           "compile_scene", "OBJ_STATIC", "STATE_COLS"]

# Columns of Scene.obj_static and GameState.props.
OBJ_STATIC = ("pickupable", "cleanable", "heatable", "coolable", "toggleable", "sliceable", "isreceptacleobject",
              "knife")
STATE_COLS = ("isclean", "ishot", "iscool", "issliced", "istoggled")


class SceneLimitError(ValueError):
    """A game exceeds a static limit: the message names the file, the limit and the value that would fit."""


@dataclasses.dataclass(frozen=True)
class Limits:
    """Static shape limits (hashable: pass as a static argument). Defaults fit every ALFWorld game in json_2.1.1.

    Attributes:
      max_receptacles: R, receptacles per game.
      max_objects: O, objects per game.
      max_locations: NL, PDDL locations per game.
      max_per_location: P, receptacles sharing one location.
      max_memberships: receptacles one object may be in at once (ALFWorld's data has up to 4).
      max_text: L, tokens of one observation (an observation that would be longer sets `info['text_overflow']`).
      max_task: Lt, tokens of the task description.
      image_size: side of the square egocentric image, in pixels.
    """

    max_receptacles: int = 64
    max_objects: int = 96
    max_locations: int = 72
    max_per_location: int = 6
    max_memberships: int = 4
    max_text: int = 512
    max_task: int = 48
    image_size: int = 64

    @property
    def num_actions(self) -> int:
        """A = 2 + 8R + O*P + 3O + 1 (see `commands.py` for the layout)."""
        r, o, p = self.max_receptacles, self.max_objects, self.max_per_location
        return 2 + 8 * r + o * p + 3 * o + 1


@struct.dataclass
class Scene:
    """One game as arrays (add a leading game axis for a batch). R, O, NL, P, Lt from `Limits`.

    Attributes:
      recep_valid: bool[R]; recep_loc: int32[R] location index (-1 padding); recep_rank: int32[R] rank among the
        receptacles at its location; recep_name, recep_num: int32[R] name and number tokens; recep_k: int32[R] the
        instance number itself (for pixels);
      recep_openable, recep_microwave, recep_fridge, recep_sink, recep_goal: bool[R] (recep_goal: the goal's
        receptacle type);
      loc_slots: int32[NL, P] receptacles at each location, by rank (-1 none); loc_name, loc_num: int32[NL];
      obj_valid: bool[O]; obj_name, obj_num, obj_indef: int32[O] tokens; obj_k: int32[O] instance numbers; obj_static: bool[O, len(OBJ_STATIC)];
      obj_goal: bool[O] objects that satisfy the goal's type and static conditions; obj_lamp: bool[O] (light goal);
      can_put: bool[O, R] canContain(receptacle type, object type); inner_of: int32[O] the object whose inside holds
        this one (inReceptacleObject), -1 none;
      agent_loc: int32[]; in_recep_bits: uint32[O, ceil(R / 32)] and obj_at_bits: uint32[O, ceil(NL / 32)], the
        initial inReceptacle and objectAtLocation packed (`bits.py`; read them as `in_recep`, bool[O, R], and
        `obj_at`, bool[O, NL]); props: bool[O, len(STATE_COLS)] initial state;
      goal_light: bool[] light goal (else place); goal_count: int32[]; goal_props: bool[4] needed (clean, hot, cool,
        sliced); task: int32[Lt]; task_len: int32[].
    """

    recep_valid: jax.Array
    recep_loc: jax.Array
    recep_rank: jax.Array
    recep_name: jax.Array
    recep_num: jax.Array
    recep_k: jax.Array
    recep_openable: jax.Array
    recep_microwave: jax.Array
    recep_fridge: jax.Array
    recep_sink: jax.Array
    recep_goal: jax.Array
    loc_slots: jax.Array
    loc_name: jax.Array
    loc_num: jax.Array
    obj_valid: jax.Array
    obj_name: jax.Array
    obj_num: jax.Array
    obj_k: jax.Array
    obj_indef: jax.Array
    obj_static: jax.Array
    obj_goal: jax.Array
    obj_lamp: jax.Array
    can_put: jax.Array
    inner_of: jax.Array
    agent_loc: jax.Array
    in_recep_bits: jax.Array
    obj_at_bits: jax.Array
    props: jax.Array
    goal_light: jax.Array
    goal_count: jax.Array
    goal_props: jax.Array
    task: jax.Array
    task_len: jax.Array

    @property
    def in_recep(self):
        """bool[O, R] initial inReceptacle (unpacked)."""
        return bits.unpack(self.in_recep_bits, self.recep_valid.shape[-1])

    @property
    def obj_at(self):
        """bool[O, NL] initial objectAtLocation (unpacked)."""
        return bits.unpack(self.obj_at_bits, self.loc_name.shape[-1])


def _tokens_of(template, vocab: Vocab):
    return tuple(p if p in ("L", "R", "O", "K", "LIST", "RECEP", "LOOK", "TASK", "FLOOR", "APPL") else vocab.id(p)
                 for p in template)


@dataclasses.dataclass(frozen=True)
class TextSpec:
    """The phrasing of a batch of games as token ids (static, hashable; closed over by the jitted step).

    Each template is a tuple of literal token ids (int) and slot names (str). Built from the first game's
    `Phrases`; every game of a batch must share them (the task line aside).
    """

    intro: tuple
    goto: tuple
    open: tuple
    close: tuple
    take: tuple
    put: tuple
    inv_some: tuple
    inv_none: tuple
    recep_open: tuple
    recep_closed: tuple
    recep_on: tuple
    examine_alts: tuple   # ((need_true: tuple[bool], template), ...)
    toggle_alts: tuple
    heat: tuple
    cool: tuple
    clean: tuple
    slice: tuple
    look_facing: tuple
    look_middle: tuple
    nothing: tuple
    sep: int
    last_sep: int
    empty: int
    item_join: int
    indef: int

    @staticmethod
    def build(ph: Phrases, vocab: Vocab) -> "TextSpec":
        t = lambda x: _tokens_of(x, vocab)  # noqa: E731
        return TextSpec(
            intro=t(ph.intro), goto=t(ph.goto), open=t(ph.open), close=t(ph.close), take=t(ph.take),
            put=t(ph.put), inv_some=t(ph.inv_some), inv_none=t(ph.inv_none), recep_open=t(ph.recep_open),
            recep_closed=t(ph.recep_closed), recep_on=t(ph.recep_on),
            examine_alts=tuple((nt, t(tm)) for nt, _, tm in ph.examine_alts),
            toggle_alts=tuple((nt, t(tm)) for nt, _, tm in ph.toggle_alts),
            heat=t(ph.heat), cool=t(ph.cool), clean=t(ph.clean), slice=t(ph.slice),
            look_facing=t(ph.look_facing), look_middle=t(ph.look_middle), nothing=(vocab.id(ph.nothing),),
            sep=vocab.id(ph.sep), last_sep=vocab.id(ph.last_sep), empty=vocab.id(ph.empty),
            item_join=vocab.id(ph.item_join), indef=vocab.id("a"))


def _num_piece(k: int) -> str:
    return f" {k}" if k else " "


def _phrase_pieces(ph: Phrases):
    temps = [ph.intro, ph.goto, ph.open, ph.close, ph.take, ph.put, ph.inv_some, ph.inv_none, ph.recep_open,
             ph.recep_closed, ph.recep_on, ph.heat, ph.cool, ph.clean, ph.slice, ph.look_facing, ph.look_middle]
    temps += [a[2] for a in ph.examine_alts + ph.toggle_alts]
    pieces = [p for tm in temps for p in tm]
    return pieces + [ph.nothing, ph.sep, ph.last_sep, ph.empty, ph.item_join, "a"]


def build_vocab(infos) -> Vocab:
    """A `Vocab` over the grammar pieces, entity names, numbers and task words of `infos` (GameInfo list)."""
    pieces = []
    for info in infos:
        pieces += _phrase_pieces(info.phrases)
        pieces += split_words(info.task)
        for e, (n, k) in info.name_parts.items():
            pieces += [n, _num_piece(k)]
    pieces += [_num_piece(k) for k in range(100)]
    return Vocab(sorted(set(pieces), key=lambda p: (len(p) == 1, p)))


def _check(where, what, value, limit, field):
    if value > limit:
        raise SceneLimitError(f"{where}: {what} is {value}, over the limit {field}={limit}; pass "
                              f"Limits({field}={value}) (or larger) to load_games.")


def compile_scene(info: GameInfo, vocab: Vocab, limits: Limits) -> Scene:
    """Arrays of one game (numpy; `load_games` stacks them)."""
    R, O, NL, P = limits.max_receptacles, limits.max_objects, limits.max_locations, limits.max_per_location
    w = info.path
    _check(w, "the number of receptacles", len(info.receptacles), R, "max_receptacles")
    _check(w, "the number of objects", len(info.objects), O, "max_objects")
    _check(w, "the number of locations", len(info.locations), NL, "max_locations")
    loc_index = {l: i for i, l in enumerate(info.locations)}
    r_index = {r: i for i, r in enumerate(info.receptacles)}
    o_index = {o: i for i, o in enumerate(info.objects)}
    tok = lambda e: (vocab.id(info.name_parts[e][0]), vocab.id(_num_piece(info.name_parts[e][1])))  # noqa: E731

    recep_loc = np.full(R, -1, np.int32)
    recep_rank = np.zeros(R, np.int32)
    loc_slots = np.full((NL, P), -1, np.int32)
    recep_name = np.zeros(R, np.int32)
    recep_num = np.zeros(R, np.int32)
    recep_k = np.zeros(R, np.int32)
    flags = {k: np.zeros(R, bool) for k in ("openable", "microwave", "fridge", "sink", "goal")}
    for i, r in enumerate(info.receptacles):
        li = loc_index[info.recep_loc[r]]
        recep_loc[i] = li
        rank = int((loc_slots[li] >= 0).sum())
        _check(w, f"the number of receptacles at {info.name[info.recep_loc[r]]}", rank + 1, P, "max_per_location")
        loc_slots[li, rank] = i
        recep_rank[i] = rank
        recep_name[i], recep_num[i] = tok(r)
        recep_k[i] = info.name_parts[r][1]
        rt = info.rtype[r]
        flags["openable"][i] = r in info.openable
        flags["microwave"][i] = rt == "microwavetype"
        flags["fridge"][i] = rt == "fridgetype"
        flags["sink"][i] = rt in ("sinktype", "sinkbasintype")
        flags["goal"][i] = info.goal.kind == "place" and rt == info.goal.rtype
    loc_name = np.zeros(NL, np.int32)
    loc_num = np.zeros(NL, np.int32)
    for l, i in loc_index.items():
        loc_name[i], loc_num[i] = tok(l)

    obj_name = np.zeros(O, np.int32)
    obj_num = np.zeros(O, np.int32)
    obj_k = np.zeros(O, np.int32)
    obj_static = np.zeros((O, len(OBJ_STATIC)), bool)
    obj_goal = np.zeros(O, bool)
    obj_lamp = np.zeros(O, bool)
    can_put = np.zeros((O, R), bool)
    inner_of = np.full(O, -1, np.int32)
    in_recep = np.zeros((O, R), bool)
    obj_at = np.zeros((O, NL), bool)
    props = np.zeros((O, len(STATE_COLS)), bool)
    g = info.goal
    for i, o in enumerate(info.objects):
        obj_name[i], obj_num[i] = tok(o)
        obj_k[i] = info.name_parts[o][1]
        ot = info.otype[o]
        for c, p in enumerate(OBJ_STATIC[:-1]):
            obj_static[i, c] = o in info.statics[p]
        obj_static[i, OBJ_STATIC.index("knife")] = ot in ("knifetype", "butterknifetype")
        obj_goal[i] = ot == g.otype and all(o in info.statics[s] for s in g.statics)
        obj_lamp[i] = g.kind == "light" and ot == g.toggle_otype and o in info.statics["toggleable"]
        for j, r in enumerate(info.receptacles):
            can_put[i, j] = (info.rtype[r], ot) in info.can_contain
        for l in info.obj_at.get(o, ()):
            obj_at[i, loc_index[l]] = True
        for c, p in enumerate(STATE_COLS):
            props[i, c] = o in info.init_state[p]
    for inner, outer in info.inner_of.items():
        if inner in o_index and outer in o_index:
            inner_of[o_index[inner]] = o_index[outer]
    for o, r in info.in_recep:
        if o not in o_index or r not in r_index:
            raise GameFormatError(f"{w}: (inReceptacle {o} {r}) names an entity without an objectType/"
                                  "receptacleType fact.")
        in_recep[o_index[o], r_index[r]] = True
    if len(info.objects):
        _check(w, "the most receptacles one object is in", int(in_recep.sum(1).max()), limits.max_memberships,
               "max_memberships")
    task = vocab.encode(info.task)
    _check(w, "the task length in tokens", len(task), limits.max_task, "max_task")
    task_pad = np.zeros(limits.max_task, np.int32)
    task_pad[: len(task)] = task
    obj_valid = np.arange(O) < len(info.objects)
    return Scene(
        recep_valid=np.arange(R) < len(info.receptacles), recep_loc=recep_loc, recep_rank=recep_rank,
        recep_name=recep_name, recep_num=recep_num, recep_k=recep_k, recep_openable=flags["openable"],
        recep_microwave=flags["microwave"], recep_fridge=flags["fridge"], recep_sink=flags["sink"],
        recep_goal=flags["goal"], loc_slots=loc_slots, loc_name=loc_name, loc_num=loc_num, obj_valid=obj_valid,
        obj_name=obj_name, obj_num=obj_num, obj_k=obj_k, obj_indef=np.where(obj_valid, vocab.id("a"), 0).astype(np.int32),
        obj_static=obj_static, obj_goal=obj_goal, obj_lamp=obj_lamp, can_put=can_put, inner_of=inner_of,
        agent_loc=np.int32(loc_index[info.agent_loc]), in_recep_bits=bits.pack_np(in_recep),
        obj_at_bits=bits.pack_np(obj_at), props=props,
        goal_light=np.bool_(g.kind == "light"), goal_count=np.int32(g.count),
        goal_props=np.array([p in g.props for p in ("isclean", "ishot", "iscool", "issliced")]),
        task=task_pad, task_len=np.int32(len(task)))


@dataclasses.dataclass(frozen=True)
class GameSet:
    """What `load_games` returns: the batched scenes, the shared vocab and phrasing, and per-game host info."""

    scenes: Scene          # leading axis G
    vocab: Vocab
    text: TextSpec
    infos: tuple           # GameInfo per game
    limits: Limits

    def __len__(self) -> int:
        return len(self.infos)

    def subset(self, idx) -> "GameSet":
        """The games `idx` (ints, in that order) with this set's vocab, phrasing and limits: sets split from one
        `load_games` call share one vocabulary (one LM) and one compiled step."""
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        if idx.size == 0 or idx.min() < 0 or idx.max() >= len(self):
            raise ValueError(f"GameSet.subset: indices must be in [0, {len(self)}) and not empty; got {idx.tolist()}.")
        return GameSet(scenes=jax.tree.map(lambda x: x[jnp.asarray(idx)], self.scenes), vocab=self.vocab,
                       text=self.text, infos=tuple(self.infos[i] for i in idx), limits=self.limits)


def _same_phrasing(a: Phrases, b: Phrases) -> bool:
    return dataclasses.replace(a, task="") == dataclasses.replace(b, task="")


def load_games(paths, limits: Limits | None = None, vocab: Vocab | None = None) -> GameSet:
    """Parses `game.tw-pddl` files into one batched `Scene`.

    Args:
      paths: game files (or folders holding a `game.tw-pddl`).
      limits: static shape limits (default `Limits()`).
      vocab: an existing vocab to reuse (every name and phrase must be in it); default: built from these games.
    Returns:
      a `GameSet`; `scenes` has a leading axis of len(paths), in the order given.
    """
    limits = limits or Limits()
    paths = [os.path.join(p, "game.tw-pddl") if os.path.isdir(p) else p for p in paths]
    if not paths:
        raise ValueError("load_games: no game files given.")
    infos = tuple(compile_info(parse_game_file(p)) for p in paths)
    for info in infos[1:]:
        if not _same_phrasing(info.phrases, infos[0].phrases):
            raise GameFormatError(f"{info.path}: its grammar's phrasing differs from {infos[0].path}'s; one batch "
                                  "shares one phrasing. Load these games in separate load_games calls.")
    vocab = vocab or build_vocab(infos)
    scenes = [compile_scene(info, vocab, limits) for info in infos]
    stacked = jax.tree.map(lambda *xs: jnp.asarray(np.stack(xs)), *scenes)
    return GameSet(scenes=stacked, vocab=vocab, text=TextSpec.build(infos[0].phrases, vocab), infos=infos,
                   limits=limits)
