"""Procedural ALFWorld scenes for the six task types, exported as `game.tw-pddl` files.

`generate_game(seed, task_type, template)` writes a new PDDL problem (rooms of ALFWorld's receptacle and object
types, plausible placements, one of the six goal shapes) and pairs it with the PDDL domain and grammar of a real
`game.tw-pddl` (`template`), whose task line it replaces. The result is a game the real engine plays too, and
`load_games` reads it like any other, so training is not limited to the released games.

Ids follow ALFRED's mangling (`Apple_bar__plus_01_dot_20_bar_...`, sinks as `Sink_bar_..._bar_SinkBasin`), so
the demangler numbers them as in the real data.
"""

from __future__ import annotations

import json
import os
import random
import re

from .data import TASK_TYPES  # the six task types, in ALFWorld's order
from .pddl import GameFormatError

__all__ = ["TASK_TYPES", "ROOMS", "generate_problem", "generate_game", "write_game"]

# Receptacle types per room: (Type, openable, (min, max) count). Object types: (Type, properties, where it goes).
_OPEN = True
ROOMS = {
    "kitchen": {
        "receptacles": [("Cabinet", _OPEN, (3, 9)), ("Drawer", _OPEN, (1, 5)), ("CounterTop", False, (1, 3)),
                        ("DiningTable", False, (0, 1)), ("Fridge", _OPEN, (1, 1)), ("Microwave", _OPEN, (1, 1)),
                        ("SinkBasin", False, (1, 1)), ("StoveBurner", False, (2, 4)), ("GarbageCan", False, (1, 1)),
                        ("Shelf", False, (0, 3)), ("CoffeeMachine", False, (1, 1)), ("Toaster", False, (0, 1))],
        "objects": [("Apple", "food", "CounterTop DiningTable Fridge GarbageCan Microwave SinkBasin"),
                    ("Bread", "food", "CounterTop DiningTable Fridge Microwave"),
                    ("Lettuce", "food", "CounterTop DiningTable Fridge SinkBasin"),
                    ("Tomato", "food", "CounterTop DiningTable Fridge GarbageCan SinkBasin"),
                    ("Potato", "food", "CounterTop DiningTable Fridge GarbageCan SinkBasin Microwave"),
                    ("Egg", "food", "CounterTop DiningTable Fridge GarbageCan SinkBasin Microwave"),
                    ("Mug", "dish", "Cabinet CounterTop DiningTable Fridge Microwave SinkBasin Shelf CoffeeMachine"),
                    ("Cup", "dish", "Cabinet CounterTop DiningTable Fridge Microwave SinkBasin Shelf"),
                    ("Bowl", "dish", "Cabinet CounterTop DiningTable Fridge Microwave SinkBasin Shelf"),
                    ("Plate", "dish", "Cabinet CounterTop DiningTable Fridge Microwave SinkBasin Shelf"),
                    ("Pan", "pan", "Cabinet CounterTop DiningTable Fridge SinkBasin StoveBurner"),
                    ("Pot", "pan", "Cabinet CounterTop DiningTable Fridge SinkBasin StoveBurner"),
                    ("Knife", "utensil", "CounterTop DiningTable Drawer SinkBasin"),
                    ("ButterKnife", "utensil", "CounterTop DiningTable Drawer SinkBasin"),
                    ("Fork", "utensil", "CounterTop DiningTable Drawer SinkBasin"),
                    ("Spoon", "utensil", "CounterTop DiningTable Drawer SinkBasin"),
                    ("Spatula", "utensil", "CounterTop DiningTable Drawer SinkBasin"),
                    ("Ladle", "utensil", "CounterTop DiningTable Drawer SinkBasin"),
                    ("SaltShaker", "thing", "Cabinet CounterTop DiningTable Drawer Shelf"),
                    ("PepperShaker", "thing", "Cabinet CounterTop DiningTable Drawer Shelf"),
                    ("DishSponge", "washable", "Cabinet CounterTop DiningTable Drawer SinkBasin"),
                    ("SoapBottle", "thing", "Cabinet CounterTop DiningTable GarbageCan Shelf")],
    },
    "livingroom": {
        "receptacles": [("Sofa", False, (1, 1)), ("ArmChair", False, (0, 2)), ("CoffeeTable", False, (1, 2)),
                        ("SideTable", False, (1, 3)), ("TVStand", False, (0, 1)), ("Drawer", _OPEN, (1, 6)),
                        ("Cabinet", _OPEN, (0, 4)), ("Shelf", False, (0, 4)), ("GarbageCan", False, (1, 1)),
                        ("Dresser", False, (0, 1))],
        "objects": [("RemoteControl", "thing", "Sofa ArmChair CoffeeTable SideTable TVStand Drawer Dresser"),
                    ("KeyChain", "thing", "Sofa ArmChair CoffeeTable SideTable TVStand Drawer Dresser Shelf"),
                    ("CreditCard", "thing", "Sofa ArmChair CoffeeTable SideTable Drawer Dresser Shelf"),
                    ("Laptop", "thing", "Sofa ArmChair CoffeeTable SideTable TVStand Dresser"),
                    ("Book", "thing", "Sofa ArmChair CoffeeTable SideTable Shelf Drawer Dresser"),
                    ("Pillow", "thing", "Sofa ArmChair"),
                    ("Box", "box", "Sofa ArmChair CoffeeTable SideTable TVStand Cabinet Dresser"),
                    ("Statue", "thing", "CoffeeTable SideTable Shelf TVStand Dresser Cabinet"),
                    ("Vase", "thing", "CoffeeTable SideTable Shelf TVStand Dresser Cabinet"),
                    ("Watch", "thing", "CoffeeTable SideTable Shelf Drawer Dresser"),
                    ("Newspaper", "thing", "Sofa ArmChair CoffeeTable SideTable GarbageCan"),
                    ("FloorLamp", "lamp", "")],
    },
    "bedroom": {
        "receptacles": [("Bed", False, (1, 2)), ("Desk", False, (1, 2)), ("Drawer", _OPEN, (2, 8)),
                        ("Dresser", False, (0, 1)), ("SideTable", False, (1, 2)), ("Shelf", False, (0, 5)),
                        ("GarbageCan", False, (1, 1)), ("Safe", _OPEN, (0, 1)), ("LaundryHamper", False, (0, 1))],
        "objects": [("AlarmClock", "thing", "Desk Dresser SideTable Shelf"),
                    ("Book", "thing", "Bed Desk Dresser SideTable Shelf Drawer"),
                    ("CD", "thing", "Desk Dresser SideTable Shelf Drawer GarbageCan Safe"),
                    ("CellPhone", "thing", "Bed Desk Dresser SideTable Shelf Drawer Safe"),
                    ("CreditCard", "thing", "Desk Dresser SideTable Shelf Drawer Safe"),
                    ("KeyChain", "thing", "Desk Dresser SideTable Shelf Drawer Safe"),
                    ("Laptop", "thing", "Bed Desk Dresser SideTable"),
                    ("Pen", "thing", "Desk Dresser SideTable Shelf Drawer GarbageCan"),
                    ("Pencil", "thing", "Desk Dresser SideTable Shelf Drawer GarbageCan"),
                    ("Pillow", "thing", "Bed"),
                    ("TeddyBear", "thing", "Bed Desk Dresser"),
                    ("Mug", "dish", "Desk Dresser SideTable Shelf"),
                    ("DeskLamp", "lamp", "")],
    },
    "bathroom": {
        "receptacles": [("Toilet", False, (1, 1)), ("SinkBasin", False, (1, 2)), ("BathtubBasin", False, (0, 1)),
                        ("Cabinet", _OPEN, (1, 4)), ("CounterTop", False, (1, 1)), ("Drawer", _OPEN, (0, 4)),
                        ("GarbageCan", False, (1, 1)), ("TowelHolder", False, (0, 1)),
                        ("HandTowelHolder", False, (0, 1)), ("ToiletPaperHanger", False, (0, 1)),
                        ("Shelf", False, (0, 2))],
        "objects": [("SoapBar", "washable", "Toilet SinkBasin BathtubBasin Cabinet CounterTop GarbageCan Shelf"),
                    ("SoapBottle", "thing", "Toilet Cabinet CounterTop GarbageCan Shelf"),
                    ("Cloth", "washable", "Toilet SinkBasin BathtubBasin Cabinet CounterTop Drawer GarbageCan"),
                    ("HandTowel", "thing", "HandTowelHolder CounterTop"),
                    ("Towel", "thing", "TowelHolder CounterTop"),
                    ("ToiletPaper", "thing", "Toilet Cabinet CounterTop Drawer GarbageCan ToiletPaperHanger Shelf"),
                    ("SprayBottle", "thing", "Toilet Cabinet CounterTop Drawer GarbageCan Shelf"),
                    ("Candle", "thing", "Toilet Cabinet CounterTop Drawer Shelf"),
                    ("TissueBox", "thing", "Toilet Cabinet CounterTop Drawer GarbageCan Shelf"),
                    ("DishSponge", "washable", "Toilet Cabinet CounterTop Drawer Shelf"),
                    ("Plunger", "thing", "Cabinet"), ("ScrubBrush", "thing", "Cabinet")],
    },
}
_PROPS = {"food": ("cleanable", "heatable", "coolable"), "dish": ("cleanable", "heatable", "coolable"),
          "pan": ("cleanable", "coolable"), "utensil": ("cleanable",), "washable": ("cleanable",), "thing": (),
          "box": (), "lamp": ()}
_RECEPTACLE_OBJECTS = {"Mug", "Cup", "Bowl", "Plate", "Pan", "Pot", "Box"}
_TASK_TEXT = {
    "pick_and_place_simple": "put a {o} in {r}.",
    "look_at_obj_in_light": "look at {o} under the {l}.",
    "pick_clean_then_place_in_recep": "put a clean {o} in {r}.",
    "pick_heat_then_place_in_recep": "put a hot {o} in {r}.",
    "pick_cool_then_place_in_recep": "put a cool {o} in {r}.",
    "pick_two_obj_and_place": "find two {o} and put them in {r}.",
}


def _coord(rng):
    v = rng.uniform(-4, 4)
    s = f"{abs(v):05.2f}".replace(".", "_dot_")
    return ("_plus_" if v >= 0 else "_minus_") + s


def _mangle(typ, rng, basin=False):
    base = "Sink" if typ == "SinkBasin" else "Bathtub" if typ == "BathtubBasin" else typ
    mid = "_bar_".join(_coord(rng) for _ in range(3))
    return f"{base}_bar_{mid}" + (f"_bar_{typ}" if basin else "")


def generate_problem(seed: int, task_type: str):
    """A random scene and goal: returns (pddl_problem text, task description)."""
    if task_type not in TASK_TYPES:
        raise ValueError(f"unknown task type {task_type!r}; choose one of {TASK_TYPES}.")
    rng = random.Random(seed)
    needs = {"pick_clean_then_place_in_recep": "cleanable", "pick_heat_then_place_in_recep": "heatable",
             "pick_cool_then_place_in_recep": "coolable"}.get(task_type)
    for _ in range(100):
        room_name = rng.choice(sorted(ROOMS))
        room = ROOMS[room_name]
        if task_type == "look_at_obj_in_light" and not any(p == "lamp" for _, p, _ in room["objects"]):
            continue
        if needs and not any(needs in _PROPS[p] for _, p, _ in room["objects"]):
            continue
        break
    receps = []
    for typ, openable, (lo, hi) in room["receptacles"]:
        for _ in range(rng.randint(lo, hi)):
            rid = _mangle(typ, rng, basin=typ.endswith("Basin"))
            lid = f"loc_bar_{rng.randint(-9, 12)}_bar_{len(receps)}_bar_{rng.randint(0, 3)}_bar_{rng.choice([0, 30, 45, 60])}"
            receps.append((rid, typ, openable, lid.replace("-", "_minus_")))
    types_present = {t for _, t, _, _ in receps}
    app = {"cleanable": "SinkBasin", "heatable": "Microwave", "coolable": "Fridge"}
    if needs and app[needs] not in types_present:
        return generate_problem(seed + 7919, task_type)
    objects = []   # (id, type, props, receptacle id)
    pool = [o for o in room["objects"] if o[1] != "lamp"]
    for typ, kind, where in pool:
        homes = [r for r in receps if r[1] in where.split()]
        if not homes or rng.random() < 0.35:
            continue
        for _ in range(rng.randint(1, 3)):
            objects.append((_mangle(typ, rng), typ, kind, rng.choice(homes)[0]))
    lamps = [o for o in room["objects"] if o[1] == "lamp"]
    if lamps:
        typ = lamps[0][0]
        surfaces = [r for r in receps if not r[2] and r[1] not in ("GarbageCan", "SinkBasin", "BathtubBasin")]
        objects.append((_mangle(typ, rng), typ, "lamp", rng.choice(surfaces)[0]))
    # the goal
    cand = [o for o in objects if o[2] != "lamp" and (not needs or needs in _PROPS[o[2]])]
    if task_type == "pick_two_obj_and_place":
        counts = {}
        for o in cand:
            counts.setdefault(o[1], []).append(o)
        cand = [v[0] for v in counts.values() if len(v) >= 2]
    if not cand:
        return generate_problem(seed + 104729, task_type)
    target = rng.choice(cand)
    otype = target[1]
    where = dict((t, w) for t, _, w in room["objects"])[otype].split()
    need = 2 if task_type == "pick_two_obj_and_place" else 1
    placed = {}
    for o in objects:
        if o[1] == otype:
            placed[o[3]] = placed.get(o[3], 0) + 1
    rtype_of = {r[0]: r[1] for r in receps}
    done_types = {rtype_of[r] for r, n in placed.items() if n >= need} if not needs else set()
    # not already solved at the start: no receptacle of the destination type holds enough targets
    dest_types = sorted({r[1] for r in receps if r[1] in where and r[1] != "GarbageCan"} - done_types)
    lamp_type = lamps[0][0] if lamps else ""
    if task_type != "look_at_obj_in_light":
        if not dest_types:
            return generate_problem(seed + 15485863, task_type)
        rtype = rng.choice(dest_types)
    agent_loc = f"loc_bar_{rng.randint(-9, 12)}_bar_99_bar_{rng.randint(0, 3)}_bar_30".replace("-", "_minus_")

    objs_decl = ["agent1 - agent"] + [f"{r[0]} - receptacle" for r in receps] + [f"{o[0]} - object" for o in objects]
    otypes = sorted({o[1] for o in objects} | {t for t, _, _ in room["objects"]})
    rtypes = sorted(types_present)
    objs_decl += [f"{t}Type - otype" for t in otypes] + [f"{t}Type - rtype" for t in rtypes]
    locs = sorted({r[3] for r in receps} | {agent_loc})
    objs_decl += [f"{l} - location" for l in locs]
    init = [f"(atLocation agent1 {agent_loc})"]
    for rid, typ, openable, lid in receps:
        init += [f"(receptacleType {rid} {typ}Type)", f"(receptacleAtLocation {rid} {lid})"]
        if openable:
            init.append(f"(openable {rid})")
    r_loc = {r[0]: r[3] for r in receps}
    for oid, typ, kind, rid in objects:
        init += [f"(objectType {oid} {typ}Type)", f"(inReceptacle {oid} {rid})", f"(objectAtLocation {oid} {r_loc[rid]})"]
        if kind == "lamp":
            init.append(f"(toggleable {oid})")
            continue
        init.append(f"(pickupable {oid})")
        init += [f"({p} {oid})" for p in _PROPS[kind]]
        if typ in _RECEPTACLE_OBJECTS:
            init.append(f"(isReceptacleObject {oid})")
    for typ, kind, where in room["objects"]:
        for rt in where.split():
            if rt in types_present:
                init.append(f"(canContain {rt}Type {typ}Type)")

    o_t, r_t = f"{otype}Type", (f"{rtype}Type" if task_type != "look_at_obj_in_light" else "")
    if task_type == "look_at_obj_in_light":
        goal = (f"(and (exists (?ot - object ?r - receptacle ?a - agent ?l - location) (and (objectType ?ot "
                f"{lamp_type}Type) (toggleable ?ot) (isToggled ?ot) (receptacleAtLocation ?r ?l) (atLocation ?a ?l) "
                f"(inReceptacle ?ot ?r))) (exists (?o - object ?a - agent) (and (objectType ?o {o_t}) "
                f"(holds ?a ?o))))")
    elif task_type == "pick_two_obj_and_place":
        goal = (f"(and (exists (?r - receptacle) (exists (?o1 - object) (and (objectType ?o1 {o_t}) "
                f"(receptacleType ?r {r_t}) (inReceptacle ?o1 ?r) (exists (?o2 - object) (and (not (= ?o1 ?o2)) "
                f"(objectType ?o2 {o_t}) (receptacleType ?r {r_t}) (inReceptacle ?o2 ?r)))))))")
    else:
        prop = {"cleanable": "(cleanable ?o) (isClean ?o)", "heatable": "(heatable ?o) (isHot ?o)",
                "coolable": "(coolable ?o) (isCool ?o)", None: ""}[needs]
        goal = (f"(and (exists (?r - receptacle) (exists (?o - object) (and {prop} (objectType ?o {o_t}) "
                f"(receptacleType ?r {r_t}) (inReceptacle ?o ?r)))))")
    problem = (f"(define (problem gen_{task_type}_{seed})\n(:domain alfred)\n(:objects\n  "
               + "\n  ".join(objs_decl) + "\n)\n(:init\n  " + "\n  ".join(init) + "\n)\n(:goal\n" + goal + "\n)\n)\n")
    task = _TASK_TEXT[task_type].format(o=otype.lower(), r=(rtype.lower() if r_t else ""), l=lamp_type.lower())
    return problem, task


def generate_game(seed: int, task_type: str, template: str) -> dict:
    """The JSON content of a new `game.tw-pddl`: `template`'s domain and grammar, a generated problem."""
    with open(template) as f:
        base = json.load(f)
    problem, task = generate_problem(seed, task_type)
    pat = re.compile(r'("task"\s*:\s*\[\s*\{\s*"rhs"\s*:\s*")((?:[^"\\]|\\.)*)(")')
    if not pat.search(base["grammar"]):
        raise GameFormatError(f"{template}: grammar has no single-alternative 'task' rule to replace.")
    rhs = json.dumps("Your task is to: " + task)[1:-1]
    grammar = pat.sub(lambda m: m.group(1) + rhs + m.group(3), base["grammar"], count=1)
    return {"pddl_domain": base["pddl_domain"], "grammar": grammar, "pddl_problem": problem, "solvable": True}


def write_game(folder: str, seed: int, task_type: str, template: str) -> str:
    """Writes `folder/<task_type>-gen-<seed>/game.tw-pddl` and returns its path."""
    path = os.path.join(folder, f"{task_type}-gen-{seed}", "game.tw-pddl")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        json.dump(generate_game(seed, task_type, template), f)
    return path
