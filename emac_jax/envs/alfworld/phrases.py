"""The phrasing of every feedback line, read from a game's TextWorld grammar.

The twin implements the *structure* of ALFWorld's feedback (which rule fires, which entity fills which slot,
which list is listed) as fixed code; the *words* come from the grammar inside each `game.tw-pddl`. This module
compiles the grammar's rules into `Template`s: tuples whose parts are literal strings or slot names (upper case,
e.g. `"R"`, `"LIST"`). A rule whose placeholders the twin does not know is an error naming the rule and the file.

Conditions of multi-alternative rules (examineObject, toggleObject) are compiled into `(need_true, need_false)`
masks over the object properties `OBJ_PROPS`, so the jitted step picks the first alternative that holds.
"""

from __future__ import annotations

import dataclasses
import re

from .pddl import GameFormatError

__all__ = ["OBJ_PROPS", "Template", "Phrases", "compile_phrases"]

Template = tuple  # parts: str literals and slot names (see `_SLOTS`)

# Object properties that examineObject / toggleObject conditions may test (the order fixes mask columns).
# `not_X` is TextWorld's explicit negative fact, present only once an action deleted X (never, for istoggled).
OBJ_PROPS = ("isreceptacleobject", "isclean", "ishot", "iscool", "issliced", "toggleable", "istoggled",
             "not_istoggled", "sliceable")

_SLOTS = {"L", "R", "O", "K", "LIST", "RECEP", "LOOK", "TASK", "FACING", "FLOOR", "APPL"}
_ITEM_O = "[{o.indefinite + ' ' + o.name | %s}]"


@dataclasses.dataclass(frozen=True)
class Phrases:
    """Compiled templates of one game (all strings; `Vocab` turns literals into tokens)."""

    intro: Template
    task: str
    goto: Template
    open: Template
    close: Template
    take: Template
    put: Template
    inv_some: Template
    inv_none: Template
    recep_open: Template
    recep_closed: Template
    recep_on: Template
    examine_alts: tuple  # of (need_true: tuple[bool], need_false: tuple[bool], Template)
    toggle_alts: tuple   # same
    heat: Template
    cool: Template
    clean: Template
    slice: Template
    look_facing: Template
    look_middle: Template
    sep: str
    last_sep: str
    empty: str
    item_join: str       # between indefinite and name (`' '`)
    commands: tuple      # ((command kind, format string with {r} {o} {k}), ...) from the grammar's templates
    nothing: str = "Nothing happens."

    # ---- string rendering (the Python reference) -----------------------------------------------------------
    @staticmethod
    def fill(template: Template, **slots) -> str:
        return "".join(slots[p] if p in _SLOTS else p for p in template)

    def item(self, name: str, indefinite: str = "a") -> str:
        return indefinite + self.item_join + name

    def join(self, items) -> str:
        return self.plain_list(items)

    def plain_list(self, items) -> str:
        items = list(items)
        if not items:
            return self.empty
        if len(items) == 1:
            return items[0]
        return self.sep.join(items[:-1]) + self.last_sep + items[-1]

    def intro_text(self, look: str) -> str:
        return self.fill(self.intro, LOOK=look, TASK=self.task)


def _template(rhs: str, placeholders: dict[str, str], *, rule: str, where: str) -> Template:
    parts: list[str] = []
    pattern = "|".join(re.escape(p) for p in sorted(placeholders, key=len, reverse=True))
    pos = 0
    for m in re.finditer(pattern, rhs) if placeholders else ():
        parts.append(rhs[pos:m.start()])
        parts.append(placeholders[m.group(0)])
        pos = m.end()
    parts.append(rhs[pos:])
    for p in parts:
        if p not in _SLOTS and re.search(r"[{}#\[\]]", p):
            raise GameFormatError(
                f"{where}: grammar rule {rule!r} has a placeholder the twin does not implement in {rhs!r} "
                f"(known here: {sorted(placeholders)}). Extend emac_jax/envs/alfworld/phrases.py for it.")
    return tuple(p for p in parts if p != "")


def _cond_masks(cond: str | None, var: str, *, rule: str, where: str):
    need_t = [False] * len(OBJ_PROPS)
    need_f = [False] * len(OBJ_PROPS)
    if cond:
        for lit in cond.split("&"):
            m = re.fullmatch(r"\s*(\w+)\((\w+):object\)\s*", lit)
            if m is None or m.group(2) != var or m.group(1) not in OBJ_PROPS:
                raise GameFormatError(f"{where}: grammar rule {rule!r} has a condition {lit.strip()!r} the twin "
                                      f"does not implement (known: {OBJ_PROPS} of {var}).")
            need_t[OBJ_PROPS.index(m.group(1))] = True
    return tuple(need_t), tuple(need_f)


def compile_phrases(grammar: dict, *, where: str) -> Phrases:
    """Builds the `Phrases` of one game from its parsed grammar (`pddl.split_grammar`)."""
    rules = grammar["rules"]

    def one(sym: str, ph: dict[str, str], alt: int | None = None) -> Template:
        if sym not in rules:
            raise GameFormatError(f"{where}: grammar lacks the rule {sym!r}; the file is truncated or not ALFWorld's.")
        alts = rules[sym]
        if alt is None and len(alts) != 1:
            raise GameFormatError(f"{where}: grammar rule {sym!r} has {len(alts)} alternatives; the twin expects 1.")
        return _template(alts[alt or 0]["rhs"], ph, rule=sym, where=where)

    def by_cond(sym: str, cond: str | None) -> dict:
        for a in rules.get(sym, []):
            if a["condition"] == cond:
                return a
        raise GameFormatError(f"{where}: grammar rule {sym!r} lacks the alternative with condition {cond!r}.")

    recep_list = _ITEM_O % "inreceptacle(o:object, r:receptacle)"
    er = "examineReceptacle.feedback"
    recep_open = _template(by_cond(er, "openable(r:receptacle) & opened(r:receptacle)")["rhs"],
                           {"{r.name}": "R", recep_list: "LIST"}, rule=er, where=where)
    recep_closed = _template(by_cond(er, "openable(r:receptacle)")["rhs"], {"{r.name}": "R"}, rule=er, where=where)
    recep_on = _template(by_cond(er, None)["rhs"], {"{r.name}": "R", recep_list: "LIST"}, rule=er, where=where)
    if len(rules[er]) != 3:
        raise GameFormatError(f"{where}: grammar rule {er!r} has {len(rules[er])} alternatives; the twin expects 3.")

    inv = "inventory.feedback"
    inv_some = _template(by_cond(inv, "holdsany(a:agent)")["rhs"],
                         {_ITEM_O % "holds(a:agent, o:object)": "LIST"}, rule=inv, where=where)
    inv_none = _template(by_cond(inv, None)["rhs"], {}, rule=inv, where=where)

    def alts(sym: str, extra: dict[str, str]):
        out = []
        for a in rules.get(sym, []):
            t, f = _cond_masks(a["condition"], "o", rule=sym, where=where)
            out.append((t, f, _template(a["rhs"], {"{o.name}": "O", **extra}, rule=sym, where=where)))
        if not out or any(out[-1][0]) or any(out[-1][1]):
            raise GameFormatError(f"{where}: grammar rule {sym!r} must end with an unconditional alternative.")
        return tuple(out)

    inner = "[{o2.indefinite + ' ' + o2.name | inreceptacleobject(o2:object, o:object)}]"
    examine_alts = alts("examineObject.feedback", {inner: "LIST"})
    toggle_alts = alts("toggleObject.feedback", {})

    look = "look.feedback"
    facing_cond = "atlocation(a:agent, l:location) & receptacleatlocation(r:receptacle, l:location)"
    look_facing = _template(by_cond(look, facing_cond)["rhs"],
                            {"#look-variations#": "FACING", "#list_objects_on_the_floor#": "FLOOR"},
                            rule=look, where=where)
    look_middle = _template(by_cond(look, None)["rhs"], {"#list_appliances#": "APPL"}, rule=look, where=where)
    facing = one("look-variations", {"[{r.name | " + facing_cond + "}]": "LIST"})
    look_facing = tuple(q for p in look_facing for q in (facing if p == "FACING" else (p,)))
    # `list_objects_on_the_floor` and `list_appliances`: a list, else 'nothing'; the item is `overview(o|r)`.
    for sym, item_sym, item_rhs in (("list_objects_on_the_floor", "overview(o)", "{o.indefinite} {o.name}"),
                                    ("list_appliances", "overview(r)", "{r.indefinite} {r.name or r.id}")):
        if len(rules.get(sym, [])) != 2 or rules[sym][1]["rhs"] != rules.get("list_empty", [{}])[0].get("rhs"):
            raise GameFormatError(f"{where}: grammar rule {sym!r} is not `[list] | nothing` as the twin expects.")
        if [a["rhs"] for a in rules.get(item_sym, [])] != [item_rhs]:
            raise GameFormatError(f"{where}: grammar rule {item_sym!r} is not {item_rhs!r} as the twin expects.")

    acts = grammar["actions"]
    cmd_src = {"look": "look", "inventory": "inventory", "goto": "gotolocation", "open": "openobject",
               "close": "closeobject", "examine_r": "examinereceptacle", "put": "putobject", "heat": "heatobject",
               "cool": "coolobject", "clean": "cleanobject", "take": "pickupobject", "use": "toggleobject",
               "slice": "sliceobject", "examine_o": "examineobject"}
    commands = []
    for kind, act in cmd_src.items():
        if act not in acts:
            raise GameFormatError(f"{where}: grammar lacks the action {act!r}; the file is truncated or not ALFWorld's.")
        fmt = acts[act]["template"].replace("[{r.name | receptacleatlocation(r:receptacle, lend:location)}]", "{r}")
        fmt = fmt.replace("{co}", "{o}").replace("{ko}", "{k}")
        if re.search(r"[\[\]#]|\{(?![rok]\})", fmt):
            raise GameFormatError(f"{where}: command template {acts[act]['template']!r} of {act!r} is not one the "
                                  "twin implements.")
        commands.append((kind, fmt))

    intro = one("intro", {"#look.feedback#": "LOOK", "#task#": "TASK"})
    task = one("task", {})
    if len(task) != 1:
        raise GameFormatError(f"{where}: grammar rule 'task' must be plain text.")
    return Phrases(
        intro=intro, task=task[0],
        goto=one("GotoLocation.feedback", {"{lend.name}": "L", "#examineReceptacle.feedback#": "RECEP"}),
        open=one("OpenObject.feedback", {"{r.name}": "R", "#examineReceptacle.feedback#": "RECEP"}),
        close=one("CloseObject.feedback", {"{r.name}": "R"}),
        take=one("PickupObject.feedback", {"{o.name}": "O", "{r.name}": "R"}),
        put=one("PutObject.feedback", {"{o.name}": "O", "{r.name}": "R"}),
        inv_some=inv_some, inv_none=inv_none,
        recep_open=recep_open, recep_closed=recep_closed, recep_on=recep_on,
        examine_alts=examine_alts, toggle_alts=toggle_alts,
        heat=one("heatObject.feedback", {"{o.name}": "O", "{r.name}": "R"}),
        cool=one("coolObject.feedback", {"{o.name}": "O", "{r.name}": "R"}),
        clean=one("cleanObject.feedback", {"{o.name}": "O", "{r.name}": "R"}),
        slice=one("sliceObject.feedback", {"{co.name}": "O", "{ko.name}": "K"}),
        look_facing=look_facing, look_middle=look_middle,
        sep=rules["list_separator"][0]["rhs"], last_sep=rules["list_last_separator"][0]["rhs"],
        empty=rules["list_empty"][0]["rhs"], item_join=" ", commands=tuple(commands),
    )
