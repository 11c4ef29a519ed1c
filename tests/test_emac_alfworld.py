"""EMAC+'s compiled iteration (train.emac) on the ALFWorld twin: real games, the same step as the tabletop's.

Two real valid_seen games (skipped without ALFWORLD_DATA), the tiny VLM at 64 px (the twin's smallest image) and a
tiny expert LM over the games' vocabulary: the step runs in one jit, labels every live step of the rollout, and
trains the projection only. It uses the "w/ CE loss" ablation (`loss="ce"`), so that path compiles and trains too
(the tabletop tests use DPO).
"""

import os

import jax
import numpy as np
import pytest

DATA = os.environ.get("ALFWORLD_DATA")
pytestmark = pytest.mark.skipif(not DATA, reason="ALFWORLD_DATA is not set")


def test_emac_step_on_two_real_alfworld_games():
    from emac_jax.agents import expert as ex
    from emac_jax.agents.textworld import TextWorld
    from emac_jax.envs.alfworld import AlfworldEnv, Limits, filtered_games, load_games, task_type_of
    from emac_jax.nn import DecoderLM, get_preset, init_vlm
    from emac_jax.train.emac import emac_config, make_emac

    paths = filtered_games(DATA, "valid_seen")
    picks = [p for p in paths if task_type_of(p) == "pick_and_place_simple"][:1]
    picks += [p for p in paths if task_type_of(p) == "pick_heat_then_place_in_recep"][:1]
    games = load_games(picks, Limits(image_size=64))
    env = AlfworldEnv(games)
    world = TextWorld.for_alfworld(games)
    espec = ex.ExpertSpec(world.space, prompt_len=96, plan_len=32, memory_len=16, feedback_len=8,
                          memory_plan_len=16, max_candidates=8, replan_steps=2)
    vcfg = get_preset("tiny", lm={"vocab_size": world.space.vocab_size, "max_len": 160}, vit={"image_size": 64})
    model, params = init_vlm(vcfg, jax.random.key(0))
    cfg = emac_config(num_envs=2, horizon=3, iterations=2, epochs=1, batch_size=4, num_batches=1,
                      buffer_capacity=16, learning_rate=1e-2, warmup_steps=0, history_len=1, lora_steps=1,
                      loss="ce")
    init, step = make_emac(cfg, env, vlm=(model, params), expert=(DecoderLM(vcfg.lm), params["lm"]), world=world,
                           expert_spec=espec)
    s0 = jax.jit(init)(jax.random.key(1))
    assert s0.memory.count.shape[0] == len(games)  # one memory slot set per game (the task)
    s1, m = jax.jit(step)(s0, jax.random.key(2))
    m = jax.device_get(m)
    assert all(np.isfinite(v) for v in m.values()), m
    assert m["policy/loss"] > 0 and m["dpo/accuracies"] == 0.0  # token CE on the expert's actions, no DPO terms
    assert 0 <= m["invalid"] <= 1 and 0 <= m["expert_agreement"] <= 1
    # nobody wins a heat-and-place or pick-and-place game in 3 steps: every step of both episodes is live
    assert m["success"] == 0.0 and m["steps"] == 3.0
    assert int(s1.buffer.size) == int(m["buffer/size"]) == 6
    moved = [not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(s1.vlm.trainable),
                                                      jax.tree.leaves(s0.vlm.trainable))]
    assert any(moved)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(s1.vlm.frozen), jax.tree.leaves(s0.vlm.frozen)))
    # both episodes failed: the expert retrospected each (verified or not, never more than failed)
    assert m["replans/verified"] <= m["replans/failed"] <= 2


def test_tiny_emac_builds_the_twin_setup_of_emac_step_benchmark():
    """`tiny_emac(domain="alfworld")` (what `emac_step.py --domain alfworld` times; the benchmark itself checks that
    the fused step and the host loop reach the same run): one game per task type, rendered, over one TokenSpace."""
    from emac_jax.envs.alfworld import AlfworldEnv, task_type_of
    from emac_jax.testing import ALFWORLD_IMAGE_SIZE, tiny_emac

    with pytest.raises(ValueError, match="alfworld_games must be at least 1"):
        tiny_emac(domain="alfworld", alfworld_games=0)
    cfg, env, kw = tiny_emac("quick", domain="alfworld")
    assert isinstance(env, AlfworldEnv) and env.render
    assert len({task_type_of(i.path) for i in env.games.infos}) == len(env.games) == 6
    assert env.games.limits.image_size == ALFWORLD_IMAGE_SIZE == kw["vlm"][0].config.vit.image_size
    assert kw["vlm"][0].config.lm.vocab_size == kw["world"].space.vocab_size
    assert cfg.num_envs == 16 and cfg.horizon == 3
