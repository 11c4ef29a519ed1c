"""Conformance with the real engine (textworld PddlEnv + AlfredDemangler), step by step, on a fixed sample.

Needs the optional extra `conformance` (alfworld==0.4.2, textworld[pddl]==1.7.0) and ALFWORLD_DATA; skipped
otherwise. The sample: one real game per task type (the first of valid_seen for three types, of valid_train for the
other three), each played with the twin's privileged expert as walkthrough and with random admissible and invalid
commands (biased towards object interactions), plus one generated game per task type (the games no recorded
transcript covers); observation, admissible set, won and done must agree at every step. Every real game's recorded
transcripts are replayed through the twin by `test_alfworld_replay.py` in every run, and
`experiments/validate_alfworld.py` runs every game live.
"""

from __future__ import annotations

import os

import pytest

from emac_jax.envs.alfworld import filtered_games, task_type_of
from emac_jax.envs.alfworld.conformance import real_engine_available

DATA = os.environ.get("ALFWORLD_DATA")
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not DATA, reason="ALFWORLD_DATA is not set"),
              pytest.mark.skipif(not real_engine_available(), reason="real engine (extra 'conformance') missing")]


def _sample():
    from emac_jax.envs.alfworld.generator import TASK_TYPES

    games = {split: filtered_games(DATA, split) for split in ("valid_seen", "valid_train")}  # each read once
    out = []
    for k, ttype in enumerate(TASK_TYPES):  # the first game of each task type, from either split in turn
        split = ("valid_seen", "valid_train")[k % 2]
        out.append(next(p for p in games[split] if task_type_of(p) == ttype))
    return out


def test_twin_equals_real_engine_on_sample(tmp_path):
    from emac_jax.envs.alfworld import AlfworldEnv, load_games
    from emac_jax.envs.alfworld.conformance import compare_game, divergence_summary
    from emac_jax.envs.alfworld.expert import expert_walkthrough

    from emac_jax.envs.alfworld.generator import TASK_TYPES, write_game

    paths = _sample()
    assert len(paths) == 6 and len({task_type_of(p) for p in paths}) == 6
    paths += [write_game(str(tmp_path), 7 + k, t, paths[0]) for k, t in enumerate(TASK_TYPES)]
    games = load_games(paths)
    env = AlfworldEnv(games, render=False)
    divs, n = [], 0
    for i in range(len(paths)):
        walk = expert_walkthrough(env, games, i)
        d, k = compare_game(env, games, i, walkthrough=walk, seed=100 + i, n_random=24)
        divs += d
        n += k
    print(f"conformance sample: {len(paths)} games (6 generated), {n} steps, {len(divs)} divergences")
    assert n > 250
    assert not divs, divergence_summary(divs)
