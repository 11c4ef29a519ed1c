"""Finding ALFWorld's games on disk: `$ALFWORLD_DATA/json_2.1.1/<split>/<task>-.../<trial>/game.tw-pddl`."""

from __future__ import annotations

import glob
import json
import os

__all__ = ["SPLITS", "data_root", "filtered_games", "task_type_of"]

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
        for p in sorted(glob.glob(os.path.join(folder, "*", "*", "game.tw-pddl"))):
            if "movable" in p or "Sliced" in p:
                continue
            with open(p) as f:
                if json.load(f).get("solvable"):
                    out.append(p)
    return out


def task_type_of(path: str) -> str:
    """The task type of a game path (its task folder's prefix, e.g. `pick_and_place_simple`)."""
    return os.path.basename(os.path.dirname(os.path.dirname(path))).split("-")[0]
