"""TAMP corpus: plan-format rows from physics rollouts, loss mask on the plan only, replans, determinism, and the
symbolic plan's first step equal to the scripted expert's action."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _scenes import UP, scene_state  # noqa: I001

from emac_jax.agents import corpus as cp
from emac_jax.agents import expert as ex
from emac_jax.agents.textworld import TextWorld


@pytest.fixture(scope="module")
def built():
    from emac_jax.envs import tabletop
    senv = tabletop.make_skill_env("tamp", render=False, num_objects=3, min_objects=3, max_objects=3)
    world = TextWorld.for_tabletop(senv)
    spec = ex.ExpertSpec(world.space, prompt_len=128, plan_len=48)
    c, stats = cp.tamp_corpus(senv, world, spec, jax.random.key(0), num_envs=3, num_steps=2, extra_tasks=1,
                              return_stats=True)
    return senv, world, spec, c, stats


def test_rows_are_plan_format_with_target_only_loss(built):
    senv, world, spec, c, stats = built
    s = world.space
    assert len(c) > 6 and set(np.unique(c.kind)) <= {0, 1, 2}
    assert stats["expert_agreement"] == 1.0  # tamp_plan's first step is expert_action wherever the expert acts
    for i in range(len(c)):
        toks, att, lm = (np.asarray(x[i]) for x in (c.tokens, c.attention, c.loss_mask))
        n = int(att.sum())
        assert att[:n].all() and not att[n:].any() and not lm[~att].any()
        first = int(np.argmax(lm))
        assert toks[first - 1] == (s.id("<replan>") if c.kind[i] == 2 else s.id("<plan>"))
        assert lm[first:n].all() and toks[n - 1] == s.id("<eos>") and toks[0] == s.id("<bos>")
        target = toks[lm]
        assert s.is_step(target[0])
        acts, ok, present = ex.tw.plan_actions(world, target, 8)
        assert np.asarray(ok)[np.asarray(present)].all()  # every step names a command of the dictionary
        text = world.decode(toks[:n])
        np.testing.assert_array_equal(world.encode(text), toks[:n])  # tokens -> text -> tokens
        if c.kind[i] == 2:
            assert "<no> <replan>" in text and ("nothing happens ." in text or ": failed ." in text)
        if c.kind[i] == 1:
            assert "<mem> <fail> step 1:" in text


def test_agent_rows_are_the_vlm_prompt_to_the_experts_skill(built):
    """With `agent_spec`, every live state adds the VLM agent's row: `<bos> <task> x <hist> (step i: a)* <act>` ->
    the scripted expert's skill + `<eos>` (loss on those), the history the skills taken; other rows unchanged (the
    ALFWorld corpus's agent rows: tests/test_alfworld_experiment.py, with exact histories)."""
    from emac_jax.agents.policy import PolicySpec
    from emac_jax.envs.tabletop.experts import expert_action

    senv, world, spec, c, _ = built
    aspec = PolicySpec.for_env(senv, world.space, history_len=2)
    key, kw = jax.random.key(0), dict(num_envs=3, num_steps=2, extra_tasks=1)  # the fixture's corpus, c
    with_agent = cp.tamp_corpus(senv, world, spec, key, agent_spec=aspec, **kw)
    kind = np.asarray(with_agent.kind)
    rest = np.flatnonzero(kind != 3)
    np.testing.assert_array_equal(np.asarray(with_agent.tokens)[rest][:, :c.tokens.shape[1]], c.tokens)
    rows = np.flatnonzero(kind == 3)
    assert len(rows) >= 3  # at least every episode's first state
    ct, cl = world.commands()
    skills = {world.env_decode(np.asarray(ct[a])[: int(cl[a])]) for a in range(ct.shape[0])}
    texts = []
    for i in rows:
        n = int(with_agent.attention[i].sum())
        toks, m = np.asarray(with_agent.tokens[i][:n]), np.asarray(with_agent.loss_mask[i][:n])
        prompt, target = world.decode(toks[~m]), world.decode(toks[m])
        assert prompt.startswith("<bos> <task> ") and prompt.endswith("<act>"), prompt
        assert target.endswith(" <eos>") and target[: -len(" <eos>")] in skills, target
        texts.append((prompt, target[: -len(" <eos>")]))
    # episode 0's first state: the reset's expert skill, with an empty history
    s0 = jax.jit(senv.reset)(jax.random.split(jax.random.split(key, 3)[0], 3)[0])
    a0 = int(jax.jit(lambda s: expert_action(senv, s))(s0))
    assert texts[0][1] == world.env_decode(np.asarray(ct[a0])[: int(cl[a0])]), texts[0]
    assert texts[0][0].endswith("<hist> <act>")
    # the next state's history is the skill taken there (the expert's, or with epsilon a random one)
    later = [p for p, _ in texts if "<hist> step 1: " in p]
    assert later and all(p.split("<hist> step 1: ")[1][: -len(" <act>")].split(" step 2: ")[0] in skills
                         for p in later), later
    with pytest.raises(ValueError, match="action_len"):
        cp.tamp_corpus(senv, world, spec, key, agent_spec=PolicySpec(
            space=world.space, prompt_len=aspec.prompt_len + 1, action_len=aspec.action_len + 1, history_len=0,
            task_len=aspec.task_len), **kw)


def test_deterministic_by_seed(built):
    senv, world, spec, c, _ = built
    again = cp.tamp_corpus(senv, world, spec, jax.random.key(0), num_envs=3, num_steps=2, extra_tasks=1)
    np.testing.assert_array_equal(c.tokens, again.tokens)
    other = cp.tamp_corpus(senv, world, spec, jax.random.key(1), num_envs=3, num_steps=2, extra_tasks=1)
    assert c.tokens.shape != other.tokens.shape or not np.array_equal(c.tokens, other.tokens)


def test_save_load_and_batch(built, tmp_path):
    _, _, _, c, _ = built
    c.save(tmp_path / "c.npz")
    back = cp.Corpus.load(tmp_path / "c.npz")
    np.testing.assert_array_equal(back.loss_mask, c.loss_mask)
    b = back.batch(np.arange(3))
    b.validate()
    assert b.tokens.shape == (3, c.tokens.shape[1]) and float(b.weight.sum()) == 3.0
    from emac_jax.envs import tabletop
    push = tabletop.make_skill_env("push", render=False)
    with pytest.raises(ValueError, match="domain 'push'"):
        cp.tamp_corpus(push, None, None, jax.random.key(0))
    kitchen = type("Env", (), {"domain": "kitchen"})()
    with pytest.raises(ValueError, match="no plan labels for domain 'kitchen'; corpora exist for tamp, push, manip"):
        cp.skill_corpus(kitchen, None, None, jax.random.key(0))


def test_manipulation_plan_is_the_task_skill_then_nothing():
    row = jnp.array([0, 5, 0], jnp.int32)  # family 0 (one RT-1 skill), action-dictionary id 5
    plan = cp.manipulation_plan(None, None, None, row, 4)
    np.testing.assert_array_equal(np.asarray(plan), [5, -1, -1, -1])


def _push_data(xy):
    """mjx.Data of the push scene with object i resting upright at xy[i]."""
    return scene_state("push", {i: ((x, y, 0.03), UP) for i, (x, y) in enumerate(xy)})[2]


def test_push_plan_rolls_the_pushing_rule_forward():
    from emac_jax.envs import tabletop
    from emac_jax.envs.tabletop import experts, skills, tasks

    senv = tabletop.make_skill_env("push", render=False)
    texts = senv.dictionary.texts
    names = [o.name for o in senv.info.spec.objects]  # colour pairs: red 0 1, blue 2 3, green 4 5, yellow 6 7
    lut = jnp.asarray(experts.id_lookup(senv))
    rows = np.asarray(senv.tasks.rows)
    plan = jax.jit(lambda data, row, start: cp.push_plan(senv, lut, data, row, 6, start))
    c = skills.CORNER_XY

    def words(acts):
        return [texts[a] for a in np.asarray(acts) if a >= 0], int(np.sum(np.asarray(acts) < 0))

    # task 2: red and blue already in their corners; green and yellow in the middle, farthest from its corner first
    xy = [c[0] * 0.85, c[0] * 0.7, c[1] * 0.85, c[1] * 0.7, (0.05, 0.05), (0.1, -0.1), (-0.1, 0.1), (0.0, 0.0)]
    data = _push_data(xy)
    t2 = jnp.asarray(rows[[i for i, r in enumerate(rows) if r[0] == 1][0]])
    order = sorted(range(4, 8), key=lambda i: -np.linalg.norm(np.asarray(xy[i]) - c[i // 2]))
    corner = ("top left", "top right", "bottom left", "bottom right")
    want = [f"push the {names[i]} to the {corner[i // 2]} corner" for i in order]
    assert words(plan(data, t2, None)) == (want, 2)

    # task 3, left side: the left block nearest the left blocks' centroid is the anchor; the others go to it,
    # farthest first; no right-side block moves
    xy = [(-0.25, 0.15), (0.2, 0.1), (-0.1, 0.0), (0.15, -0.1), (-0.2, -0.15), (0.25, 0.0), (0.1, 0.15), (0.2, -0.15)]
    data = _push_data(xy)
    t3 = jnp.asarray(rows[[i for i, r in enumerate(rows) if r[0] == 2 and r[1] == 0][0]])
    left = [0, 2, 4]
    cen = np.mean([xy[i] for i in left], 0)
    anchor = min(left, key=lambda i: np.linalg.norm(np.asarray(xy[i]) - cen))
    rest = sorted((i for i in left if i != anchor), key=lambda i: -np.linalg.norm(np.subtract(xy[i], xy[anchor])))
    assert words(plan(data, t3, None)) == ([f"push the {names[i]} to the {names[anchor]}" for i in rest], 4)
    # the episode's start decides the side: with start positions all on the right, the left task has no block
    start = (jnp.zeros(4, jnp.int32), jnp.asarray(np.c_[np.full(8, 0.2), np.zeros(8), np.zeros(8)], jnp.float32))
    assert words(plan(data, t3, start)) == ([], 6)

    # task 1: the block closest to the corner goes to its partner, once
    t1 = jnp.asarray(rows[[i for i, r in enumerate(rows) if r[0] == 0][0]])
    a, b = np.asarray(tasks.task_args(data, senv.info, t1))[:2]
    assert words(plan(data, t1, None)) == ([f"push the {names[a]} to the {names[b]}"], 5)
