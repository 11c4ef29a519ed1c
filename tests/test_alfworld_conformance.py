"""Conformance with the real engine (textworld PddlEnv + AlfredDemangler), step by step, on a fixed sample.

Needs the optional extra `conformance` (alfworld==0.4.2, textworld[pddl]==1.7.0) and ALFWORLD_DATA; skipped
otherwise. The sample: 6 games of valid_seen and 6 of valid_train (every task type), each played with the twin's
privileged expert as walkthrough and with random admissible and invalid commands (biased towards object
interactions), plus one generated game per task type; observation, admissible set, won and done must agree at
every step. About 3 minutes on an idle 2-core CPU.
`experiments/validate_alfworld.py` runs every game.
"""

from __future__ import annotations

import os

import jax
import pytest

from emac_jax.envs.alfworld import filtered_games, task_type_of
from emac_jax.envs.alfworld.conformance import real_engine_available

DATA = os.environ.get("ALFWORLD_DATA")
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not DATA, reason="ALFWORLD_DATA is not set"),
              pytest.mark.skipif(not real_engine_available(), reason="real engine (extra 'conformance') missing")]


def _sample():
    out = []
    for split in ("valid_seen", "valid_train"):
        paths = filtered_games(DATA, split)
        seen_types = set()
        for p in paths:  # the first game of each task type
            t = task_type_of(p)
            if t not in seen_types:
                seen_types.add(t)
                out.append(p)
    return out


def test_twin_equals_real_engine_on_sample(tmp_path):
    from emac_jax.envs.alfworld import AlfworldEnv, load_games
    from emac_jax.envs.alfworld.conformance import compare_game, divergence_summary
    from emac_jax.envs.alfworld.expert import expert_walkthrough

    from emac_jax.envs.alfworld.generator import TASK_TYPES, write_game

    paths = _sample()
    assert len(paths) == 12
    paths += [write_game(str(tmp_path), 7 + k, t, paths[0]) for k, t in enumerate(TASK_TYPES)]
    games = load_games(paths)
    env = AlfworldEnv(games, render=False)
    step = jax.jit(env.step)
    divs, n = [], 0
    for i in range(len(paths)):
        walk = expert_walkthrough(env, games, i)
        d, k = compare_game(env, games, i, walkthrough=walk, seed=100 + i, n_random=30, step_fn=step)
        divs += d
        n += k
    print(f"conformance sample: {len(paths)} games (6 generated), {n} steps, {len(divs)} divergences")
    assert n > 300
    assert not divs, divergence_summary(divs)
