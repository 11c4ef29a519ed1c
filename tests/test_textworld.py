"""TextWorld: command tables in the env's token ids, plan text <-> tokens <-> action ids, feedback lines, errors."""

import glob
import os

import jax
import numpy as np
import pytest

from emac_jax.agents import textworld as tw


@pytest.fixture(scope="module")
def senv():
    from emac_jax.envs import tabletop
    return tabletop.make_skill_env("tamp", render=False, num_objects=4, min_objects=3, max_objects=4)


@pytest.fixture(scope="module")
def world(senv):
    return tw.TextWorld.for_tabletop(senv)


def test_command_table_is_the_dictionary(senv, world):
    assert world.num_actions == senv.num_actions == 4 + 4 * 3 + 4 * 3
    for a, text in enumerate(senv.dictionary.texts):
        assert world.env_decode(world.command_tokens[a, : world.command_len[a]]) == text
        assert world.command_id(text) == a
    assert world.command_tokens.shape[1] == world.command_len.max() == len("place the red block on the table left".split())
    assert hash(world) == hash(tw.TextWorld.for_tabletop(senv)) and world == tw.TextWorld.for_tabletop(senv)


def test_plan_round_trip_text_tokens_actions(senv, world):
    d = senv.dictionary
    acts = np.array([d.id("pick the blue block"), d.id("place the blue block on the table left"),
                     d.id("pick the green block"), -1, -1], np.int32)
    toks, n, kept = jax.jit(lambda a: tw.plan_tokens(world, a, 3, 40))(acts)
    assert int(kept) == 3 and int(n) == (1 + 4) + (1 + 8) + (1 + 4) + 1
    text = world.decode(toks)
    assert text == ("step 3: pick the blue block step 4: place the blue block on the table left "
                    "step 5: pick the green block <eos>")
    np.testing.assert_array_equal(world.encode(text), np.asarray(toks)[: int(n)])  # text -> tokens
    got, ok, present = tw.plan_actions(world, toks, 5)
    jit_got = jax.jit(lambda t: tw.plan_actions(world, t, 5))(toks)
    assert np.asarray(got).tolist() == acts.tolist() and np.asarray(ok).tolist() == [1, 1, 1, 0, 0]
    for a, b in zip((got, ok, present), jit_got):
        np.testing.assert_array_equal(a, b)
    # a step that does not fit whole is dropped, not cut
    toks, n, kept = tw.plan_tokens(world, acts, 1, 12)
    assert int(kept) == 1 and world.decode(toks) == "step 1: pick the blue block <eos>"


def test_unmatched_and_first_step(world):
    s = world.space
    bad = np.concatenate([[int(s.step(1))], world.encode("pick the blue"), [int(s.step(2))],
                          world.encode("pick the red block"), [s.id("<eos>"), int(s.step(3)), 7]]).astype(np.int32)
    acts, ok, present = tw.plan_actions(world, bad, 3)
    assert np.asarray(ok).tolist() == [False, True, False] and np.asarray(present).tolist() == [True, True, False]
    assert int(acts[1]) == world.command_id("pick the red block") and int(acts[0]) == -1
    t, n = tw.first_step(s, bad, world.max_command_len)
    assert world.env_decode(np.asarray(t)[: int(n)]) == "pick the blue"
    t, n = tw.first_step(s, np.array([s.id("<eos>"), 3], np.int32), world.max_command_len)
    assert int(n) == 0


def test_feedback_tokens_first_line(world):
    text = np.pad(world.encode("pick the red block : failed . the red block is on the table left ."), (0, 6))
    fb = tw.feedback_tokens(world, text, 16, 12)
    assert world.decode(fb) == "pick the red block : failed ."
    assert world.decode(tw.feedback_tokens(world, text, 16, 3)) == "pick the red"


def test_bad_input(world):
    with pytest.raises(ValueError, match="'fly' .*tabletop vocabulary|cannot encode 'fly'"):
        world.encode("step 1: fly the red block")
    with pytest.raises(ValueError, match="outside this TokenSpace"):
        world.encode("step 99: pick the red block")
    with pytest.raises(ValueError, match="outside this TokenSpace"):
        world.decode([world.space.vocab_size + 3])
    with pytest.raises(KeyError, match="no command"):
        world.command_id("place the red block on the red block")


DATA = os.environ.get("ALFWORLD_DATA")


@pytest.mark.skipif(not DATA, reason="ALFWORLD_DATA is not set")
def test_alfworld_table_matches_command_text():
    from emac_jax.envs.alfworld import AlfworldEnv, admissible_commands, load_games
    from emac_jax.envs.alfworld.expert import privileged_policy

    paths = sorted(glob.glob(os.path.join(DATA, "json_2.1.1", "valid_seen", "*", "*", "game.tw-pddl")))[:3]
    games = load_games(paths)
    env = AlfworldEnv(games, render=False)
    world = tw.TextWorld.for_alfworld(games)
    table = jax.jit(lambda s: tw.alfworld_command_tokens(world, s.pipeline_state.scene, s.pipeline_state.game,
                                                         env.layout))
    step = jax.jit(lambda s: env.step(s, privileged_policy(s.pipeline_state.scene, s.pipeline_state.game,
                                                            env.layout)))
    reset = jax.jit(env.reset_to)
    checked = 0
    for g in range(len(games)):
        state = reset(env.scene(g))
        for _ in range(4):  # a few states along the expert's path (holding and not)
            ct, cl = table(state)
            gs = state.pipeline_state.game
            adm = admissible_commands(games.infos[g], env.layout, state.obs.admissible, int(gs.loc), int(gs.held))
            for text, a in adm.items():
                assert world.env_decode(np.asarray(ct[a])[: int(cl[a])]) == text
                checked += 1
            state = step(state)
    assert checked > 30
    text = "step 1: go to cabinet 1 step 2: open cabinet 1 <eos>"
    assert world.decode(world.encode(text)) == text
