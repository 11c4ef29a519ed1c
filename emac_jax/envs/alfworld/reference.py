"""A plain-Python model of ALFWorld's text engine, over one parsed game (the twin's host-side oracle).

It implements the rules of ALFWorld's PDDL domain and the phrasing of the game's grammar with sets and strings,
one game at a time, so tests can drive the jitted twin and this model side by side on any command sequence (the
transcripts cover only the sequences that were recorded). It is slow (Python) but needs no real engine.
"""

from __future__ import annotations

from .pddl import ParsedGame
from .info import GameInfo, compile_info

__all__ = ["ReferenceGame"]


class ReferenceGame:
    """One ALFWorld game played in Python.

    `reset() -> (obs, admissible, won)`; `step(cmd) -> (obs, admissible, won, done)`; admissible is sorted.
    """

    def __init__(self, game: ParsedGame | GameInfo):
        self.info = game if isinstance(game, GameInfo) else compile_info(game)

    # ---- state -------------------------------------------------------------------------------------------------
    def reset(self):
        info = self.info
        self.loc = info.agent_loc
        self.opened = set()
        self.in_recep = set(info.in_recep)            # (object, receptacle) pairs
        self.obj_at = {o: set(ls) for o, ls in info.obj_at.items()}
        self.held = None
        self.not_in = set()
        self.clean, self.hot, self.cool, self.sliced, self.toggled = set(), set(), set(), set(), set()
        self.cool |= set(info.init_cool)
        self.won = False
        obs = info.phrases.intro_text(self._look(intro=True))
        return obs, self.admissible(), self.won

    # ---- text --------------------------------------------------------------------------------------------------
    def _items(self, objs):
        ph = self.info.phrases
        return ph.join([ph.item(self.info.name[o]) for o in sorted(objs)])

    def _recep_text(self, r):
        info, ph = self.info, self.info.phrases
        inside = [o for o, rr in self.in_recep if rr == r]
        if r in info.openable:
            if r in self.opened:
                return ph.fill(ph.recep_open, R=info.name[r], LIST=self._items(inside))
            return ph.fill(ph.recep_closed, R=info.name[r])
        return ph.fill(ph.recep_on, R=info.name[r], LIST=self._items(inside))

    def _look(self, intro=False):
        info, ph = self.info, self.info.phrases
        here = [r for r in info.receptacles if info.recep_loc[r] == self.loc]
        if here:
            # TextWorld keeps a fact not_inreceptacle(o, r) once (inReceptacle o r) is deleted by a pickup;
            # the list has one entry per such fact whose o and r are both here.
            floor = [o for o, r in sorted(self.not_in) if self.loc in self.obj_at.get(o, ()) and r in here]
            return ph.fill(ph.look_facing, LIST=ph.plain_list([info.name[r] for r in here]), FLOOR=self._items(floor))
        shown = info.receptacles if intro else []
        return ph.fill(ph.look_middle, APPL=ph.join([ph.item(info.name[r]) for r in shown]))

    # ---- rules -------------------------------------------------------------------------------------------------
    def _here(self, r):
        return self.info.recep_loc[r] == self.loc

    def _visible(self, r):
        return r not in self.info.openable or r in self.opened

    def commands(self):
        """{command string: (verb, args)} of every admissible command now."""
        info = self.info
        out = {"look": ("look",), "inventory": ("inventory",)}
        for r in info.receptacles:
            n = info.name[r]
            if not self._here(r):
                out[f"go to {n}"] = ("goto", r)
            else:
                out[f"examine {n}"] = ("examine_r", r)
                if r in info.openable:
                    out[("close " if r in self.opened else "open ") + n] = ("close" if r in self.opened else "open", r)
                if self.held is not None:
                    h = self.held
                    if self._visible(r) and (info.rtype[r], info.otype[h]) in info.can_contain:
                        out[f"put {info.name[h]} in/on {n}"] = ("put", r)
                    if h in info.heatable and info.rtype[r] == "microwavetype":
                        out[f"heat {info.name[h]} with {n}"] = ("heat", r)
                    if h in info.coolable and info.rtype[r] == "fridgetype":
                        out[f"cool {info.name[h]} with {n}"] = ("cool", r)
                    if h in info.cleanable and info.rtype[r] in ("sinktype", "sinkbasintype"):
                        out[f"clean {info.name[h]} with {n}"] = ("clean", r)
        for o, r in sorted(self.in_recep):
            if not self._here(r):
                continue
            n = info.name[o]
            if self._visible(r):
                if o in info.pickupable and self.held is None:
                    out[f"take {n} from {info.name[r]}"] = ("take", o, r)
            if o in info.toggleable:
                out[f"use {n}"] = ("use", o)
        if self.held is not None:
            out[f"examine {info.name[self.held]}"] = ("examine_o", self.held)
            if info.otype[self.held] in ("knifetype", "butterknifetype"):
                for o, ls in self.obj_at.items():
                    if self.loc in ls and o in info.sliceable:
                        out[f"slice {info.name[o]} with {info.name[self.held]}"] = ("slice", o)
        return out

    def admissible(self):
        return sorted(self.commands())

    def step(self, cmd: str):
        info, ph = self.info, self.info.phrases
        table = self.commands()
        if cmd not in table:
            return ph.nothing, self.admissible(), self.won, self.won
        verb, *args = table[cmd]
        if verb == "look":
            obs = self._look()
        elif verb == "inventory":
            obs = (ph.fill(ph.inv_some, LIST=ph.item(info.name[self.held])) if self.held is not None
                   else ph.fill(ph.inv_none))
        elif verb == "goto":
            (r,) = args
            self.loc = info.recep_loc[r]
            obs = ph.fill(ph.goto, L=info.name[self.loc], RECEP=self._recep_text(r))
        elif verb == "examine_r":
            obs = self._recep_text(args[0])
        elif verb == "open":
            self.opened.add(args[0])
            obs = ph.fill(ph.open, R=info.name[args[0]], RECEP=self._recep_text(args[0]))
        elif verb == "close":
            self.opened.discard(args[0])
            obs = ph.fill(ph.close, R=info.name[args[0]])
        elif verb == "take":
            o, r = args
            self.in_recep.discard((o, r))
            self.not_in.add((o, r))
            self.obj_at[o].discard(self.loc)
            self.held = o
            obs = ph.fill(ph.take, O=info.name[o], R=info.name[r])
        elif verb == "put":
            (r,) = args
            o = self.held
            self.in_recep.add((o, r))
            self.not_in.discard((o, r))
            self.obj_at.setdefault(o, set()).add(self.loc)
            self.held = None
            obs = ph.fill(ph.put, O=info.name[o], R=info.name[r])
        elif verb in ("heat", "cool", "clean"):
            (r,) = args
            o = self.held
            if verb == "heat":
                self.hot.add(o)
                self.cool.discard(o)
            elif verb == "cool":
                self.cool.add(o)
                self.hot.discard(o)
            else:
                self.clean.add(o)
            obs = ph.fill(getattr(ph, verb), O=info.name[o], R=info.name[r])
        elif verb == "use":
            self.toggled.add(args[0])
            obs = self._alts(ph.toggle_alts, args[0])
        elif verb == "slice":
            self.sliced.add(args[0])
            obs = ph.fill(ph.slice, O=info.name[args[0]], K=info.name[self.held])
        elif verb == "examine_o":
            o = args[0]
            obs = self._alts(ph.examine_alts, o)
        else:  # pragma: no cover
            raise AssertionError(verb)
        self.won = self.won or self._goal()
        return obs, self.admissible(), self.won, self.won

    def props(self, o):
        """bool tuple over `phrases.OBJ_PROPS` for object o now."""
        info = self.info
        return (o in info.isreceptacleobject, o in self.clean, o in self.hot, o in self.cool, o in self.sliced,
                o in info.toggleable, o in self.toggled, False, o in info.sliceable)

    def _alts(self, alts, o):
        info, ph = self.info, self.info.phrases
        p = self.props(o)
        for need_t, need_f, tmpl in alts:
            if all(x for x, n in zip(p, need_t) if n) and not any(x for x, n in zip(p, need_f) if n):
                inner = [i for i, outer in info.inner_of.items() if outer == o]
                return ph.fill(tmpl, O=info.name[o], LIST=self._items(inner))
        raise AssertionError("unreachable: the last alternative is unconditional")

    def _goal(self):
        g, info = self.info.goal, self.info
        if g.kind == "light":
            lamp_on = any(info.otype[o] == g.toggle_otype and o in self.toggled and self._here(r)
                          for o, r in self.in_recep)
            holds = self.held is not None and info.otype[self.held] == g.otype
            return lamp_on and holds
        props = {"isclean": self.clean, "ishot": self.hot, "iscool": self.cool, "issliced": self.sliced}
        for r in info.receptacles:
            if info.rtype[r] != g.rtype:
                continue
            n = sum(1 for o, rr in self.in_recep if rr == r and info.otype[o] == g.otype
                    and all(o in props[p] for p in g.props) and all(o in getattr(info, s) for s in g.statics))
            if n >= g.count:
                return True
        return False
