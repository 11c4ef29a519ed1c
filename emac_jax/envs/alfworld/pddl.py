"""Host-side parsing of ALFWorld `game.tw-pddl` files: PDDL domain, PDDL problem and TextWorld grammar.

A `game.tw-pddl` file is JSON with keys `pddl_domain`, `pddl_problem`, `grammar` (and `solvable`). This module
turns the text into plain Python data (`ParsedGame`); `scene.py` turns that into arrays. Everything here runs once
per game, on the host; errors name the file and what is wrong.
"""

from __future__ import annotations

import dataclasses
import json
import re
from typing import Any

__all__ = ["GameFormatError", "ParsedGame", "parse_sexpr", "parse_game_file", "parse_game_json", "split_grammar"]


class GameFormatError(ValueError):
    """A game file that the twin cannot read: the message names the file, the problem and the fix."""


def _strip_comments(text: str) -> str:
    return "\n".join(line.split(";", 1)[0] for line in text.splitlines())


def parse_sexpr(text: str, *, where: str = "<pddl>") -> list:
    """Parses PDDL text into nested Python lists of lower-cased atoms (PDDL is case-insensitive)."""
    tokens = re.findall(r"\(|\)|[^\s()]+", _strip_comments(text))
    stack: list[list] = [[]]
    for tok in tokens:
        if tok == "(":
            stack.append([])
        elif tok == ")":
            if len(stack) == 1:
                raise GameFormatError(f"{where}: unbalanced ')' in PDDL text; the file is malformed, re-export it.")
            done = stack.pop()
            stack[-1].append(done)
        else:
            stack[-1].append(tok.lower())
    if len(stack) != 1:
        raise GameFormatError(
            f"{where}: PDDL text ends with {len(stack) - 1} unclosed '('; the file is truncated or malformed, "
            "re-download or re-export it.")
    if len(stack[0]) != 1:
        raise GameFormatError(f"{where}: expected one top-level (define ...) form, found {len(stack[0])}.")
    return stack[0][0]


@dataclasses.dataclass(frozen=True)
class ParsedGame:
    """One game as plain Python data.

    Attributes:
      path: where it came from (for error messages).
      objects: PDDL object id (lower-cased) -> PDDL type (`agent`, `location`, `receptacle`, `object`, ...).
      init: the initial facts, each a tuple `(predicate, arg, ...)`, lower-cased.
      goal: the goal formula as nested lists.
      domain_actions: action name (lower-cased) -> (parameters, precondition, effect) as nested lists.
      domain_predicates: names of the predicates the domain declares.
      grammar: the parsed grammar (`split_grammar`).
      solvable: the file's `solvable` flag (None if missing).
    """

    path: str
    objects: dict[str, str]
    init: tuple[tuple[str, ...], ...]
    goal: Any
    domain_actions: dict[str, tuple[Any, Any, Any]]
    domain_predicates: frozenset[str]
    grammar: dict[str, Any]
    solvable: bool | None


def _section(form: list, key: str) -> list | None:
    for item in form:
        if isinstance(item, list) and item and item[0] == key:
            return item
    return None


def _parse_typed_list(items: list, where: str) -> dict[str, str]:
    out: dict[str, str] = {}
    pending: list[str] = []
    i = 0
    while i < len(items):
        tok = items[i]
        if tok == "-":
            if i + 1 >= len(items) or isinstance(items[i + 1], list):
                raise GameFormatError(f"{where}: '-' without a type in a typed list; the file is malformed.")
            for name in pending:
                out[name] = items[i + 1]
            pending = []
            i += 2
            continue
        if isinstance(tok, list):
            raise GameFormatError(f"{where}: unexpected '(' in a typed list; the file is malformed.")
        pending.append(tok)
        i += 1
    for name in pending:
        out[name] = "object"
    return out


def _parse_domain(text: str, where: str):
    form = parse_sexpr(text, where=where + " (pddl_domain)")
    if not form or form[0] != "define":
        raise GameFormatError(f"{where}: pddl_domain is not a (define (domain ...)) form.")
    preds = _section(form, ":predicates")
    if preds is None:
        raise GameFormatError(f"{where}: pddl_domain has no :predicates section; the file is truncated or malformed.")
    predicates = frozenset(p[0] for p in preds[1:] if isinstance(p, list) and p)
    actions = {}
    for item in form:
        if isinstance(item, list) and item and item[0] == ":action":
            name = item[1]
            fields = {item[i]: item[i + 1] for i in range(2, len(item) - 1, 2)}
            params = _parse_typed_list(fields.get(":parameters", []), where)
            actions[name] = (params, fields.get(":precondition", []), fields.get(":effect", []))
    return actions, predicates


def _parse_problem(text: str, where: str):
    form = parse_sexpr(text, where=where + " (pddl_problem)")
    if not form or form[0] != "define":
        raise GameFormatError(f"{where}: pddl_problem is not a (define (problem ...)) form.")
    objs = _section(form, ":objects")
    init = _section(form, ":init")
    goal = _section(form, ":goal")
    for key, val in ((":objects", objs), (":init", init), (":goal", goal)):
        if val is None:
            raise GameFormatError(f"{where}: pddl_problem has no {key} section; the file is truncated or malformed.")
    objects = _parse_typed_list(objs[1:], where + " (:objects)")
    facts = []
    for fact in init[1:]:
        if not isinstance(fact, list) or not fact or any(isinstance(a, list) for a in fact):
            raise GameFormatError(f"{where}: :init holds a non-atomic fact {fact!r}; only ground atoms are supported.")
        facts.append(tuple(fact))
    if len(goal) != 2:
        raise GameFormatError(f"{where}: :goal must hold exactly one formula.")
    return objects, tuple(facts), goal[1]


_ACTION_RE = re.compile(r"action\s+(\w+)\s*\{(.*?)\n\}", re.S)
_FIELD_RE = re.compile(r'(template|feedback)\s*::\s*"((?:[^"\\]|\\.)*)"\s*;')
_GRAMMAR_RE = re.compile(r'grammar\s*::\s*"""(.*?)"""\s*;', re.S)


def split_grammar(text: str, *, where: str = "<grammar>") -> dict[str, Any]:
    """Parses the TextWorld grammar of a game.

    Returns {"rules": {symbol: [ {"rhs": str, "condition": str|None}, ... ]},
             "actions": {action name (lower-cased): {"template": str, "feedback": str}}}.
    The top-level `grammar :: \"\"\"{json}\"\"\";` block and each action's own `grammar` block are merged into
    one rule table (symbols are unique across them in ALFWorld's files; a clash is an error).
    """
    rules: dict[str, list[dict[str, Any]]] = {}

    def add_rules(block: str, origin: str):
        try:
            table = json.loads(block)
        except json.JSONDecodeError as e:
            raise GameFormatError(f"{where}: the {origin} grammar block is not valid JSON ({e}); the file is "
                                  "truncated or malformed.") from None
        for sym, alts in table.items():
            if sym in rules:
                raise GameFormatError(f"{where}: grammar symbol {sym!r} is defined twice ({origin}).")
            rules[sym] = [{"rhs": a["rhs"], "condition": a.get("condition")} for a in alts]

    first = _GRAMMAR_RE.search(text)
    if first is None or text[:first.start()].strip():
        raise GameFormatError(f"{where}: grammar does not start with a `grammar :: \"\"\"...\"\"\";` block.")
    add_rules(first.group(1), "top-level")
    rest = text[first.end():]
    actions = {}
    for m in _ACTION_RE.finditer(rest):
        name, body = m.group(1), m.group(2)
        fields = {k: json.loads('"' + v + '"') for k, v in _FIELD_RE.findall(body)}
        if "template" not in fields or "feedback" not in fields:
            raise GameFormatError(f"{where}: grammar action {name!r} lacks a template or feedback line.")
        sub = _GRAMMAR_RE.search(body)
        if sub is not None:
            add_rules(sub.group(1), f"action {name!r}")
        actions[name.lower()] = fields
    if not actions:
        raise GameFormatError(f"{where}: grammar defines no actions; the file is truncated or malformed.")
    return {"rules": rules, "actions": actions}


def parse_game_json(data: dict, *, where: str) -> ParsedGame:
    """Parses the JSON content of one `game.tw-pddl` file (see `parse_game_file`)."""
    for key in ("pddl_domain", "pddl_problem", "grammar"):
        if key not in data or not isinstance(data[key], str):
            raise GameFormatError(f"{where}: missing string field {key!r}; is this an ALFWorld game.tw-pddl file?")
    actions, predicates = _parse_domain(data["pddl_domain"], where)
    objects, init, goal = _parse_problem(data["pddl_problem"], where)
    grammar = split_grammar(data["grammar"], where=where)
    return ParsedGame(path=where, objects=objects, init=init, goal=goal, domain_actions=actions,
                      domain_predicates=predicates, grammar=grammar, solvable=data.get("solvable"))


def parse_game_file(path: str) -> ParsedGame:
    """Reads and parses one `game.tw-pddl` file. Raises `GameFormatError` naming the file on any problem."""
    from .data import read_game_json

    return parse_game_json(read_game_json(path), where=str(path))
