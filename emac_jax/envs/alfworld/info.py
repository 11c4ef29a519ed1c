"""One parsed game as host-side structured data (`GameInfo`): entities, static facts, initial state, goal, phrases.

This is the step between the PDDL text (`pddl.py`) and the arrays (`scene.py`); the Python reference engine
(`reference.py`) and the scene compiler both read it. Unknown predicates, types and goal shapes are errors that
name the file.
"""

from __future__ import annotations

import dataclasses

from .names import demangle_names
from .pddl import GameFormatError, ParsedGame, parse_game_file
from .phrases import Phrases, compile_phrases

__all__ = ["GoalSpec", "GameInfo", "compile_info", "load_info", "KNOWN_ACTIONS", "STATE_PROPS", "STATIC_PROPS"]

KNOWN_ACTIONS = frozenset({
    "look", "inventory", "examinereceptacle", "examineobject", "gotolocation", "openobject", "closeobject",
    "pickupobject", "putobject", "cleanobject", "heatobject", "coolobject", "toggleobject", "sliceobject"})
STATIC_PROPS = ("openable", "pickupable", "cleanable", "heatable", "coolable", "toggleable", "sliceable",
                "isreceptacleobject", "moveable")
STATE_PROPS = ("isclean", "ishot", "iscool", "issliced", "istoggled", "ison")
_STRUCT = {"atlocation", "receptacleatlocation", "objectatlocation", "inreceptacle", "receptacletype",
           "objecttype", "cancontain", "inreceptacleobject", "opened", "holds", "holdsany"}
KNOWN_INIT = frozenset(_STRUCT | set(STATIC_PROPS) | set(STATE_PROPS))


@dataclasses.dataclass(frozen=True)
class GoalSpec:
    """A compiled PDDL goal.

    kind "place": some receptacle of type `rtype` holds `count` distinct objects of type `otype` that have every
    state property in `props` (isclean/ishot/iscool/issliced) and every static property in `statics`.
    kind "light": the agent holds an object of type `otype` while an object of type `toggle_otype`, toggled on,
    is in a receptacle at the agent's location.
    """

    kind: str
    otype: str
    rtype: str = ""
    count: int = 1
    props: tuple[str, ...] = ()
    statics: tuple[str, ...] = ()
    toggle_otype: str = ""


@dataclasses.dataclass(frozen=True)
class GameInfo:
    path: str
    name: dict            # id -> display string
    name_parts: dict      # id -> (name, number)
    receptacles: tuple    # receptacle ids, sorted
    objects: tuple        # object ids (with an objectType fact), sorted
    locations: tuple      # location ids, sorted
    agent_loc: str
    recep_loc: dict
    rtype: dict
    otype: dict
    statics: dict         # prop -> frozenset of ids
    in_recep: frozenset   # (object, receptacle) pairs (initial; an object may be in two)
    obj_at: dict          # object -> frozenset of locations (initial)
    inner_of: dict        # inner object -> outer object (inReceptacleObject)
    can_contain: frozenset
    init_state: dict      # state prop -> frozenset of objects
    goal: GoalSpec
    phrases: Phrases

    def __getattr__(self, item):  # info.openable, info.heatable, ...: static property sets
        statics = self.__dict__.get("statics", {})
        if item in statics:
            return statics[item]
        if item == "receptacle_object":
            return statics["isreceptacleobject"]
        if item == "init_cool":
            return self.__dict__.get("init_state", {})["iscool"]
        raise AttributeError(item)

    @property
    def task(self) -> str:
        return self.phrases.task


def _flatten(formula, where):
    """Flattens nested and/exists into (variables: {var: type}, literals: [tuple])."""
    variables, literals = {}, []

    def walk(f):
        if not isinstance(f, list) or not f:
            raise GameFormatError(f"{where}: malformed goal formula {f!r}.")
        head = f[0]
        if head == "and":
            for g in f[1:]:
                walk(g)
        elif head == "exists":
            params, body = f[1], f[2]
            i = 0
            while i < len(params):
                if params[i] == "-":
                    i += 2
                    continue
                j = i
                while j < len(params) and params[j] != "-":
                    j += 1
                typ = params[j + 1] if j + 1 < len(params) else "object"
                for v in params[i:j]:
                    variables[v.rstrip(",")] = typ
                i = j
            walk(body)
        elif head == "not" and len(f) == 2 and isinstance(f[1], list) and f[1][0] == "=":
            literals.append(("!=",) + tuple(f[1][1:]))
        elif all(isinstance(a, str) for a in f):
            literals.append(tuple(f))
        else:
            raise GameFormatError(f"{where}: goal uses {head!r}, which the twin's goal compiler does not support "
                                  "(supported: and, exists, atoms, not =). Extend emac_jax/envs/alfworld/info.py.")

    walk(formula)
    return variables, literals


def _compile_goal(goal, where) -> GoalSpec:
    variables, lits = _flatten(goal, where)
    bad = GameFormatError(f"{where}: unsupported goal shape {goal!r}; the twin supports ALFWorld's six task types "
                          "(place, two objects, clean/heat/cool then place, look at in light).")
    by_pred = {}
    for lit in lits:
        by_pred.setdefault(lit[0], []).append(lit[1:])
    otype_of = {v: t for v, t in by_pred.pop("objecttype", [])}
    rtype_of = {v: t for v, t in by_pred.pop("receptacletype", [])}
    if "istoggled" in by_pred:
        (ot,), = by_pred["istoggled"]
        held = [o for _, o in by_pred.get("holds", [])]
        if len(held) != 1 or ot not in otype_of or held[0] not in otype_of:
            raise bad
        expected = {"toggleable", "istoggled", "receptacleatlocation", "atlocation", "inreceptacle", "holds"}
        if set(by_pred) != expected:
            raise bad
        return GoalSpec(kind="light", otype=otype_of[held[0]], toggle_otype=otype_of[ot])
    objs = [v for v, t in variables.items() if t == "object"]
    receps = [v for v, t in variables.items() if t == "receptacle"]
    if len(receps) != 1 or not 1 <= len(objs) <= 2 or set(variables.values()) - {"object", "receptacle"}:
        raise bad
    types = {otype_of.get(o) for o in objs}
    if len(types) != 1 or None in types or receps[0] not in rtype_of:
        raise bad
    props, statics = set(), set()
    for pred, args in by_pred.items():
        if pred == "inreceptacle":
            if sorted(a[0] for a in args) != sorted(objs) or any(a[1] != receps[0] for a in args):
                raise bad
        elif pred == "!=":
            if len(objs) != 2:
                raise bad
        elif pred in ("isclean", "ishot", "iscool", "issliced"):
            props.add(pred)
        elif pred in STATIC_PROPS:
            statics.add(pred)
        else:
            raise bad
    if "inreceptacle" not in by_pred or (len(objs) == 2 and "!=" not in by_pred):
        raise bad
    return GoalSpec(kind="place", otype=types.pop(), rtype=rtype_of[receps[0]], count=len(objs),
                    props=tuple(sorted(props)), statics=tuple(sorted(statics)))


def compile_info(game: ParsedGame) -> GameInfo:
    """Turns a `ParsedGame` into a `GameInfo`, checking that the twin knows every action and predicate."""
    where = game.path
    unknown = set(game.domain_actions) - KNOWN_ACTIONS
    if unknown:
        raise GameFormatError(f"{where}: the PDDL domain defines actions the twin does not implement: "
                              f"{sorted(unknown)}. Only ALFWorld's alfred domain is supported.")
    facts = {}
    for fact in game.init:
        if fact[0] not in KNOWN_INIT:
            raise GameFormatError(f"{where}: unknown predicate {fact[0]!r} in :init (fact {fact!r}); the twin "
                                  f"knows {sorted(KNOWN_INIT)}. Extend emac_jax/envs/alfworld/info.py.")
        facts.setdefault(fact[0], []).append(fact[1:])
    for ent, typ in game.objects.items():
        if typ not in ("agent", "location", "receptacle", "object", "rtype", "otype"):
            raise GameFormatError(f"{where}: object {ent!r} has unknown type {typ!r}.")
    parts = demangle_names(game.objects)
    name = {e: (f"{n} {k}" if k else f"{n} ") for e, (n, k) in parts.items()}
    rtype = {r: t for r, t in facts.get("receptacletype", [])}
    otype = {o: t for o, t in facts.get("objecttype", [])}
    for e in list(rtype) + list(otype):
        if e not in game.objects:
            raise GameFormatError(f"{where}: {e!r} is used in :init but not declared in :objects.")
    receptacles = tuple(sorted(rtype))
    objects = tuple(sorted(otype))
    locations = tuple(sorted(e for e, t in game.objects.items() if t == "location"))
    recep_loc = {}
    for r, l in facts.get("receptacleatlocation", []):
        if r in recep_loc:
            raise GameFormatError(f"{where}: receptacle {r!r} is at two locations; the twin supports one.")
        recep_loc[r] = l
    missing = [r for r in receptacles if r not in recep_loc]
    if missing:
        raise GameFormatError(f"{where}: receptacles without a location: {missing[:3]}.")
    in_recep = frozenset(tuple(x) for x in facts.get("inreceptacle", []))
    obj_at = {}
    for o, l in facts.get("objectatlocation", []):
        obj_at.setdefault(o, set()).add(l)
    agent = facts.get("atlocation", [])
    if len(agent) != 1:
        raise GameFormatError(f"{where}: expected one (atLocation agent loc) fact, found {len(agent)}.")
    inner_of = {}
    for inner, outer in facts.get("inreceptacleobject", []):
        inner_of[inner] = outer
    statics = {p: frozenset(a[0] for a in facts.get(p, [])) for p in STATIC_PROPS}
    init_state = {p: frozenset(a[0] for a in facts.get(p, [])) for p in STATE_PROPS}
    return GameInfo(
        path=where, name=name, name_parts=parts, receptacles=receptacles, objects=objects, locations=locations,
        agent_loc=agent[0][1], recep_loc=recep_loc, rtype=rtype, otype=otype, statics=statics,
        in_recep=in_recep, obj_at={o: frozenset(v) for o, v in obj_at.items()}, inner_of=inner_of,
        can_contain=frozenset(tuple(x) for x in facts.get("cancontain", [])), init_state=init_state,
        goal=_compile_goal(game.goal, where), phrases=compile_phrases(game.grammar, where=where))


def load_info(path: str) -> GameInfo:
    return compile_info(parse_game_file(path))
