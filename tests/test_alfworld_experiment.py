"""The ALFWorld experiment's pieces: the stage-A corpus of the searching expert's plans, game sets split from one
load, per-task-type scoring, rows grouped by loss, and `alfworld.main`'s glue with the compiled pipeline stubbed.

The corpus test compiles one small vmapped program on real games (skipped without ALFWORLD_DATA); the rest compile
nothing."""

import dataclasses
import json
import os
import re

import jax
import numpy as np
import pytest

DATA = os.environ.get("ALFWORLD_DATA")
needs_data = pytest.mark.skipif(not DATA, reason="ALFWORLD_DATA is not set")


@pytest.fixture(scope="module")
def games():
    from emac_jax.envs.alfworld import Limits, filtered_games, load_games
    from emac_jax.envs.alfworld.data import balanced_games

    return load_games(balanced_games(filtered_games(DATA, "valid_seen"), 6), Limits(image_size=64))


@needs_data
def test_alfworld_corpus_labels_are_the_searching_experts_plans(games):
    from emac_jax.agents import expert as ex
    from emac_jax.agents.alfworld_corpus import alfworld_corpus
    from emac_jax.agents.textworld import TextWorld
    from emac_jax.envs.alfworld import AlfworldEnv
    from emac_jax.envs.alfworld.reference import ReferenceGame

    env = AlfworldEnv(games, render=False)
    world = TextWorld.for_alfworld(games, max_steps=32)
    spec = ex.ExpertSpec(world.space, prompt_len=192, plan_len=64, memory_len=32, feedback_len=8, memory_plan_len=24,
                         history_len=2)
    key = jax.random.key(3)
    kw = dict(num_envs=3, num_steps=3, epsilon=0.0, plan_steps=6)
    corpus, stats = alfworld_corpus(env, world, spec, key, return_stats=True, **kw)
    again = alfworld_corpus(env, world, spec, key, **kw)
    np.testing.assert_array_equal(corpus.tokens, again.tokens)  # deterministic by key
    assert 0.0 <= stats["episodes_won"] <= 1.0
    kinds = np.asarray(corpus.kind)
    # every live state gives a plan row and an inadmissible-command replan row (epsilon 0: nothing else)
    assert set(kinds.tolist()) <= {0, 1, 2} and (kinds == 2).sum() == (kinds < 2).sum() > 0
    texts = []
    for i in range(len(corpus)):
        n = int(corpus.attention[i].sum())
        m = np.asarray(corpus.loss_mask[i][:n])
        prompt, target = world.decode(corpus.tokens[i][:n][~m]), world.decode(corpus.tokens[i][:n][m])
        assert target.startswith("step ") and target.endswith("<eos>"), target
        if kinds[i] == 2:
            assert "Nothing happens." in prompt and prompt.endswith("<no> <replan>"), prompt
        else:
            assert prompt.endswith("<plan>") and target.startswith("step 1: "), (prompt, target)
        texts.append((prompt, target))
    # rows come per episode, per step: [plan, replan] (epsilon 0, no game is won in 3 commands)
    assert kinds.tolist()[:2] == [0, 2] and len(corpus) == 2 * kw["num_envs"] * kw["num_steps"]
    steps = lambda text: [c.strip() for c in re.split(r"step \d+: ", text.replace("<eos>", ""))[1:]]  # noqa: E731
    # episode 0: its plans, played in the plain-Python engine (the twin's oracle), name admissible commands all
    # the way, and the plan from step 1 is the plan from step 0 one command on (the expert follows its own plan)
    ref = ReferenceGame(games.infos[stats["games"][0]])
    ref.reset()
    plan0 = steps(texts[0][1])
    for cmd in plan0:
        assert cmd in ref.admissible(), (cmd, ref.admissible())
        ref.step(cmd)
    assert len(plan0) == kw["plan_steps"] and steps(texts[2][1])[:-1] == plan0[1:]
    # the replan after a bad command (the state unchanged) repeats the plan, numbered from the failed step
    assert steps(texts[1][1]) == plan0 and texts[3][1].startswith("step 2: ")
    for (prompt, _), k in zip(texts, kinds):
        assert ("<fail> step 1:" in prompt) == (k == 1), prompt  # memory P's entry: step 0's bad command
    # the prompts show the commands taken so far (history_len=2), the replan's before the failed command
    hist = lambda t: " ".join(["<hist>"] + [f"step {i + 1}: {c}" for i, c in enumerate(plan0[max(t - 2, 0):t])])
    for t in range(kw["num_steps"]):
        assert hist(t) + " <obs> " in texts[2 * t][0], (t, texts[2 * t][0])
        assert hist(t) + " <act> " in texts[2 * t + 1][0], (t, texts[2 * t + 1][0])
    with pytest.raises(ValueError, match="TextWorld.for_alfworld"):
        alfworld_corpus(env, dataclasses.replace(world, templates=None), spec, key, **kw)

    # agent rows (the VLM's prompt: task, own history, <act> -> the privileged expert's command + <eos>), one per
    # live state after the plan and replan rows; the other rows are unchanged
    from emac_jax.agents.policy import PolicySpec
    from emac_jax.envs.alfworld.expert import privileged_policy

    aspec = PolicySpec.for_env(env, world.space, history_len=2)
    with_agent = alfworld_corpus(env, world, spec, key, agent_spec=aspec, **kw)
    ak = np.asarray(with_agent.kind)
    assert ak.tolist()[:3] == [0, 2, 3] and (ak == 3).sum() == (ak == 2).sum() == len(corpus) // 2
    rest = np.flatnonzero(ak != 3)
    t = corpus.tokens.shape[1]
    np.testing.assert_array_equal(np.asarray(with_agent.tokens)[rest][:, :t], corpus.tokens)
    agent = [world.decode(with_agent.tokens[i][: int(with_agent.attention[i].sum())]) for i in np.flatnonzero(ak == 3)]
    s0 = env.reset(jax.random.split(jax.random.split(key, kw["num_envs"])[0])[0])
    ct, cl = ex.tw.alfworld_command_tokens(world, s0.pipeline_state.scene, s0.pipeline_state.game, env.layout)
    a0 = int(privileged_policy(s0.pipeline_state.scene, s0.pipeline_state.game, env.layout))
    first = world.env_decode(np.asarray(ct[a0])[: int(cl[a0])])
    assert agent[0].endswith(f"<hist> <act> {first} <eos>") and agent[0].startswith("<bos> <task> "), agent[0]
    fresh = ReferenceGame(games.infos[stats["games"][0]])
    fresh.reset()
    assert first in fresh.admissible(), (first, fresh.admissible())
    for step, text in enumerate(agent[: kw["num_steps"]]):  # episode 0: the history is the commands taken
        assert text.split(" <act> ")[0].endswith(hist(step)), (step, text)
        m = np.asarray(with_agent.loss_mask[np.flatnonzero(ak == 3)[step]])
        target = world.decode(with_agent.tokens[np.flatnonzero(ak == 3)[step]][m])
        assert target == text.split(" <act> ")[1] and "step" not in target, target
    with pytest.raises(ValueError, match="history_len"):
        alfworld_corpus(env, world, spec, key, agent_spec=PolicySpec.for_env(env, world.space, history_len=30),
                        **kw)
    # agent_label="searching": the agent rows' command is the searching expert's, the first of each state's plan
    # row (the privileged expert's goes straight to where the object is); prompts and other rows unchanged
    searching = alfworld_corpus(env, world, spec, key, agent_spec=aspec, agent_label="searching", **kw)
    np.testing.assert_array_equal(np.asarray(searching.kind), ak)
    np.testing.assert_array_equal(np.asarray(searching.tokens)[rest], np.asarray(with_agent.tokens)[rest])
    rows3, rows0 = np.flatnonzero(ak == 3), np.flatnonzero(ak <= 1)  # plan rows: kind 0, or 1 with memory P

    def target(c, i):
        return world.decode(np.asarray(c.tokens[i])[np.asarray(c.loss_mask[i])])

    plan_first = [target(searching, i).split(" step 2:")[0].removeprefix("step 1: ").removesuffix(" <eos>")
                  for i in rows0[: len(rows3)]]
    got = [target(searching, i).removesuffix(" <eos>") for i in rows3]
    assert got[: kw["num_steps"]] == plan_first[: kw["num_steps"]], (got[:4], plan_first[:4])
    assert got != [target(with_agent, i).removesuffix(" <eos>") for i in rows3]
    with pytest.raises(ValueError, match="agent_label"):
        alfworld_corpus(env, world, spec, key, agent_spec=aspec, agent_label="oracle", **kw)


@needs_data
def test_game_subsets_share_the_vocab_and_match_the_full_set(games):
    sub = games.subset([4, 1])
    assert sub.vocab is games.vocab and sub.limits == games.limits and len(sub) == 2
    assert [i.path for i in sub.infos] == [games.infos[4].path, games.infos[1].path]
    for a, b in zip(jax.tree.leaves(sub.scenes), jax.tree.leaves(games.scenes)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[[4, 1]])
    with pytest.raises(ValueError, match=r"indices must be in \[0, 6\)"):
        games.subset([6])


@needs_data
def test_stage_cache_keys_do_not_depend_on_how_alfworld_data_is_spelled(games):
    """A relative $ALFWORLD_DATA and an absolute one name the same games: one cache entry for stages B and C."""
    from emac_jax.envs.alfworld import AlfworldEnv, Limits, load_games

    paths = [i.path for i in games.infos[:2]]
    rel = load_games([os.path.relpath(p) for p in paths], Limits(image_size=64))
    absolute = load_games([os.path.abspath(p) for p in paths], Limits(image_size=64))
    assert rel.infos[0].path != absolute.infos[0].path
    assert AlfworldEnv(rel).fingerprint() == AlfworldEnv(absolute).fingerprint()


def test_balanced_cuts_and_task_types_of_generated_games():
    from emac_jax.envs.alfworld.data import balanced_games, task_type_of

    paths = [f"/d/valid_seen/{t}-Obj-{i}/trial_{i}/game.tw-pddl" for t in ("look_at_obj_in_light",
                                                                            "pick_and_place_simple") for i in range(3)]
    got = [task_type_of(p) for p in balanced_games(paths, 4)]
    assert got == ["look_at_obj_in_light", "pick_and_place_simple"] * 2
    assert balanced_games(paths, 0) == paths and balanced_games(paths, 99) == paths
    assert task_type_of("/w/generated_games/pick_two_obj_and_place-gen-7/game.tw-pddl") == "pick_two_obj_and_place"


def test_per_task_type_scores():
    from emac_jax.experiments.alfworld import per_type

    out = per_type(["Pick", "Pick", "Look"], np.array([True, False, True]), np.array([10, 30, 4]))
    assert out["Pick"] == 50.0 and out["Look"] == 100.0 and out["avg"] == pytest.approx(200 / 3)
    assert out["Pick/steps"] == 20.0 and out["avg/steps"] == pytest.approx(44 / 3)
    assert np.isnan(out["Heat"]) and np.isnan(out["Heat/steps"])


def test_run_rows_groups_rows_by_loss_and_keeps_row_order(monkeypatch):
    """The CE row is a second compiled program (the loss is static): run_rows runs one group per loss and hands
    back the state and history in row_members' order."""
    import ml_collections

    from emac_jax.experiments import members as ms

    calls = []

    def run_members(c, envs, models, lm, pi_ref, workdir, members, *, resume, subdir="emac", loss=None):
        calls.append((loss, subdir, [m["label"] for m in members]))
        vals = np.array([10.0 * len(calls) + i for i in range(len(members))])
        return {"x": vals}, [{"iteration": 0, "success": vals, "time_s": 1.0}]

    monkeypatch.setattr(ms, "run_members", run_members)
    cfg = ml_collections.ConfigDict(dict(rows=("emac", "ce", "frozen_llm"), seeds=2, emac=dict()))
    state, history, labels = ms.run_rows(cfg, None, None, None, None, "w")
    assert calls == [("dpo", "emac", ["emac", "emac", "frozen_llm", "frozen_llm"]), ("ce", "emac_ce", ["ce", "ce"])]
    assert labels == [("emac", 0), ("emac", 1), ("ce", 0), ("ce", 1), ("frozen_llm", 0), ("frozen_llm", 1)]
    np.testing.assert_array_equal(state["x"], [10, 11, 20, 21, 12, 13])
    np.testing.assert_array_equal(history[0]["success"], [10, 11, 20, 21, 12, 13])
    assert history[0]["time_s"] == 1.0


@needs_data
def test_alfworld_main_glue_with_a_stubbed_pipeline(tmp_path, monkeypatch):
    """alfworld.main end to end with the compiled stages replaced by stand-ins: the games loaded and split, the
    rows, pi_ref and the text expert in both tables, the paper's rows beside ours, the files written."""
    from emac_jax.experiments import alfworld, pipeline
    from emac_jax.experiments import members as ms
    from emac_jax.experiments.configs import alfworld as configs

    seen = {}

    def build_stage_a(c, envs, models, w, *, corpus_fn, data_key):
        seen["train"] = len(data_key)
        return "lm", {}

    def evaluate(c, envs, models, ps, games, keep_frames=False, visual_noise=None, progress=True):
        seen.setdefault("noise", []).append(visual_noise)
        if visual_noise is not None:  # the robustness figure's: the noise games only
            seen["noise_games"] = {k: len(g) for k, g in games.evals.items()}
            return [{f"{k}/avg": 50.0 - 100 * visual_noise + j for k in games.evals} for j in range(len(ps))]
        seen["sets"] = {k: alfworld.task_types(g) for k, g in games.evals.items()}
        res = [{f"{k}/{col}": (10.0 if p == "pi_ref" else float(p)) for k in games.evals for col in alfworld.COLUMNS}
               for p in ps]
        for r, p in zip(res, ps):
            r.update({f"{k}/{col}/steps": 30.0 for k in games.evals for col in alfworld.COLUMNS})
            # each game's outcome (6 per set), for the paired difference: pi_ref wins 1, every other agent 4
            r.update({f"{k}/avg/won": [0, 0, 0, 0, 0, 1] if p == "pi_ref" else [1, 1, 1, 0, 0, 1]
                      for k in games.evals})
        return res, {"Pick": (np.zeros((3, 64, 64, 3), np.uint8), np.array([True, True, False]))}

    def text_expert_trials(c, envs, models, lm, games, *, trials, text_noise=None, lora_steps=0, lora_lr=0.0,
                           progress=True):
        seen.setdefault("trials", []).append((trials, text_noise, lora_steps))
        return [{"results": {f"{k}/avg": 20.0 + t - 10 * (text_noise or 0) for k in games.evals},
                 "verified": {k: t for k in games.evals}} for t in range(trials)]

    monkeypatch.setattr(pipeline, "build_models", lambda c, e: "models")
    monkeypatch.setattr(pipeline, "build_stage_a", build_stage_a)
    monkeypatch.setattr(pipeline, "build_vision", lambda c, e, m, lm, w: ("pi_ref", {}))
    monkeypatch.setattr(ms, "run_rows", lambda c, e, m, lm, pi, w, resume: (
        [50.0, 60.0, 70.0], [], [("emac", 0), ("ce", 0), ("frozen_llm", 0)]))
    monkeypatch.setattr(ms, "params_of", lambda state, j: state[j])
    monkeypatch.setattr(alfworld, "evaluate", evaluate)
    monkeypatch.setattr(alfworld, "evaluate_text_expert", lambda c, e, m, lm, g: {
        f"{k}/{col}{s}": 5.0 for k in g.evals for col in alfworld.COLUMNS for s in ("", "/steps")})
    monkeypatch.setattr(alfworld, "text_expert_trials", text_expert_trials)
    monkeypatch.setenv("EMAC_JAX_CACHE", "0")
    cfg = configs.get_config("cpu")
    cfg.data.max_train_games, cfg.data.max_eval_games, cfg.data.generated_per_type = 6, 6, 1
    data = alfworld.main(cfg, tmp_path, False)
    split = configs.eval_split(cfg)
    assert seen["train"] == 6 and data["games"] == {"train": 6, split: 6, "generated": 6}
    assert sorted(seen["sets"]["generated"]) == sorted(alfworld.TYPES.values())  # one generated game per type
    assert len(set(seen["sets"][split])) == 6  # the balanced cut: one game of each type
    assert data["results"]["EMAC+ w/ CE loss"][0][f"{split}/avg"] == 60.0
    table = (tmp_path / "table.md").read_text()
    assert "| EMAC+ (paper) | 88.0 | 79.0 | 93.0 | 90.0 | 90.0 | 88.0 | 74.0 |" in table
    assert "| text-only expert M_l (stage A) (ours) | 5.0 |" in table
    assert "| BC-only VLM (pi_ref) (ours) | 10.0 |" in table
    assert "generated games" in table and f"ours here are on {split}" in table or split == "valid_unseen"
    # the paired difference to the BC-only VLM, game by game, for every VLM row (not the text-only expert)
    diff = data["difference_to_pi_ref"]
    assert set(diff) == {"EMAC+", "EMAC+ w/ CE loss", "EMAC+ w/o LLM re-planning"}
    m, lo, hi, n = diff["EMAC+"][f"{split}/avg"]
    assert (m, n) == (50.0, 6) and lo <= m <= hi
    assert "| EMAC+ | **+50.0 [" in table and "minus the BC-only VLM's, paired" in table
    # the robustness figure: the EMAC+ row's seed 0 and pi_ref under visual noise, the text expert under token
    # noise, at every rate, on the split's games only; the expert curve: 3 trials with the EMAC+ row's LoRA steps
    rates = cfg.eval.noise_rates
    assert seen["noise"][0] is None and seen["noise"][1:] == list(rates) and seen["noise_games"] == {split: 6}
    assert seen["trials"] == [(1, r, 0) for r in rates] + [(3, None, cfg.emac.lora_steps)]
    assert "| EMAC+ (visual noise) | 50.0 | 40.0 | 30.0 | 20.0 | 10.0 | 0.0 |" in table
    assert "| BC-only VLM (pi_ref) (visual noise) | 51.0 | 41.0 |" in table
    assert "| text-only expert M_l (stage A) (token noise) | 20.0 | 19.0 | 18.0 |" in table
    assert "| text-only expert, trial k (6 " + split + " games) | 20.0 | 21.0 | 22.0 |" in table
    for name in ("table.json", "curves.png", "episode_pick.gif", "config.json", "robustness.png",
                 "expert_curve.png"):
        assert (tmp_path / name).exists(), name
    saved = json.loads((tmp_path / "table.json").read_text())
    assert saved["eval_split"] == split and saved["robustness"]["rates"] == list(rates)
    assert saved["expert_curve"]["verified"] == [0, 1]


def test_alfworld_bad_input_fails_before_anything_compiles(tmp_path, monkeypatch):
    from emac_jax.experiments import alfworld
    from emac_jax.experiments.configs import alfworld as configs

    cfg = configs.get_config("cpu")
    cfg.rows = ("emac", "bogus")
    with pytest.raises(ValueError, match="unknown row 'bogus'"):
        alfworld.main(cfg, tmp_path, False)
    cfg = configs.get_config("cpu")
    cfg.eval.noise_rates = (0.0, 1.5)
    with pytest.raises(ValueError, match=r"noise_rates=\(0.0, 1.5\) must be rates in \[0, 1\]"):
        alfworld.main(cfg, tmp_path, False)
    monkeypatch.delenv("ALFWORLD_DATA", raising=False)
    with pytest.raises(ValueError, match="set ALFWORLD_DATA"):
        alfworld.main(configs.get_config("cpu"), tmp_path, False)
    with pytest.raises(SystemExit, match="alfworld: no ALFWorld data: set ALFWORLD_DATA"):  # the command: no traceback
        alfworld.cli(["alfworld", f"--workdir={tmp_path}"])
    with pytest.raises(ValueError, match="unknown preset"):
        configs.get_config("laptop")


def test_rollout_from_given_start_states_checks_their_count():
    import types

    import jax.numpy as jnp

    from emac_jax.train import rollout as ro

    states = types.SimpleNamespace(obs=jnp.zeros((2, 1)))
    with pytest.raises(ValueError, match="init_state holds 2 environments but num_envs=3"):
        ro.rollout(None, None, None, None, jax.random.key(0), jnp.int32(2), num_envs=3, num_steps=1,
                   init_state=states)


@needs_data
def test_text_expert_trials_feed_each_games_verified_replan_back_to_that_game(games, monkeypatch):
    """text_expert_trials' bookkeeping, with the expert's rollout and retrospection replaced by stand-ins that
    read the game from its task text: every game fails trial 1; a game whose stand-in replan is "verified" pushes it
    into memory P under its own index (the padded slots of the last chunk push nothing), and trial 2 wins exactly the
    games whose prompt memory holds their own replan; one LoRA round sees one row per real game, weighted by
    `verified`. The real rollout and retrospection are tested in test_expert.py."""
    import types

    import jax.numpy as jnp
    import ml_collections

    from emac_jax import lora
    from emac_jax.agents import expert as ex
    from emac_jax.agents import finetune
    from emac_jax.agents.textworld import TextWorld
    from emac_jax.envs.alfworld import AlfworldEnv
    from emac_jax.experiments import alfworld
    from emac_jax.experiments.alfworld import Games

    world = TextWorld.for_alfworld(games, max_steps=8)
    spec = ex.ExpertSpec(world.space, prompt_len=192, plan_len=16, memory_len=32, feedback_len=4, memory_plan_len=4)
    code = lambda task: jnp.sum(task) % 997 + 1  # noqa: E731 - a game's id, read from its task tokens

    def run_expert(lm, params, adapters, spec_, world_, step, state, entries, key, T, **kw):
        mine = entries.mask & (entries.plan[:, 0] == code(state.obs.task))
        won = jnp.any(mine) & (adapters["scale"] > 0)
        return ex.Trajectory(states=state, actions=jnp.zeros((T,), jnp.int32), ok=jnp.ones((T,), bool),
                             live=jnp.arange(T) < 3, success=won, matched=jnp.ones((T,), bool))

    def retrospect(lm, params, adapters, spec_, world_, step, traj, entries, key, **kw):
        c = code(traj.states.obs.task)
        n = spec.prompt_len + spec.plan_len
        return ex.Retrospection(
            failed=~traj.success, verified=~traj.success & (c % 2 == 0), fail_step=jnp.int32(1),
            feedback=jnp.full((spec.feedback_len,), 5, jnp.int32), plan=jnp.full((spec.memory_plan_len,), c),
            replan=jnp.zeros((spec.plan_len,), jnp.int32), steps=jnp.int32(2), tokens=jnp.full((n,), c),
            attention=jnp.ones((n,), bool), plan_mask=jnp.ones((n,), bool))

    rounds = []

    def finetune_adapters(lm, params, adapters, batch, *, steps, learning_rate):
        rounds.append((np.asarray(batch.tokens[:, 0]), np.asarray(batch.weight), steps))
        return {"scale": adapters["scale"] + 1.0}, {"lora/loss": 1.0}

    monkeypatch.setattr(ex, "run_expert", run_expert)
    monkeypatch.setattr(ex, "retrospect", retrospect)
    monkeypatch.setattr(finetune, "finetune_adapters", finetune_adapters)
    monkeypatch.setattr(lora, "lora_init", lambda *a, **k: {"scale": jnp.float32(0.0)})
    config = ml_collections.ConfigDict(dict(seed=0, stage_c=dict(num_envs=4), env=dict(max_steps=5)))
    envs = types.SimpleNamespace(train=AlfworldEnv(games, render=False), espec=spec, world=world)
    sets = Games(train=games, evals={"valid_seen": games.subset([0, 1, 2, 3, 4]), "generated": games.subset([5])},
                 all=games, paths={})
    codes = {k: np.asarray(jax.vmap(code)(g.scenes.task)) for k, g in sets.evals.items()}
    want = {k: c % 2 == 0 for k, c in codes.items()}
    assert 0 < sum(int(w.sum()) for w in want.values()) < 6  # some verified, some not
    first, second = alfworld.text_expert_trials(config, envs, types.SimpleNamespace(lm=None), None, sets, trials=2,
                                                lora_steps=3)
    for k in sets.evals:
        assert not first["won"][k].any()
        np.testing.assert_array_equal(second["won"][k], want[k])
        np.testing.assert_array_equal(second["steps"][k], np.where(want[k], 3, 5))  # lost episodes count T
        assert first["failed"][k] == len(want[k]) and first["verified"][k] == int(want[k].sum())
        np.testing.assert_array_equal(first["verified_games"][k], want[k])  # per game, in the set's order
    assert first["lora"] == {"lora/loss": 1.0} and "failed" not in second
    (toks, weight, steps), = rounds
    np.testing.assert_array_equal(toks, np.concatenate([codes["valid_seen"], codes["generated"]]))
    np.testing.assert_array_equal(weight, np.concatenate([want["valid_seen"], want["generated"]]).astype(np.float32))
    assert steps == 3
    assert second["results"]["valid_seen/avg"] == pytest.approx(100 * want["valid_seen"].mean())
    with pytest.raises(ValueError, match="trials must be >= 1"):
        alfworld.text_expert_trials(config, envs, None, None, sets, trials=0)
