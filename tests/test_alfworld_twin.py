"""Unit and property tests of the ALFWorld twin: parsing, names, vocab, errors, and the jitted step checked
against the Python reference on fresh random command sequences, jit vs no-jit, vmap vs loop, no retracing."""

from __future__ import annotations

import json
import os
import random

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emac_jax.envs.alfworld import GameFormatError, Limits, SceneLimitError, Vocab, filtered_games, load_games
from emac_jax.envs.alfworld.names import demangle_names
from emac_jax.envs.alfworld.pddl import parse_sexpr, split_grammar

DATA = os.environ.get("ALFWORLD_DATA")
needs_data = pytest.mark.skipif(not DATA, reason="ALFWORLD_DATA is not set")


def _filtered_games(split):
    return filtered_games(DATA, split)


# ---- no data needed -------------------------------------------------------------------------------------------
def test_render_list_phrases_items_and_counts_repeat_a_candidate():
    from emac_jax.envs.alfworld.text import render_list

    kw = dict(sep=90, last_sep=91, empty=92, join=93, max_tokens=16)
    name, num, indef = jnp.array([10, 11, 12, 13]), jnp.array([1, 2, 3, 4]), jnp.array([80, 81, 80, 81])
    mask = jnp.array([True, False, True, True])
    tok, n = render_list(name, num, indef, mask, width=jnp.int32(5), **kw)  # "a X 1, a Z 3, and an W 4"
    assert int(n) == 14
    assert tok.tolist() == [80, 93, 10, 1, 90, 80, 93, 12, 3, 91, 81, 93, 13, 4, 0, 0]
    tok, n = render_list(name, num, indef, mask, width=jnp.int32(3), **kw)  # "X 1, Z 3, and W 4"
    assert int(n) == 8 and tok.tolist()[:9] == [10, 1, 90, 12, 3, 91, 13, 4, 0]
    tok, n = render_list(name, num, indef, jnp.zeros(4, bool), width=jnp.int32(5), **kw)
    assert int(n) == 1 and tok.tolist()[:2] == [92, 0]
    # counts list a candidate that many times in a row, as the mask over the repeated candidates does
    counts = jnp.array([2, 0, 1, 3])
    rep = jnp.arange(3)[None, :] < counts[:, None]
    want = render_list(jnp.repeat(name, 3), jnp.repeat(num, 3), jnp.repeat(indef, 3), rep.reshape(-1),
                       width=jnp.int32(5), **dict(kw, max_tokens=40))
    got = render_list(name, num, indef, counts, width=jnp.int32(5), repeat=3, **dict(kw, max_tokens=40))
    assert int(got[1]) == int(want[1]) == 6 * 5 - 1
    np.testing.assert_array_equal(got[0], want[0])


def test_demangle_numbers_sorted_ids_from_the_top():
    ids = ["drawer_bar__plus_01", "drawer_bar__minus_02", "drawer_bar__plus_00", "sink_bar_1_bar_sinkbasin",
           "loc_bar_3", "agent1"]
    names = demangle_names(ids)
    # sorted: drawer_bar__minus_02 < drawer_bar__plus_00 < drawer_bar__plus_01 -> 3, 2, 1
    assert names["drawer_bar__minus_02"] == ("drawer", 3)
    assert names["drawer_bar__plus_00"] == ("drawer", 2)
    assert names["drawer_bar__plus_01"] == ("drawer", 1)
    assert names["sink_bar_1_bar_sinkbasin"] == ("sinkbasin", 1)
    assert names["loc_bar_3"] == ("loc", 1)
    assert names["agent1"] == ("agent1", 0)


def test_vocab_roundtrip_and_greedy_pieces():
    v = Vocab(["You arrive at ", "loc", " 12", " 1", ". ", "drawer"])
    s = "You arrive at loc 12. drawer 1!"
    toks = v.encode(s)
    assert v.decode(toks) == s
    assert [v.pieces[t] for t in toks[:3]] == ["You arrive at ", "loc", " 12"]
    assert v.decode(np.concatenate([toks, np.zeros(5, np.int32)])) == s  # padding decodes to nothing
    with pytest.raises(ValueError, match="cannot encode"):
        v.encode("caf\u00e9")


def test_pddl_errors_name_the_problem():
    with pytest.raises(GameFormatError, match="unclosed"):
        parse_sexpr("(define (problem p) (:objects a - b)", where="x.tw-pddl")
    with pytest.raises(GameFormatError, match="unbalanced"):
        parse_sexpr("(define))", where="x.tw-pddl")
    with pytest.raises(GameFormatError, match="not valid JSON"):
        split_grammar('grammar :: """{"a": [}""";\n', where="x.tw-pddl")


def test_truncated_file_is_an_error(tmp_path):
    from emac_jax.envs.alfworld.pddl import parse_game_file
    p = tmp_path / "game.tw-pddl"
    p.write_text('{"pddl_domain": "(define (domain alfred)", "pddl_problem": "')
    with pytest.raises(GameFormatError, match=str(p)):
        parse_game_file(str(p))


# ---- real games -----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sample():
    paths = _filtered_games("valid_seen")[::7][:20]
    return load_games(paths)


@needs_data
def test_limit_errors_name_file_and_fix():
    p = _filtered_games("valid_seen")[0]
    with pytest.raises(SceneLimitError, match=r"max_objects=\d+"):
        load_games([p], Limits(max_objects=5))
    with pytest.raises(SceneLimitError, match="max_receptacles"):
        load_games([p], Limits(max_receptacles=3))


@needs_data
def test_unknown_predicate_is_an_error(tmp_path):
    p = _filtered_games("valid_seen")[0]
    with open(p) as f:
        data = json.load(f)
    data["pddl_problem"] = data["pddl_problem"].replace("(:init", "(:init\n (isglowing agent1)", 1)
    q = tmp_path / "game.tw-pddl"
    q.write_text(json.dumps(data))
    with pytest.raises(GameFormatError, match="isglowing"):
        load_games([str(q)])


def _random_play(env, games, i, seed, n_steps, step_fn):
    """Plays game i with random admissible/invalid commands in the twin and the reference; returns mismatches."""
    from emac_jax.envs.alfworld import admissible_commands
    from emac_jax.envs.alfworld.reference import ReferenceGame

    rng = random.Random(seed)
    ref = ReferenceGame(games.infos[i])
    r_obs, r_adm, _ = ref.reset()
    state = env.reset_to(env.scene(i))
    bad = []
    for k in range(n_steps):
        t_obs = games.vocab.decode(state.obs.text, state.obs.text_len)
        gs = state.pipeline_state.game
        t_adm = admissible_commands(games.infos[i], env.layout, state.obs.admissible, int(gs.loc), int(gs.held))
        if t_obs != r_obs or sorted(t_adm) != r_adm:
            bad.append((k, t_obs, r_obs))
            break
        cmd = rng.choice(r_adm) if rng.random() > 0.15 else rng.choice(["examine " + rng.choice(r_adm)[6:],
                                                                        "take all", "put", "go to loc 1"])
        r_obs, r_adm, r_won, _ = ref.step(cmd)
        state = step_fn(state, jnp.int32(t_adm.get(cmd, env.layout.id("noop"))))
        if bool(state.pipeline_state.game.won) != r_won:
            bad.append((k, "won", r_won))
            break
    return bad


@needs_data
def test_twin_matches_reference_on_fresh_random_commands(sample):
    from emac_jax.envs.alfworld import AlfworldEnv
    env = AlfworldEnv(sample, render=False)
    step = jax.jit(env.step)
    for i in range(len(sample)):
        assert _random_play(env, sample, i, seed=1000 + i, n_steps=60, step_fn=step) == []


@needs_data
def test_jit_equals_nojit_and_vmap_equals_loop(sample):
    from emac_jax.envs.alfworld import AlfworldEnv
    env = AlfworldEnv(sample, render=True)
    n = 4
    scenes = jax.tree.map(lambda x: x[:n], sample.scenes)
    rng = np.random.default_rng(0)
    vstate = jax.jit(jax.vmap(env.reset_to))(scenes)
    vstep = jax.jit(jax.vmap(env.step))
    loop_states = [env.reset_to(env.scene(i)) for i in range(n)]  # no jit
    for _ in range(6):
        acts = []
        for i in range(n):
            ids = np.flatnonzero(np.asarray(vstate.obs.admissible[i]))
            acts.append(rng.choice(ids))
        acts = np.asarray(acts, np.int32)
        vstate = vstep(vstate, jnp.asarray(acts))
        loop_states = [env.step(s, jnp.int32(a)) for s, a in zip(loop_states, acts)]
        for i, s in enumerate(loop_states):
            for a, b in zip(jax.tree.leaves(s), jax.tree.leaves(jax.tree.map(lambda x: x[i], vstate))):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@needs_data
def test_one_compilation_serves_any_mix_of_games(sample):
    from emac_jax.envs.alfworld import AlfworldEnv
    env = AlfworldEnv(sample, render=False)
    step = jax.jit(jax.vmap(env.step))
    for start in (0, 4, 8):
        scenes = jax.tree.map(lambda x: x[start:start + 4], sample.scenes)
        state = jax.vmap(env.reset_to)(scenes)
        step(state, jnp.zeros((4,), jnp.int32))
    assert step._cache_size() == 1


@needs_data
def test_brax_wrappers_compose(sample):
    from brax.envs.wrappers.training import AutoResetWrapper, EpisodeWrapper, VmapWrapper

    from emac_jax.envs.alfworld import AlfworldEnv
    env = AlfworldEnv(sample, render=False)
    wrapped = AutoResetWrapper(VmapWrapper(EpisodeWrapper(env, episode_length=3, action_repeat=1)))
    state = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), 4))
    step = jax.jit(wrapped.step)
    look = jnp.full((4,), env.layout.id("look"), jnp.int32)
    dones, steps = [], []
    for _ in range(4):
        state = step(state, look)
        dones.append(np.asarray(state.done))
        steps.append(np.asarray(state.pipeline_state.steps))
    np.testing.assert_array_equal(np.stack(dones)[:, 0], [0, 0, 1, 0])   # truncated after 3 steps
    np.testing.assert_array_equal(np.stack(steps)[:, 0], [1, 2, 0, 1])   # auto-reset to the first state
    assert bool(jnp.all(state.info["valid"]))


@needs_data
def test_hidden_dynamics_sticky_and_slip(sample):
    from emac_jax.envs.alfworld import AlfworldEnv
    from emac_jax.envs.alfworld.dynamics import HiddenDynamics, sticky_mask

    env = AlfworldEnv(sample, render=False)
    lay = env.layout
    # find a game with a sticky receptacle
    for i in range(len(sample)):
        sticky = np.flatnonzero(np.asarray(sticky_mask(env.scene(i))))
        if len(sticky):
            break
    r = int(sticky[0])
    dyn = HiddenDynamics(env, sticky=True, slip_every=2)
    step = jax.jit(dyn.step)
    state = dyn.reset_to(env.scene(i))
    state = step(state, jnp.int32(lay.id("goto", r)))
    text = lambda s: sample.vocab.decode(s.obs.text, s.obs.text_len)  # noqa: E731
    state = step(state, jnp.int32(lay.id("open", r)))
    assert text(state) == "Nothing happens." and not bool(state.pipeline_state.game.opened[r])
    state = step(state, jnp.int32(lay.id("open", r)))
    assert text(state).startswith("You open the ") and bool(state.pipeline_state.game.opened[r])
    # off by default: the plain env opens at once
    plain = env.reset_to(env.scene(i))
    plain = env.step(env.step(plain, jnp.int32(lay.id("goto", r))), jnp.int32(lay.id("open", r)))
    assert bool(plain.pipeline_state.game.opened[r])
    # slipping: with slip_every=2 the second take of an episode fails
    takes, rng = [], np.random.default_rng(0)
    for _ in range(200):
        ids = np.flatnonzero(np.asarray(state.obs.admissible))
        by = {}
        for a in ids:
            by.setdefault(lay.split_host(int(a))[0], []).append(int(a))
        if "put" in by:
            state = step(state, jnp.int32(by["put"][0]))
        elif "take" in by:
            before = int(state.pipeline_state.game.held)
            state = step(state, jnp.int32(by["take"][0]))
            takes.append(int(state.pipeline_state.game.held) != before)
        elif "open" in by:
            state = step(state, jnp.int32(by["open"][0]))
        else:
            state = step(state, jnp.int32(rng.choice(by["goto"])))
        if len(takes) >= 4:
            break
    assert takes == [True, False, True, False]
