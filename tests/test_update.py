"""The interactive update's controls (train.emac): the teacher switch, the bounded and anchored projection update
(`make_policy_update`), and the paired difference the experiments report (experiments.report)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emac_jax.agents import policy as pol
from emac_jax.experiments import report
from emac_jax.testing import tiny_emac
from emac_jax.train import emac
from emac_jax.train.dpo import PreferenceBatch
from emac_jax.train.policy_update import concat_pairs, sequence_pairs


@pytest.fixture(scope="module")
def tiny():
    config, env, kw = tiny_emac("tiny")
    return config, env, kw


def _with(config, **values):
    """A copy of the (locked) config with `values` set."""
    cfg = config.copy_and_resolve_references()
    cfg.update(values)
    return cfg


def _pairs(spec, image, n, key):
    """n pairs over random prompts: chosen and rejected differ in their last response token."""
    t = spec.seq_len
    k1, k2 = jax.random.split(key)
    vocab = spec.space.vocab_size
    toks = jax.random.randint(k1, (n, t), 1, vocab)
    resp = jnp.broadcast_to(jnp.arange(t) >= t - 3, (n, t))
    rej = toks.at[:, -1].set((toks[:, -1] + 1) % vocab)
    att = jnp.ones((n, t), bool)
    img = jnp.broadcast_to(image, (n,) + image.shape)
    return PreferenceBatch(image=img, chosen_tokens=toks, chosen_attention=att, chosen_response=resp,
                           rejected_tokens=rej, rejected_attention=att, rejected_response=resp)


def test_new_keys_are_validated():
    for kw, msg in ((dict(teacher="human"), r"teacher='human' must be one of \('lm', 'oracle', 'random'\)"),
                    (dict(pairs="won"), r"pairs='won' must be one of"),
                    (dict(demo_batch=-1), r"demo_batch=-1 must be an int >= 0"),
                    (dict(trust_region=float("inf")), r"trust_region=inf must be a finite number >= 0"),
                    (dict(demo_weight=-0.5), r"demo_weight=-0.5 must be a finite number >= 0")):
        with pytest.raises(ValueError, match=msg):
            emac.validate_config(emac.emac_config(**kw))


def test_sequences_replay_as_identical_pairs_beside_the_demonstrations():
    """`sequence_pairs`: any sequences (VQA answers) as identical pairs, whose NLL alone counts; `concat_pairs`: two
    pools as one, the shorter sequences right-padded with attention and response off."""
    image = jnp.zeros((3, 8, 8, 3), jnp.uint8)
    toks = jnp.arange(15, dtype=jnp.int32).reshape(3, 5) + 1
    att, resp = jnp.arange(5) < jnp.array([[5], [4], [3]]), jnp.arange(5) >= 2
    ex = pol.SequenceExample(image=image, tokens=toks, attention=att, response=jnp.broadcast_to(resp, (3, 5)))
    vqa, ok = sequence_pairs(ex, jnp.array([1, 0, 1]))
    assert ok.dtype == bool and ok.tolist() == [True, False, True]
    np.testing.assert_array_equal(vqa.chosen_tokens, vqa.rejected_tokens)
    np.testing.assert_array_equal(vqa.chosen_response, vqa.rejected_response)
    t, dt = 7, jax.random.randint(jax.random.key(0), (2, 7), 1, 50)
    full, tail = jnp.ones((2, t), bool), jnp.broadcast_to(jnp.arange(t) >= 4, (2, t))
    demos = (PreferenceBatch(image=jnp.ones((2, 8, 8, 3), jnp.uint8), chosen_tokens=dt, chosen_attention=full,
                             chosen_response=tail, rejected_tokens=dt, rejected_attention=full, rejected_response=tail),
             jnp.array([True, True]))
    both, valid = concat_pairs(demos, (vqa, ok))
    assert both.chosen_tokens.shape == (5, t) and both.image.shape == (5, 8, 8, 3)
    assert valid.tolist() == [True, True, True, False, True]
    np.testing.assert_array_equal(both.chosen_tokens[:2], demos[0].chosen_tokens)
    np.testing.assert_array_equal(both.rejected_tokens[2:, :5], toks)
    assert not both.chosen_attention[2:, 5:].any() and not both.rejected_response[2:, 5:].any()
    np.testing.assert_array_equal(both.chosen_attention[2:, :5], att)
    with pytest.raises(ValueError, match=r"concat_pairs: images \(8, 8, 3\) and \(4, 4, 3\) differ"):
        concat_pairs(demos, sequence_pairs(ex.replace(image=jnp.zeros((3, 4, 4, 3), jnp.uint8)), ok))


def test_demo_replay_needs_demos(tiny):
    config, env, kw = tiny
    cfg = _with(config, demo_batch=4)
    with pytest.raises(ValueError, match=r"demo_batch=4 replays demonstrations, but none were given"):
        emac.make_emac(cfg, env, **kw)[0](jax.random.key(0))


def test_trust_region_bounds_the_projection_and_the_anchor_is_fit(tiny):
    """At a large learning rate the projection leaves pi_ref's fast; trust_region keeps it on the sphere of that
    relative radius. The anchor's NLL (replayed demonstrations) falls when weighted, and is only reported at weight
    0; nll_weight is a value of the same compiled update."""
    config, env, kw = tiny
    model, params = kw["vlm"]
    spec = pol.PolicySpec.for_env(env, kw["world"].space, history_len=config.history_len)
    # any image of the observation's shape (an eager reset, camera included, took 74 of this test's 106 s)
    obs = jax.eval_shape(env.reset, jax.random.key(0)).obs.image
    image = jax.random.uniform(jax.random.key(0), obs.shape, maxval=255).astype(obs.dtype)
    pairs = _pairs(spec, image, 4, jax.random.key(1))
    demos = _pairs(spec, image, 4, jax.random.key(2))
    cfg = emac.emac_config(iterations=1, epochs=4, num_batches=1, batch_size=4, learning_rate=0.1, warmup_steps=0)
    init, update = emac.make_policy_update(cfg, model)
    valid, dvalid = jnp.ones((4,), bool), jnp.ones((4,), bool)

    @jax.jit
    def run(hp):
        def body(vs, _):
            vs, m = update(vs, (pairs, demos), (valid, dvalid), hp)
            return vs, (m["movement"], m["loss/anchor"])
        return jax.lax.scan(body, init(params), None, length=4)[1]

    hp = emac.Hyper.from_config(cfg)
    free, free_anchor = run(hp.replace(demo_weight=jnp.float32(0.0)))
    assert float(free[-1]) > 0.05, free
    bounded, _ = run(hp.replace(trust_region=jnp.float32(0.02), demo_weight=jnp.float32(0.0)))
    assert float(jnp.max(bounded)) <= 0.02 + 1e-5 and float(bounded[-1]) == pytest.approx(0.02, rel=1e-3)
    _, anchored = run(hp.replace(demo_weight=jnp.float32(1.0), nll_weight=jnp.float32(1.0)))
    # the demonstrations are being fit (as far as a projection can fit random text), and not without their weight
    assert float(anchored[-1]) < float(anchored[0]) - 0.05, anchored
    assert float(free_anchor[-1]) > float(anchored[-1]) + 0.02, (free_anchor, anchored)


def test_the_trainable_part_is_what_moves(tiny):
    """`trainable` (`emac.trainable`) "qformer_top": the projection and the Q-Former's last layer move under DPO (the
    step once stopped the image features' gradient, so the Q-Former never moved), nothing else leaves pi_ref's
    values; an unknown part is refused by name. (The projection alone: test_emac's
    test_step_updates_what_trains_and_nothing_else.)"""
    from emac_jax import optim

    config, env, kw = tiny
    model, params = kw["vlm"]
    spec = pol.PolicySpec.for_env(env, kw["world"].space, history_len=config.history_len)
    obs = jax.eval_shape(env.reset, jax.random.key(0)).obs.image
    image = jax.random.uniform(jax.random.key(0), obs.shape, maxval=255).astype(obs.dtype)
    pairs, valid = _pairs(spec, image, 4, jax.random.key(1)), jnp.ones((4,), bool)
    top = f"qformer/layer_{model.config.qformer.depth - 1}/"
    cfg = emac.emac_config(iterations=1, epochs=1, num_batches=1, batch_size=4, learning_rate=0.05, warmup_steps=0,
                           trainable="qformer_top")
    init, update = emac.make_policy_update(cfg, model)
    vs, _ = jax.jit(update)(init(params), (pairs, None), (valid, None), emac.Hyper.from_config(cfg))
    flat = lambda tree: {optim.path_name(p): np.asarray(x)  # noqa: E731
                         for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}
    before, after = flat(params), flat(vs.params)
    changed = {k for k in before if not np.array_equal(before[k], after[k])}
    assert changed and all(k.startswith(("projection/", top)) for k in changed), sorted(changed)[:5]
    assert any(k.startswith(top) for k in changed) and any(k.startswith("projection/") for k in changed), changed
    # "projection+lm": the projection and the LM's layers (not its embeddings or head, nor the vision side)
    cfg = emac.emac_config(iterations=1, epochs=1, num_batches=1, batch_size=4, learning_rate=0.05, warmup_steps=0,
                           trainable="projection+lm")
    init, update = emac.make_policy_update(cfg, model)
    vs, _ = jax.jit(update)(init(params), (pairs, None), (valid, None), emac.Hyper.from_config(cfg))
    after = flat(vs.params)
    changed = {k for k in before if not np.array_equal(before[k], after[k])}
    assert all(k.startswith(("projection/", "lm/layers/")) for k in changed), sorted(changed)[:5]
    assert any(k.startswith("lm/layers/") for k in changed) and any(k.startswith("projection/") for k in changed)
    with pytest.raises(ValueError, match=r"trainable='vit' must be one of \('projection'"):
        emac.validate_config(emac.emac_config(trainable="vit"))


def test_the_oracle_teacher_labels_the_chosen_side_and_the_teacher_is_a_value(tiny):
    """teacher="oracle": every pair's chosen response is the privileged expert's command (+ <eos>) in that state.
    The teacher is a value of the state: one step compiled with `teachers=("oracle",)` beside the LM labels a state
    switched to the oracle (`with_switches(teacher="oracle")`) as the oracle, and the LM's state otherwise; a
    teacher the step does not compute is refused, naming the fix."""
    config, env, kw = tiny
    cfg = _with(config, teacher="lm", teachers=("oracle",))
    init, _, p = emac.build_emac(cfg, env, vlm=kw["vlm"], expert=kw["expert"], world=kw["world"],
                                 expert_spec=kw.get("expert_spec"))
    lm_state = init(jax.random.key(0))
    state = lm_state.with_switches(teacher="oracle")
    assert int(lm_state.teacher) == emac.TEACHERS.index("lm") and int(state.teacher) == emac.TEACHERS.index("oracle")
    with pytest.raises(ValueError, match=r"teacher 'random' is not one this state's step computes .*"
                                         r"teachers=\('random',\)"):
        state.with_switches(teacher="random")
    s0, _, entries = jax.jit(p.start)(state, jax.random.key(1))
    carry = p.first_carry(s0)
    row = lambda tree, i: jax.tree.map(lambda x: x[i], tree)  # noqa: E731
    one, expert_action = jax.jit(p.one), jax.jit(env.expert_action)
    ct, cl = env.command_table()
    eos = kw["world"].space.id("<eos>")
    said = lambda pr: np.asarray(pr.chosen_tokens)[np.asarray(pr.chosen_response & pr.chosen_attention)]  # noqa: E731
    differ = 0
    for i in range(cfg.num_envs):
        s = row(s0, i)
        _, rec = one(state, row(carry, i), row(entries, i), jax.random.key(2 + i))
        a = int(expert_action(s))
        np.testing.assert_array_equal(said(rec["pair"]), np.append(np.asarray(ct[a])[: int(cl[a])], eos))
        _, rec_lm = one(lm_state, row(carry, i), row(entries, i), jax.random.key(2 + i))
        differ += not np.array_equal(said(rec_lm["pair"]), said(rec["pair"]))
    assert differ >= 1  # the untrained tiny expert labels some state otherwise than the oracle
    assert one._cache_size() == 1  # both teachers: one compiled step


def test_own_won_keeps_a_won_episodes_commands_and_the_teachers_elsewhere(tiny):
    """pairs="own_won": a won episode's live steps enter D as identical pairs of the agent's own command (DPO masks
    them, their NLL keeps what won), a failed episode's as the teacher labelled them; "failed" drops the won
    episodes' steps, "all" keeps every live pair as it is."""
    config, env, kw = tiny
    held = {}
    for mode in ("all", "failed", "own_won"):
        cfg = _with(config, pairs=mode)
        init, _, p = emac.build_emac(cfg, env, vlm=kw["vlm"], expert=kw["expert"], world=kw["world"],
                                     expert_spec=kw.get("expert_spec"))
        state = init(jax.random.key(0))
        b, h = p.num_envs, p.horizon
        data = state.buffer.data
        t, vocab = data.chosen_tokens.shape[1], kw["world"].space.vocab_size
        toks = jax.random.randint(jax.random.key(3), (b, h, t), 1, vocab)
        att = jnp.broadcast_to(jnp.arange(t) < t - 1, (b, h, t))
        resp = jnp.broadcast_to(jnp.arange(t) >= t - 4, (b, h, t)) & att
        pair = PreferenceBatch(image=jnp.broadcast_to(data.image[0], (b, h) + data.image.shape[1:]),
                               chosen_tokens=toks, chosen_attention=att, chosen_response=resp,
                               rejected_tokens=(toks + 1) % vocab, rejected_attention=att, rejected_response=resp)
        live = jnp.arange(h)[None, :] < (jnp.arange(b)[:, None] % h) + 1  # episode i lives (i mod h) + 1 steps
        won = jnp.arange(b) % 2 == 0
        out = jax.jit(p.aggregate)(state.buffer, won, {"pair": pair, "live": live})
        n = int(out.size)
        held[mode] = jax.tree.map(lambda x: np.asarray(x[:n]), out.data)
        rows_won = np.repeat(np.asarray(won), h)[np.asarray(live).reshape(-1)]
        assert n == (int(jnp.sum(live & ~won[:, None])) if mode == "failed" else int(jnp.sum(live))), mode
    every = held["all"]
    np.testing.assert_array_equal(held["failed"].chosen_tokens, every.chosen_tokens[~rows_won])
    own = held["own_won"]
    np.testing.assert_array_equal(own.rejected_tokens, every.rejected_tokens)
    np.testing.assert_array_equal(own.chosen_tokens[rows_won], every.rejected_tokens[rows_won])
    np.testing.assert_array_equal(own.chosen_tokens[~rows_won], every.chosen_tokens[~rows_won])
    assert (own.chosen_tokens[rows_won] != every.chosen_tokens[rows_won]).all()
    assert rows_won.any() and (~rows_won).any()


def test_paired_difference():
    base = [0, 1, 0, 1, 0, 0, 1, 0]
    m, lo, hi, n = report.paired_difference([[1] * 8, [1] * 8], base)
    assert m == 62.5 and n == 16 and 0 < lo < m < hi <= 100
    m, lo, hi, _ = report.paired_difference([base], base)
    assert (m, lo, hi) == (0.0, 0.0, 0.0)
    rng = np.random.default_rng(0)
    agent = [(rng.random(64) < 0.6).astype(int) for _ in range(3)]
    b = (rng.random(64) < 0.4).astype(int)
    m, lo, hi, n = report.paired_difference(agent, b)
    assert lo < m < hi and n == 192
    assert m == pytest.approx(100 * np.mean([a - b for a in agent]))
    with pytest.raises(ValueError, match="must have the base's 64 episodes"):
        report.paired_difference([agent[0][:10]], b)
    diffs = report.difference_rows({"A": [{"p1": agent[0].tolist()}], "base": [{"p1": b.tolist()}]}, "base", ["p1"])
    text = report.difference_table(diffs, ["p1"], ["p1"], base="base")
    assert "| A |" in text and "64 episodes" in text
