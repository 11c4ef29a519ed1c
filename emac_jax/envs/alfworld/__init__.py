"""The vmapped ALFWorld twin: ALFWorld's text games (textworld PddlEnv + AlfredDemangler) as pure JAX arrays.

    games = load_games(paths)            # parse game.tw-pddl files into one batched Scene (+ Vocab)
    env = AlfworldEnv(games)             # Brax-protocol reset/step over int32 command ids
    host = AlfworldTextEnv(paths, batch_size=len(paths))   # textworld.gym-style batch interface (strings)

Modules: `pddl` (parsing), `names` (demangling), `phrases` (grammar templates), `info` (per-game structure and
goal), `vocab`, `scene` (limits and arrays), `commands` (id layout, admissible mask), `text` (token assembly),
`engine` (rules and feedback), `env`, `render` (pixels), `data` (finding games on disk), `reference` (pure-Python oracle), `host`,
`expert` (scripted policies), `generator` (procedural games), `dynamics` (optional hidden rules), `conformance`.
"""

from .data import data_root, filtered_games, task_type_of
from .commands import KINDS, Layout, admissible_commands, admissible_mask, command_text
from .engine import GameState, game_step, goal_reached, init_game, intro_text
from .pddl import GameFormatError, parse_game_file
from .scene import GameSet, Limits, Scene, SceneLimitError, TextSpec, load_games
from .vocab import Vocab

_LAZY = {"AlfState": ".env", "AlfworldEnv": ".env", "AlfworldTextEnv": ".host"}


def __getattr__(name):
    """The env classes need Brax (the protocol's State); they load on first use, so the pure engine does not."""
    if name in _LAZY:
        import importlib
        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(name)

__all__ = ["KINDS", "Layout", "admissible_commands", "admissible_mask", "command_text", "GameState", "game_step",
           "goal_reached", "init_game", "intro_text", "AlfState", "AlfworldEnv", "AlfworldTextEnv", "GameFormatError",
           "parse_game_file", "GameSet", "Limits", "Scene", "SceneLimitError", "TextSpec", "load_games", "Vocab",
           "data_root", "filtered_games", "task_type_of"]
