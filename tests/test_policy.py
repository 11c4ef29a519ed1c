"""pi_theta's pure functions (agents.policy): prompts, exact-match acting, invalid actions, training examples,
command tables. Hand-built observations and command tables on the tiny VLM; no environment step is compiled."""

from __future__ import annotations

import glob
import os

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from emac_jax.agents import policy as P
from emac_jax.agents.tokens import TokenSpace
from emac_jax.envs.core import Observation
from emac_jax.nn import get_preset, init_vlm, vlm_sequence_logprobs

SPACE = TokenSpace(env_vocab=40, max_steps=8)
SPEC = P.PolicySpec(space=SPACE, prompt_len=4 + 5 + 3 * (4 + 1), action_len=4, history_len=3, task_len=5)
# A hand-built command table: 4 ids, id 3 names nothing, id 1 and id 4 share a text.
TABLE = jnp.array([[7, 8, 0, 0], [9, 10, 11, 0], [7, 0, 0, 0], [0, 0, 0, 0], [9, 10, 11, 0]], jnp.int32)
LENS = jnp.array([2, 3, 1, 0, 3], jnp.int32)
EOS = SPACE.id("<eos>")


def _obs(seed=0, admissible=(True, False, True, False, True)):
    img = np.asarray(jax.random.randint(jax.random.key(seed), (16, 16, 3), 0, 255), np.uint8)
    return Observation(image=jnp.asarray(img), text=jnp.array([3, 4, 5, 0], jnp.int32), text_len=jnp.int32(3),
                       task=jnp.array([21, 22, 23, 0, 0], jnp.int32), task_len=jnp.int32(3),
                       admissible=jnp.array(admissible))


ACT = jax.jit(P.act, static_argnames=("model", "spec", "greedy", "temperature", "fallback", "candidates"))
HIST = jnp.array([[7, 8, 0, 0], [9, 10, 11, 0], [0, 0, 0, 0]], jnp.int32)


@pytest.fixture(scope="module")
def vlm():
    cfg = get_preset("tiny", lm={"vocab_size": SPACE.vocab_size})
    return init_vlm(cfg, jax.random.key(0))


def test_prompt_layout_by_hand():
    s = SPACE
    toks, attn = P.agent_prompt(SPEC, _obs(), HIST, jnp.int32(2), left_pad=False)
    want = [s.id("<bos>"), s.id("<task>"), 21, 22, 23, s.id("<hist>"), int(s.step(1)), 7, 8, int(s.step(2)), 9, 10,
            11, s.id("<act>")]
    n = len(want)
    np.testing.assert_array_equal(toks[:n], want)
    assert not np.any(toks[n:]) and attn.sum() == n and attn[:n].all()
    left, lattn = P.agent_prompt(SPEC, _obs(), HIST, jnp.int32(2))
    np.testing.assert_array_equal(left[-n:], want)
    assert lattn[-n:].all() and not lattn[:-n].any()
    # an empty history: just the markers
    toks0, attn0 = P.agent_prompt(SPEC, _obs(), HIST, jnp.int32(0), left_pad=False)
    np.testing.assert_array_equal(toks0[:7], want[:6] + [s.id("<act>")])
    assert attn0.sum() == 7


def test_match_command_exact_only():
    def gen(*t):
        return jnp.array(list(t) + [0] * (5 - len(t)), jnp.int32)

    m = lambda g, adm=None: int(P.match_command(SPACE, g, TABLE, LENS, adm))  # noqa: E731
    assert m(gen(7, 8, EOS)) == 0
    assert m(gen(7, EOS)) == 2
    assert m(gen(7, 8)) == -1                 # no <eos>: not a finished command
    assert m(gen(7, 8, 9, EOS)) == -1         # extra token
    assert m(gen(8, 7, EOS)) == -1            # wrong order
    assert m(gen(EOS)) == -1                  # the empty text never matches the zero-length id 3
    assert m(gen(9, 10, 11, EOS)) == 1        # duplicates: the first id ...
    adm = jnp.array([True, False, True, False, True])
    assert m(gen(9, 10, 11, EOS), adm) == 4   # ... unless only a later one is admissible
    assert int(P.env_action(jnp.int32(-1), adm)) == 1 and int(P.env_action(jnp.int32(2), adm)) == 2


def test_jit_equals_nojit():
    obs = _obs()
    f = lambda o, h, n, c, cl, r, rl: (P.agent_prompt(SPEC, o, h, n),  # noqa: E731
                                       P.preference_example(SPEC, o, h, n, c, cl, r, rl),
                                       P.push_history(h, n, c), P.match_command(SPACE, jnp.pad(c, (0, 1)), TABLE, LENS))
    args = (obs, HIST, jnp.int32(2), TABLE[2], jnp.int32(1), TABLE[1], jnp.int32(3))
    for a, b in zip(jax.tree.leaves(f(*args)), jax.tree.leaves(jax.jit(f)(*args))):
        np.testing.assert_array_equal(a, b)


def test_push_history_fifo():
    h = jnp.zeros((3, 4), jnp.int32)
    n = jnp.int32(0)
    for a in range(1, 6):
        h, n = P.push_history(h, n, jnp.array([a, a, 0, 0], jnp.int32))
    np.testing.assert_array_equal(h[:, 0], [3, 4, 5])
    assert int(n) == 3
    h2, n2 = P.push_history(jnp.zeros((3, 4), jnp.int32), jnp.int32(1), jnp.array([9, 0, 0, 0], jnp.int32))
    np.testing.assert_array_equal(h2[:, 0], [0, 9, 0])
    assert int(n2) == 2


def test_examples_put_the_response_mask_on_the_response():
    obs = _obs()
    n_prompt = 14  # as in test_prompt_layout_by_hand
    pb = P.preference_example(SPEC, obs, HIST, jnp.int32(2), jnp.array([7, 8, 0, 0]), jnp.int32(2),
                              jnp.array([9, 10, 11, 0]), jnp.int32(3))
    assert pb.chosen_tokens.shape == (SPEC.seq_len,)
    np.testing.assert_array_equal(np.flatnonzero(pb.chosen_response), [14, 15, 16])
    np.testing.assert_array_equal(pb.chosen_tokens[pb.chosen_response], [7, 8, EOS])
    np.testing.assert_array_equal(np.flatnonzero(pb.rejected_response), [14, 15, 16, 17])
    np.testing.assert_array_equal(pb.rejected_tokens[pb.rejected_response], [9, 10, 11, EOS])
    assert pb.chosen_attention.sum() == n_prompt + 3 and pb.rejected_attention.sum() == n_prompt + 4
    np.testing.assert_array_equal(pb.chosen_tokens[:n_prompt], pb.rejected_tokens[:n_prompt])
    bc = P.bc_example(SPEC, obs, HIST, jnp.int32(2), jnp.array([7, 8, 0, 0]), jnp.int32(2))
    np.testing.assert_array_equal(bc.tokens, pb.chosen_tokens)
    np.testing.assert_array_equal(bc.response, pb.chosen_response)
    # vmap == loop, and the batch is a valid dpo.PreferenceBatch
    obs2 = jax.tree.map(lambda *x: jnp.stack(x), _obs(0), _obs(1))
    hl = jnp.array([2, 0])
    ch, cl = jnp.stack([TABLE[0], TABLE[2]]), jnp.array([2, 1])
    rj, rl = jnp.stack([TABLE[1], TABLE[1]]), jnp.array([3, 3])
    batch = jax.vmap(lambda o, hh, a, b, c, d: P.preference_example(SPEC, o, hh, a, b, c, d, jnp.int32(3)))(
        obs2, jnp.stack([HIST, HIST]), hl, ch, cl, rj)
    batch.validate()
    for i in range(2):
        one = P.preference_example(SPEC, jax.tree.map(lambda x: x[i], obs2), HIST, hl[i], ch[i], cl[i], rj[i], rl[i])
        for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(jax.tree.map(lambda x: x[i], batch))):
            np.testing.assert_array_equal(a, b)
    cap = P.caption_example(SPACE, obs.image, jnp.array([3, 4, 5, 6, 0]), jnp.int32(4), caption_len=3)
    np.testing.assert_array_equal(cap.tokens, [SPACE.id("<bos>"), SPACE.id("<caption>"), 3, 4, 5, EOS])
    np.testing.assert_array_equal(cap.response, [0, 0, 1, 1, 1, 1])


def test_act_invalid_flag_and_jit_equals_nojit(vlm):
    model, params = vlm
    obs = _obs()
    key = jax.random.key(3)
    args = (obs, HIST, jnp.int32(2), TABLE, LENS, key)
    a, said = ACT(model, params, SPEC, *args)
    # the random VLM's text is no command of the table: -1, and `said` is what it generated
    toks, attn = P.agent_prompt(SPEC, obs, HIST, jnp.int32(2))
    from emac_jax.nn import vlm_generate
    gen, _ = jax.jit(lambda p: vlm_generate(model, p, obs.image[None], toks[None], attn[None], max_new_tokens=5,
                                            eos_id=EOS))(params)
    gen = np.asarray(gen[0])
    cut = gen[:4].copy()
    if (cut == EOS).any():
        cut[np.argmax(cut == EOS):] = 0
    np.testing.assert_array_equal(said, cut)
    assert int(a) == int(P.match_command(SPACE, jnp.asarray(gen), TABLE, LENS, obs.admissible))
    if int(a) < 0:
        # the explicit fallback acts anyway: the admissible command the VLM scores highest
        af, _ = ACT(model, params, SPEC, *args, fallback="score")
        ex = jax.vmap(lambda t, n: P.bc_example(SPEC, obs, HIST, jnp.int32(2), t, n))(TABLE, LENS)
        scores = np.asarray(jax.jit(lambda p: vlm_sequence_logprobs(model, p, ex.image, ex.tokens, ex.attention,
                                                                    ex.response, average=True))(params))
        ok = np.asarray(obs.admissible) & (np.asarray(LENS) > 0)
        assert int(af) == int(np.argmax(np.where(ok, scores, -np.inf)))
        # "nearest": the same, over the admissible commands most like what it said (all of them: "score" again;
        # one: the nearest by shared tokens, unscored)
        an, _ = ACT(model, params, SPEC, *args, fallback="nearest", candidates=TABLE.shape[0])
        assert int(an) == int(af)
        near = P.fallback_candidates(said, P.tokens_length(said), TABLE, LENS, jnp.asarray(ok), 1)
        a1, _ = ACT(model, params, SPEC, *args, fallback="nearest", candidates=1)
        assert int(a1) == int(near[0]) and ok[int(a1)]
    # sampling is deterministic under a key
    s1 = ACT(model, params, SPEC, *args, greedy=False)
    s2 = ACT(model, params, SPEC, *args, greedy=False)
    assert np.array_equal(s1[1], s2[1])


def test_act_maps_a_learned_command_to_its_id(vlm):
    """Fit the VLM (all weights) to say command 1 on this prompt: act returns id 1 (admissible) and, with that row
    removed from the table, -1 (invalid) while still saying it."""
    model, params = vlm
    obs = _obs()
    ex = P.bc_example(SPEC, obs, HIST, jnp.int32(2), TABLE[1], LENS[1])
    batch = jax.tree.map(lambda x: x[None], ex)
    tx = optax.adam(1e-2)

    @jax.jit
    def fit(params):
        def loss(p):
            return -vlm_sequence_logprobs(model, p, batch.image, batch.tokens, batch.attention, batch.response)[0]

        def body(carry, _):
            p, o = carry
            g = jax.grad(loss)(p)
            u, o = tx.update(g, o, p)
            return (optax.apply_updates(p, u), o), None

        (p, _), _ = jax.lax.scan(body, (params, tx.init(params)), None, length=40)
        return p

    fitted = fit(params)
    a, said = ACT(model, fitted, SPEC, obs, HIST, jnp.int32(2), TABLE, LENS, jax.random.key(0))
    assert int(a) == 4  # the text of ids 1 and 4; id 4 is the admissible one
    np.testing.assert_array_equal(said, TABLE[1])
    table = TABLE.at[1].set(0).at[4].set(0)
    lens = LENS.at[1].set(0).at[4].set(0)
    a2, said2 = ACT(model, fitted, SPEC, obs, HIST, jnp.int32(2), table, lens, jax.random.key(0))
    assert int(a2) == -1
    np.testing.assert_array_equal(said2, TABLE[1])


def test_bad_inputs_name_the_fix(vlm):
    model, params = vlm
    with pytest.raises(ValueError, match="prompt_len=.*cannot hold"):
        P.PolicySpec(space=SPACE, prompt_len=10, action_len=4, history_len=3, task_len=5)
    with pytest.raises(ValueError, match="max_steps"):
        P.PolicySpec(space=SPACE, prompt_len=200, action_len=4, history_len=9, task_len=5)
    bad = _obs().replace(image=jnp.zeros((32, 32, 3), jnp.uint8))
    with pytest.raises(ValueError, match="image_size"):
        P.act(model, params, SPEC, bad, HIST, jnp.int32(0), TABLE, LENS, jax.random.key(0))
    with pytest.raises(ValueError, match="history"):
        P.agent_prompt(SPEC, _obs(), HIST[:2], jnp.int32(0))
    with pytest.raises(ValueError, match="fallback='closest'; valid: invalid, score, nearest"):
        P.act(model, params, SPEC, _obs(), HIST, jnp.int32(0), TABLE, LENS, jax.random.key(0), fallback="closest")
    with pytest.raises(ValueError, match="candidates=0"):
        P.act(model, params, SPEC, _obs(), HIST, jnp.int32(0), TABLE, LENS, jax.random.key(0), fallback="nearest",
              candidates=0)


def test_tabletop_command_table_spells_the_dictionary():
    from emac_jax.envs import tabletop
    from emac_jax.envs.tabletop import text

    env = tabletop.make_skill_env("tamp", num_objects=3, image_size=32)
    tokens, lens = env.command_table()
    assert tokens.shape == (env.num_actions, env.command_width)
    for a, want in enumerate(env.dictionary.texts):
        assert text.decode(tokens[a], lens[a]) == want
        assert int(lens[a]) == int(P.tokens_length(tokens[a]))


DATA = os.environ.get("ALFWORLD_DATA")


@pytest.mark.skipif(not DATA, reason="ALFWORLD_DATA is not set")
def test_alfworld_command_table_is_the_admissible_strings():
    from emac_jax.envs.alfworld import AlfworldEnv, admissible_commands, load_games

    paths = sorted(glob.glob(os.path.join(DATA, "json_2.1.1", "valid_seen", "*", "*", "game.tw-pddl")))[:30:10]
    games = load_games(paths)
    env = AlfworldEnv(games, render=False)
    table = jax.jit(env.command_table)
    step, reset = jax.jit(env.step), jax.jit(env.reset_to)
    for i in range(len(games)):
        state = reset(env.scene(i))
        for _ in range(3):  # the start, then after two admissible commands (new location, maybe holding)
            tokens, lens = table(state)
            gs = state.pipeline_state.game
            adm = admissible_commands(games.infos[i], env.layout, state.obs.admissible, int(gs.loc), int(gs.held))
            for cmd, a in adm.items():
                assert games.vocab.decode(tokens[a], lens[a]) == cmd
            assert int(lens[env.layout.id("noop")]) == 0
            state = step(state, jnp.int32(sorted(adm.values())[-1]))
