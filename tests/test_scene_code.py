"""The scene code (`envs.tabletop.text.scene_code`), its corpus rows and the visual tokens' alignment with it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _scenes import UP, scene_state  # noqa: I001

from emac_jax.agents import corpus as cp
from emac_jax.agents import expert as ex
from emac_jax.agents.textworld import TextWorld
from emac_jax.envs.tabletop import scene, text


def test_the_code_names_each_blocks_colour_and_support():
    """Two tokens per object slot in the scene's order: its colour and what it rests on (a block's colour, the
    table's third), `<pad> <pad>` for a parked object; read from physics."""
    parked = {i: ((scene.PARK_X, 0.1 * i, 0.03), UP) for i in range(3, 8)}
    setup = {0: ((-0.3, 0.0, 0.022), UP), 1: ((-0.3, 0.0, 0.062), UP), 2: ((0.3, 0.1, 0.02), UP), **parked}
    _, info, data = scene_state("tamp", setup)
    code = np.asarray(text.scene_code(data, info))
    assert code.shape == (text.scene_code_len(info),) == (16,)
    assert text.decode(code[:6]) == "red left green red blue right"
    assert not code[6:].any()


@pytest.fixture(scope="module")
def prefixed():
    from emac_jax.agents.policy import PolicySpec
    from emac_jax.envs import tabletop

    senv = tabletop.make_skill_env("tamp", render=False, num_objects=3, min_objects=3, max_objects=3)
    world = TextWorld.for_tabletop(senv)
    spec = ex.ExpertSpec(world.space, prompt_len=128, plan_len=48)
    aspec = PolicySpec.for_env(senv, world.space, history_len=2)
    kw = dict(num_envs=2, num_steps=2, extra_tasks=1, agent_spec=aspec)
    plain = cp.tamp_corpus(senv, world, spec, jax.random.key(0), **kw)
    coded = cp.tamp_corpus(senv, world, spec, jax.random.key(0), scene_prefix=True, vqa_rows=2, **kw)
    return senv, world, spec, aspec, plain, coded


def test_agent_and_vqa_rows_read_the_scene_code_first(prefixed):
    """With `scene_prefix`, each agent row is the plain corpus's, after the state's 6-token code (attended, never
    scored); `vqa_rows` adds questions about the state, answered after the same code; the expert's rows are
    unchanged."""
    senv, world, spec, aspec, plain, coded = prefixed
    q = text.scene_code_len(senv.info)
    kp, kc = np.asarray(plain.kind), np.asarray(coded.kind)
    for k in (0, 2):
        np.testing.assert_array_equal(np.asarray(coded.tokens)[kc == k][:, :64],
                                      np.asarray(plain.tokens)[kp == k][:, :64])
    a_plain = np.flatnonzero(kp == cp.AGENT_KIND)
    a_coded = np.flatnonzero(kc == cp.AGENT_KIND)
    assert len(a_plain) == len(a_coded) >= 2
    colours = {text.tok(o.colour) for o in senv.info.spec.objects}
    for i, j in zip(a_plain, a_coded):
        n = int(plain.attention[i].sum())
        tc = np.asarray(coded.tokens[j])
        np.testing.assert_array_equal(tc[q:q + n], np.asarray(plain.tokens[i][:n]))
        assert coded.attention[j][:q].all() and not coded.loss_mask[j][:q].any()
        assert set(tc[:q:2].tolist()) == colours  # 3 blocks, all present: each slot's colour
    vqa_rows = np.flatnonzero(kc == cp.VQA_KIND)
    assert len(vqa_rows) >= 2
    for j in vqa_rows:
        n = int(coded.attention[j].sum())
        t, m = np.asarray(coded.tokens[j][:n]), np.asarray(coded.loss_mask[j][:n])
        prompt, answer = world.decode(t[q:][~m[q:]]), world.decode(t[m])
        assert prompt.startswith("<bos> <task> ") and prompt.endswith("<act>") and answer.endswith("<eos>"), prompt
    with pytest.raises(ValueError, match="scene_prefix=True"):
        cp.tamp_corpus(senv, world, spec, jax.random.key(0), num_envs=1, num_steps=1, agent_spec=aspec, vqa_rows=1)


def test_align_loss_is_zero_exactly_at_the_code_embeddings():
    """`stages.align_loss`: 0 and accuracy 1 when every visual token is its code token's embedding; a token moved
    onto another embedding costs that distance and counts as wrong."""
    from emac_jax.nn import get_preset, init_vlm
    from emac_jax.train import stages

    cfg = get_preset("tiny")
    model, params = init_vlm(cfg, jax.random.key(0))
    table = params["lm"]["embed_tokens"]["embedding"]
    image = jax.random.randint(jax.random.key(1), (2, cfg.vit.image_size, cfg.vit.image_size, 3), 0, 256
                               ).astype(jnp.uint8)
    code = jnp.asarray(np.arange(2 * cfg.qformer.num_queries).reshape(2, -1) + 1, jnp.int32)
    feats = model.apply({"params": params}, image, method=lambda m, i: m.image_features(i))
    # the projection that writes exactly the code's embeddings from these features (least squares: 8 tokens)
    x = np.asarray(feats).reshape(-1, feats.shape[-1])
    y = np.asarray(table)[np.asarray(code).reshape(-1)]
    xa = np.concatenate([x, np.ones((len(x), 1))], 1)
    w = np.linalg.lstsq(xa, y, rcond=None)[0]
    exact = {**params, "projection": {"kernel": jnp.asarray(w[:-1]), "bias": jnp.asarray(w[-1])}}
    loss, acc = stages.align_loss(model, exact, image, code)
    assert float(loss) < 1e-6 and float(acc) == 1.0
    loss0, acc0 = stages.align_loss(model, params, image, code)
    assert float(loss0) > 0.5 and float(acc0) < 0.5
    with pytest.raises(ValueError, match="num_queries"):
        stages.align_loss(model, params, image, code[:, :-1])


def test_a_stage_step_with_the_alignment_as_its_anchor_moves_the_visual_tokens_onto_the_code():
    """`stages.make_step(..., anchor=...)` (stage C's `stage_c.align_weight`): with no token to clone (all weights 0)
    the anchor alone trains, and 30 steps on the projection bring the visual tokens nearer their code's embeddings."""
    from emac_jax import optim
    from emac_jax.agents.policy import SequenceExample
    from emac_jax.nn import get_preset, init_vlm
    from emac_jax.train import stages

    cfg = get_preset("tiny")
    model, params = init_vlm(cfg, jax.random.key(0))
    s = cfg.vit.image_size
    image = jax.random.randint(jax.random.key(1), (4, s, s, 3), 0, 256).astype(jnp.uint8)
    code = jnp.asarray(np.arange(4 * cfg.qformer.num_queries).reshape(4, -1) % 7 + 1, jnp.int32)
    ex_ = SequenceExample(image=image[:2], tokens=jnp.ones((2, 6), jnp.int32), attention=jnp.ones((2, 6), bool),
                          response=jnp.ones((2, 6), bool))
    init, step = stages.make_step(model, optim.adamw(3e-2, 30, 1, weight_decay=0.0, clip_norm=1.0),
                                  lambda _, k: (ex_, jnp.zeros((2,), bool)),
                                  anchor=lambda p, k: stages.align_loss(model, p, image, code)[0])
    state, frozen = init(params, stages.TRAINABLE["projection"])
    before = float(stages.align_loss(model, params, image, code)[0])
    jstep = jax.jit(step)
    for _ in range(30):
        state, metrics = jstep(state, frozen, None, jax.random.key(2))
    after = float(stages.align_loss(model, optim.combine(state.trainable, frozen), image, code)[0])
    assert float(metrics["anchor"]) == pytest.approx(float(metrics["loss"]))  # no cloning term: all weights 0
    assert after < 0.5 * before, (before, after)


def test_code_vqa_rows_answer_after_the_code_and_an_lm_trained_on_them_answers_better(prefixed):
    """`scene_code.code_vqa_rows`: each row is the scene's code, then `<bos> <task> question <act>`, then the scored
    answer and `<eos>` (only those scored); a tiny LM trained 300 steps on fresh rows (16 reset scenes x 4
    questions a step) answers held-out scenes' q1 (left / centre / right) from the code far above its start
    (measured on this CPU: 20.9% -> 65.7%; q3 45.8% -> 81.4%), scored by `code_vqa_accuracy`."""
    import optax

    from emac_jax import optim
    from emac_jax.experiments.scene_code import code_vqa_accuracy, code_vqa_rows
    from emac_jax.losses import token_cross_entropy
    from emac_jax.nn import DecoderLM
    from emac_jax.train.pretrain_lm import expert_lm_config

    senv, world, *_ = prefixed
    width, q = 48, text.scene_code_len(senv.info)
    t, a, m = jax.jit(lambda k: code_vqa_rows(senv, world.space, width, k, 2, 4, 0))(jax.random.key(0))
    assert t.shape == (8, width)
    colours = {text.tok(o.colour) for o in senv.info.spec.objects}
    for i in range(8):
        row, att, mask = np.asarray(t[i]), np.asarray(a[i]), np.asarray(m[i])
        assert set(row[:q:2].tolist()) == colours and att[:q].all() and not mask[:q].any()
        n = int(att.sum())
        prompt, answer = world.decode(row[q:n][~mask[q:n]]), world.decode(row[mask])
        if mask.any():
            assert prompt.startswith("<bos> <task> ") and prompt.endswith("<act>") and answer.endswith("<eos>")
    lm = DecoderLM(expert_lm_config(world.space, "tiny"))
    params = lm.init(jax.random.key(1), jnp.ones((1, width), jnp.int32))["params"]
    held = jax.random.key(5)
    before = code_vqa_accuracy(lm, params, senv, world.space, width, held, scenes=64)
    tx = optim.adamw(3e-3, 300, 30, weight_decay=0.0, clip_norm=1.0)

    @jax.jit
    def step(p, o, k):
        tk, at, mk = code_vqa_rows(senv, world.space, width, k, 16, 4, 0)
        loss = lambda p: token_cross_entropy(lm.apply({"params": p}, tk, at)[0], tk, mk, shift=True)  # noqa: E731
        g = jax.grad(loss)(p)
        u, o = tx.update(g, o, p)
        return optax.apply_updates(p, u), o

    opt = tx.init(params)
    for i in range(300):
        params, opt = step(params, opt, jax.random.fold_in(jax.random.key(2), i))
    after = code_vqa_accuracy(lm, params, senv, world.space, width, held, scenes=64)
    assert after["q1"] > before["q1"] + 25 and after["q1"] > 50, (before, after)
