"""Finding ALFWorld's games on disk: `$ALFWORLD_DATA/json_2.1.1/<split>/<task>-.../<trial>/game.tw-pddl`."""

from __future__ import annotations

import glob
import json
import os

__all__ = ["SPLITS", "TASK_TYPES", "data_root", "filtered_games", "read_game_json", "task_type_of", "balanced_games"]

SPLITS = ("train", "valid_seen", "valid_unseen", "valid_train")


def data_root(root: str | None = None) -> str:
    """`root`, else `$ALFWORLD_DATA` (ALFWorld's convention); a ValueError says what to set when neither is."""
    root = root or os.environ.get("ALFWORLD_DATA")
    if not root:
        raise ValueError("no ALFWorld data: set ALFWORLD_DATA to the folder holding json_2.1.1/ (or pass root=)")
    if not os.path.isdir(os.path.join(root, "json_2.1.1")):
        raise ValueError(f"{root!r} has no json_2.1.1/ folder; point ALFWORLD_DATA at the folder that holds it")
    return root


def filtered_games(root: str | None = None, splits=("valid_seen",)) -> list[str]:
    """The `game.tw-pddl` paths of `splits` that ALFWorld's own filter keeps (`AlfredTWEnv.collect_game_files`:
    no `movable` or `Sliced` task folders, `solvable` true), sorted within each split."""
    root = data_root(root)
    if isinstance(splits, str):
        splits = (splits,)
    out = []
    for split in splits:
        folder = os.path.join(root, "json_2.1.1", split)
        if not os.path.isdir(folder):
            raise ValueError(f"{folder!r} does not exist; the splits here are "
                             f"{sorted(os.listdir(os.path.join(root, 'json_2.1.1')))}")
        found = sorted(glob.glob(os.path.join(folder, "*", "*", "game.tw-pddl")))
        if not found:
            raise ValueError(f"{folder!r} holds no games (no <task>/<trial>/game.tw-pddl under it); point "
                             "ALFWORLD_DATA at a complete copy of ALFWorld's json_2.1.1/.")
        for p in found:
            if "movable" in p or "Sliced" in p:
                continue
            if read_game_json(p).get("solvable"):
                out.append(p)
    return out


GAME_KEYS = {"pddl_domain": str, "pddl_problem": str, "solvable": bool}  # what every game.tw-pddl holds (+ grammar)


def read_game_json(path: str) -> dict:
    """The JSON object of a `game.tw-pddl` file; a `pddl.GameFormatError` naming the file when it is truncated, not
    text, or not a JSON object."""
    from .pddl import GameFormatError

    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except json.JSONDecodeError as e:
        raise GameFormatError(f"{path}: not valid JSON ({e}); the file is truncated or corrupt, re-download it.") \
            from None
    except UnicodeDecodeError as e:
        raise GameFormatError(f"{path}: not a text file ({e}); is this a game.tw-pddl file?") from None
    if not isinstance(data, dict):
        raise GameFormatError(f"{path}: top-level JSON is not an object; is this a game.tw-pddl file?")
    missing = [k for k, kind in GAME_KEYS.items() if not isinstance(data.get(k), kind)]
    if missing:
        raise GameFormatError(f"{path}: no {', '.join(missing)} (a game.tw-pddl holds {', '.join(GAME_KEYS)}); the "
                              "file is truncated or not a game, re-download it.")
    return data


TASK_TYPES = ("pick_and_place_simple", "look_at_obj_in_light", "pick_clean_then_place_in_recep",
              "pick_heat_then_place_in_recep", "pick_cool_then_place_in_recep", "pick_two_obj_and_place")


def task_type_of(path: str) -> str:
    """The task type of a game path: the prefix of its task folder (`<split>/<type>-.../<trial>/game.tw-pddl`, e.g.
    `pick_and_place_simple`) or, for the generator's games (`<folder>/<type>-gen-<seed>/game.tw-pddl`), of its
    own folder."""
    parent = os.path.dirname(path)
    task, own = (os.path.basename(f).split("-")[0] for f in (os.path.dirname(parent), parent))
    return own if task not in TASK_TYPES and own in TASK_TYPES else task


def balanced_games(paths, n: int) -> list[str]:
    """`n` of `paths` (all when n is 0 or at least len(paths)), the task types taking turns (round robin in the
    order the types first appear), so that a cut of a sorted split is not all of one type. Deterministic."""
    paths = list(paths)
    if not n or n >= len(paths):
        return paths
    by_type: dict = {}
    for p in paths:
        by_type.setdefault(task_type_of(p), []).append(p)
    out, queues = [], [list(v) for v in by_type.values()]
    while len(out) < n:
        for q in queues:
            if q and len(out) < n:
                out.append(q.pop(0))
    return out
