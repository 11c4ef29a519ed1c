"""Scripted experts (privileged, searching) on the real games, and the procedural generator."""

from __future__ import annotations

import collections
import os

import jax
import numpy as np
import pytest

from emac_jax.envs.alfworld import filtered_games

DATA = os.environ.get("ALFWORLD_DATA")
pytestmark = pytest.mark.skipif(not DATA, reason="ALFWORLD_DATA is not set")


def _filtered():
    return filtered_games(DATA, ("valid_seen", "valid_train"))


@pytest.fixture(scope="module")
def real():
    from emac_jax.envs.alfworld import AlfworldEnv, load_games
    games = load_games(_filtered())
    return games, AlfworldEnv(games, render=False)


def _run(env, scenes, searching):
    from emac_jax.envs.alfworld.expert import rollout
    _, acts, won, valid = jax.jit(jax.vmap(lambda s: rollout(env, s, 50, searching=searching)))(scenes)
    return np.asarray(acts), np.asarray(won), np.asarray(valid)


def test_privileged_expert_solves_the_real_games_within_50_steps(real):
    games, env = real
    assert len(games) == 340
    _, won, valid = _run(env, games.scenes, searching=False)
    success = won[:, -1].mean()
    steps = won.argmax(1)[won[:, -1]] + 1
    print(f"privileged expert: success {success:.4f} on {len(games)} games, mean steps {steps.mean():.2f}")
    assert success >= 0.99
    assert valid.all()  # only admissible commands


def test_searching_expert_is_valid_and_mostly_succeeds(real):
    games, env = real
    _, won, valid = _run(env, games.scenes, searching=True)
    by_type = collections.defaultdict(list)
    for info, w in zip(games.infos, won[:, -1]):
        by_type[info.goal.kind].append(w)
    print(f"searching expert: success {won[:, -1].mean():.4f}")
    assert valid.all()
    assert won[:, -1].mean() >= 0.95
    # it must search: on average it needs more steps than the privileged expert
    _, won_p, _ = _run(env, games.scenes, searching=False)
    both = won[:, -1] & won_p[:, -1]
    assert (won.argmax(1)[both]).mean() > (won_p.argmax(1)[both]).mean()


def test_generator_makes_solvable_games_of_every_type(tmp_path, real):
    from emac_jax.envs.alfworld import AlfworldEnv, load_games
    from emac_jax.envs.alfworld.generator import TASK_TYPES, generate_game, write_game

    template = real[0].infos[0].path
    paths, kinds = [], []
    for seed in range(4):
        for t in TASK_TYPES:
            paths.append(write_game(str(tmp_path), seed, t, template))
            kinds.append(t)
    assert generate_game(3, TASK_TYPES[0], template) == generate_game(3, TASK_TYPES[0], template)
    assert generate_game(3, TASK_TYPES[0], template) != generate_game(4, TASK_TYPES[0], template)
    games = load_games(paths)
    for info, t in zip(games.infos, kinds):
        assert info.goal.kind == ("light" if t == "look_at_obj_in_light" else "place")
        assert info.goal.count == (2 if t == "pick_two_obj_and_place" else 1)
        want = {"pick_clean_then_place_in_recep": ("isclean",), "pick_heat_then_place_in_recep": ("ishot",),
                "pick_cool_then_place_in_recep": ("iscool",)}.get(t, ())
        assert info.goal.props == want
        assert info.task.startswith("Your task is to: ")
    env = AlfworldEnv(games, render=False)
    _, won, valid = _run(env, games.scenes, searching=False)
    assert won[:, -1].all() and valid.all()
    # goals are not trivially satisfied at the start
    from emac_jax.envs.alfworld import goal_reached, init_game
    assert not any(bool(goal_reached(env.scene(i), init_game(env.scene(i)))) for i in range(len(games)))
