"""Stages B and C (train.stages) on the MJX tabletop TAMP domain with the tiny VLM: one compiled rollout serves
random play, expert demos and policy evaluation; stage B lowers the caption loss with the LM frozen; stage C raises
the expert actions' likelihood training only the projection; finished stages load from the cache."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emac_jax import optim
from emac_jax.agents import policy as P
from emac_jax.agents.tokens import TokenSpace
from emac_jax.nn import DecoderLM, get_preset, init_vlm
from emac_jax.train import rollout as R
from emac_jax.train import stages as S

NUM_ENVS, NUM_STEPS = 4, 4


@pytest.fixture(scope="module")
def setup():
    from emac_jax.envs import tabletop
    from emac_jax.envs.tabletop import text

    env = tabletop.make_skill_env("tamp", num_objects=3, min_objects=3, max_objects=3, image_size=32,
                                  max_skill_steps=NUM_STEPS)
    space = TokenSpace(env_vocab=len(text.VOCAB), max_steps=8)
    cfg = get_preset("tiny", vit={"image_size": 32}, lm={"vocab_size": space.vocab_size})
    model, params = init_vlm(cfg, jax.random.key(0))
    spec = P.PolicySpec.for_env(env, space, history_len=2)
    return env, model, params, spec


@pytest.fixture(scope="module")
def demos(setup):
    env, model, params, spec = setup
    return R.collect_demos(env, model, spec, params, jax.random.key(0), num_envs=NUM_ENVS, num_steps=NUM_STEPS)


def _cfg(fn, **kw):
    return fn(num_envs=NUM_ENVS, num_steps=NUM_STEPS, batch_size=8, warmup_steps=2, log_every=5, **kw)


def test_expert_demos_are_consistent(setup, demos):
    from emac_jax.envs.tabletop import text

    env, model, params, spec = setup
    d = jax.tree.map(lambda x: np.asarray(x).reshape((NUM_ENVS, NUM_STEPS) + x.shape[1:]), demos)
    tokens, lens = env.command_table()
    for b in range(NUM_ENVS):
        for t in range(NUM_STEPS):
            a = int(d.expert_action[b, t])
            assert text.decode(d.expert_tokens[b, t], d.expert_len[b, t]) == env.dictionary.texts[a]
            if d.live[b, t]:
                assert int(d.action[b, t]) == a  # the expert acts in "expert" mode
                # the history holds the previous actions, oldest first, the last H of them
                n = int(d.history_len[b, t])
                assert n == min(t, spec.history_len)
                for j in range(n):
                    np.testing.assert_array_equal(d.history[b, t, j], d.expert_tokens[b, t - n + j])
        # live steps come first; once over, the episode stays over
        live = d.live[b]
        assert not np.any(np.diff(live.astype(int)) > 0)
    assert d.live[:, 0].all() and d.live.sum() >= NUM_ENVS * 2


def test_with_lm_params_puts_the_lm_in_place(setup):
    env, model, params, spec = setup
    def lm_params(cfg):  # a stage-A-like LM tree of the right shapes (values: its index, to see them land)
        shapes = jax.eval_shape(DecoderLM(cfg).init, jax.random.key(5), jnp.ones((1, 4), jnp.int32))["params"]
        leaves, tree = jax.tree.flatten(shapes)
        return jax.tree.unflatten(tree, [jnp.full(x.shape, i, x.dtype) for i, x in enumerate(leaves)])

    lm = lm_params(model.config.lm)
    out = S.with_lm_params(params, lm)
    assert out["lm"] is lm and out["projection"] is params["projection"] and out["vit"] is params["vit"]
    small = lm_params(get_preset("tiny").lm)
    with pytest.raises(ValueError, match="embed|lm_head|vocab_size"):
        S.with_lm_params(params, small)


def test_stage_b_lowers_caption_loss_with_the_lm_frozen_and_caches(setup, tmp_path):
    env, model, params, spec = setup
    cfg = _cfg(S.stage_b_config, steps=25, learning_rate=3e-3)
    res = S.build_stage_b(env, model, params, spec, cfg, tmp_path, progress=False)
    m = res.metrics
    print(f"stage B: caption loss {m['caption_loss_start']:.3f} -> {m['caption_loss']:.3f}")
    assert not res.loaded and m["caption_loss"] < m["caption_loss_start"] - 0.2
    for a, b in zip(jax.tree.leaves(res.params["lm"]), jax.tree.leaves(params["lm"])):
        np.testing.assert_array_equal(a, b)
    assert not np.allclose(res.params["vit"]["patch_embed"]["kernel"], params["vit"]["patch_embed"]["kernel"])
    again = S.build_stage_b(env, model, params, spec, cfg, tmp_path, progress=False)
    assert again.loaded and again.directory == res.directory
    assert "loss" in m and again.metrics == m  # a cached stage reports its training's last metrics
    for a, b in zip(jax.tree.leaves(again.params), jax.tree.leaves(res.params)):
        np.testing.assert_array_equal(a, b)


def test_stage_c_raises_expert_likelihood_projection_only_and_caches(setup, demos, tmp_path):
    env, model, params, spec = setup
    cfg = _cfg(S.stage_c_config, steps=40, learning_rate=1e-2)
    res = S.build_stage_c(env, model, params, spec, cfg, tmp_path, progress=False, demos=demos, evaluate=True)
    m = res.metrics
    print(f"stage C: expert log-lik/token {m['demo_logprob_start']:.3f} -> {m['demo_logprob']:.3f}, "
          f"success {m['success_start']:.2f} -> {m['success']:.2f}")
    assert m["demo_logprob"] > m["demo_logprob_start"] + 0.2
    assert 0.0 <= m["success"] <= 1.0
    trained = optim.trainable_mask(params, S.TRAINABLE["projection"])
    for path, new, old, t in zip(optim.param_paths(params), jax.tree.leaves(res.params), jax.tree.leaves(params),
                                 jax.tree.leaves(trained)):
        assert t == (not np.array_equal(new, old)), path
    again = S.build_stage_c(env, model, params, spec, cfg, tmp_path, progress=False, demos=demos)
    assert again.loaded
    for a, b in zip(jax.tree.leaves(again.params), jax.tree.leaves(res.params)):
        np.testing.assert_array_equal(a, b)
    # one compiled rollout served expert demos and both evaluations (mode is traced)
    assert R._rollout_from._cache_size() == 1


def test_one_compiled_rollout_serves_other_starting_layouts(setup):
    from emac_jax.envs import tabletop
    from emac_jax.experiments.evaluation import task_families

    env, model, params, spec = setup
    key, mode = jax.random.key(5), jnp.int32(R.MODES["policy"])
    kw = dict(num_envs=NUM_ENVS, num_steps=NUM_STEPS)
    a = R.rollout(env, model, spec, params, key, mode, **kw)
    n = R._rollout_from._cache_size()
    # other starting layouts (fewer objects) run in the same compiled scan
    few = tabletop.make_skill_env("tamp", num_objects=3, min_objects=1, max_objects=1, image_size=32,
                                  max_skill_steps=NUM_STEPS)
    assert env.same_dynamics(few) and few.same_dynamics(env)
    c = R.rollout(env, model, spec, params, key, mode, init_env=few, **kw)
    assert R._rollout_from._cache_size() == n
    k_reset, _ = jax.random.split(key)
    start = jax.jit(jax.vmap(few.reset))(jax.random.split(k_reset, NUM_ENVS))
    np.testing.assert_array_equal(c.obs.text[:, 0], start.obs.text)
    assert not np.array_equal(c.obs.text[:, 0], a.obs.text[:, 0])
    # resets with a task family each (p2, p1, p2, p1): the same scenes the key draws without them, in the same scan
    fams = jnp.asarray([1, 0, 1, 0], jnp.int32)
    f = R.rollout(env, model, spec, params, key, mode, families=fams, **kw)
    assert R._rollout_from._cache_size() == n
    np.testing.assert_array_equal(f.obs.text[:, 0], a.obs.text[:, 0])  # the scene described: the same
    np.testing.assert_array_equal(task_families(env, f.obs.task[:, 0]), np.asarray(fams))
    # in scenes of one block no stack task is open: asked for p2, they fall back to p1
    f1 = R.rollout(env, model, spec, params, key, mode, init_env=few, families=fams, **kw)
    np.testing.assert_array_equal(f1.obs.text[:, 0], c.obs.text[:, 0])
    np.testing.assert_array_equal(task_families(few, f1.obs.task[:, 0]), np.zeros(4))
    with pytest.raises(ValueError, match=r"families must be int32\[num_envs=4\]"):
        R.rollout(env, model, spec, params, key, mode, families=jnp.zeros(3, jnp.int32), **kw)
    # another camera is other dynamics (observations): refused, naming both
    other = tabletop.make_skill_env("tamp", num_objects=3, min_objects=3, max_objects=3, image_size=16,
                                    max_skill_steps=NUM_STEPS)
    assert not env.same_dynamics(other)
    with pytest.raises(ValueError, match="does not have the dynamics of env"):
        R.rollout(env, model, spec, params, key, mode, init_env=other, **kw)


def test_run_episodes_gives_each_episode_the_rollouts_outcome_and_frames(setup):
    """The evaluation's work queue (`run_episodes`, 3 slots over 12 episodes) against `rollout`'s batches of 4 from
    the same resets: the expert's and the greedy policy's episodes end as they do there, with the same steps and
    the recorded episodes' frames."""
    env, model, params, spec = setup
    keys = [jax.random.key(k) for k in (5, 6, 7)]
    fams = [jnp.asarray([1, 0, 1, 0], jnp.int32)] * 3
    pool = R.reset_pool(env, keys, fams, num_envs=NUM_ENVS)
    assert pool.obs.image.shape[0] == 12
    for mode in ("expert", "policy"):
        ref = [R.rollout(env, model, spec, params, k, jnp.int32(R.MODES[mode]), num_envs=NUM_ENVS,
                         num_steps=NUM_STEPS, families=f) for k, f in zip(keys, fams)]
        won = np.concatenate([np.asarray(t.won) for t in ref])
        steps = np.concatenate([np.asarray(t.steps) for t in ref])
        eps = R.run_episodes(env, model, spec, params, pool, jax.random.key(0), R.MODES[mode], slots=3,
                             num_steps=NUM_STEPS, record=2)
        np.testing.assert_array_equal(np.asarray(eps.won), won)
        np.testing.assert_array_equal(np.asarray(eps.steps), steps)
        np.testing.assert_array_equal(np.asarray(eps.live), np.asarray(ref[0].live[:2]))
        for j in range(2):
            n = min(int(steps[j]) + 1, NUM_STEPS)  # the frames before each step, then the end's
            np.testing.assert_array_equal(np.asarray(eps.image[j, :n]), np.asarray(ref[0].obs.image[j, :n]))
        if mode == "expert":  # the episodes end at different steps (else the queue has nothing to schedule)
            assert won.any() and len(set(steps.tolist())) > 1, steps
    for bad, match in ((dict(slots=0), "slots must be an int >= 1"), (dict(record=13), r"record must be .* N=12")):
        kw = dict(slots=3, num_steps=NUM_STEPS) | bad
        with pytest.raises(ValueError, match=match):
            R.run_episodes(env, model, spec, params, pool, jax.random.key(0), 1, **kw)


def test_bc_step_donated_equals_undonated_and_does_not_retrace(setup, demos):
    env, model, params, spec = setup
    tx = optim.adamw(1e-2, 10, 0)  # no warm-up: the first step moves the weights
    init, step = S.make_bc_step(model, spec, tx, batch_size=4)
    state, frozen = init(params, S.TRAINABLE["projection+qformer"])
    key = jax.random.key(1)
    s_ref, m_ref = jax.jit(step)(state, frozen, demos, key)  # (no-jit == jit: test_policy, on the pieces)
    jstep = jax.jit(step, donate_argnums=0)
    s_jit, m_jit = jstep(init(params, S.TRAINABLE["projection+qformer"])[0], frozen, demos, key)
    assert float(m_ref["loss"]) == float(m_jit["loss"])
    for a, b in zip(jax.tree.leaves(s_ref.trainable), jax.tree.leaves(s_jit.trainable)):
        np.testing.assert_array_equal(a, b)
    # the state it was given is intact (init copies: donation never deletes the caller's params)
    assert np.isfinite(np.asarray(params["projection"]["kernel"])).all()
    # only the selected parts train: the Q-Former and projection moved, the ViT and the LM did not
    moved = {k: any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(s_ref.trainable[k]),
                                                          jax.tree.leaves(params[k])))
             for k in ("projection", "qformer")}
    assert moved == {"projection": True, "qformer": True}
    assert all(x is None for x in jax.tree.leaves(s_ref.trainable["lm"], is_leaf=lambda x: x is None))
    for _ in range(2):
        s_jit, m = jstep(s_jit, frozen, demos, key)
    assert jstep._cache_size() == 1 and int(s_jit.step) == 3
    with pytest.raises(ValueError, match="matches no parameter"):
        init(params, "^nothing/")


def test_stage_c_with_extra_sequences_trains_on_both_and_keys_its_cache(setup, demos, tmp_path):
    """`extra` sequences (here: the demonstrations' own prompts cut to 5 tokens, the last 3 scored) join
    every minibatch, right-padded to one length; the stage's cache tells runs with and without them apart."""
    env, model, params, spec = setup
    short = jax.vmap(lambda o, h, hl, t, n: P.bc_example(spec, o, h, hl, t, n))(
        demos.obs, demos.history, demos.history_len, demos.expert_tokens, demos.expert_len)
    short = jax.tree.map(lambda x: x[:3], short)
    scored = jnp.broadcast_to(jnp.arange(5) >= 2, (3, 5))  # 3 scored tokens each
    short = P.SequenceExample(image=short.image, tokens=short.tokens[:, :5], attention=jnp.ones((3, 5), bool),
                              response=scored)
    both = S.concat_examples(short, short)
    assert both.tokens.shape == (6, 5)
    long = jax.tree.map(lambda x: x[:2], jax.vmap(lambda o, h, hl, t, n: P.bc_example(spec, o, h, hl, t, n))(
        demos.obs, demos.history, demos.history_len, demos.expert_tokens, demos.expert_len))
    mixed = S.concat_examples(long, short)
    t = long.tokens.shape[1]
    assert mixed.tokens.shape == (5, t) and not np.asarray(mixed.attention)[2:, 5:].any()
    np.testing.assert_array_equal(np.asarray(mixed.tokens)[2:, :5], np.asarray(short.tokens))
    seen = []

    def extra(key):
        seen.append(key)
        return short, jnp.ones((3,), bool)

    cfg = _cfg(S.stage_c_config, steps=3)
    res = S.build_stage_c(env, model, params, spec, cfg, tmp_path, progress=False, demos=demos, extra=extra,
                          extra_id="short")
    plain = S.build_stage_c(env, model, params, spec, cfg, tmp_path, progress=False, demos=demos)
    assert seen and not res.loaded and not plain.loaded and res.directory != plain.directory
    assert res.metrics["tokens"] == plain.metrics["tokens"] + 9  # the extra sequences' tokens count in the loss
    with pytest.raises(ValueError, match="pass `extra` and `extra_id`"):
        S.build_stage_c(env, model, params, spec, cfg, tmp_path, progress=False, demos=demos, extra=extra)
