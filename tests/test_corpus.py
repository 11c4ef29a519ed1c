"""TAMP corpus: plan-format rows from physics rollouts, loss mask on the plan only, replans, determinism, and the
symbolic plan's first step equal to the scripted expert's action."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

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
    with pytest.raises(ValueError, match="no plan labels for domain 'push'; corpora exist for tamp, manipulation"):
        cp.skill_corpus(push, None, None, jax.random.key(0))


def test_manipulation_plan_is_the_task_skill_then_nothing():
    row = jnp.array([0, 5, 0], jnp.int32)  # family 0 (one RT-1 skill), action-dictionary id 5
    plan = cp.manipulation_plan(None, None, None, row, 4)
    np.testing.assert_array_equal(np.asarray(plan), [5, -1, -1, -1])
