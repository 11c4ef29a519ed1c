"""The expert M_l as pure functions: prompts, decoding, admissible actions, retrospection, LoRA on verified replans.

Runs on a tiny symbolic text world (`_corridor.py`) so that every compiled function builds in seconds; the
tabletop and ALFWorld worlds go through the same functions (experiments/expert_table.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emac_jax import lora, optim
from emac_jax.agents import expert as ex
from emac_jax.agents import textworld as tw
from emac_jax.agents.finetune import PlanBatch, make_finetune_step, plan_logprobs
from emac_jax.agents.memory import MemoryEntries
from emac_jax.nn import DecoderLM
from emac_jax.train.pretrain_lm import expert_lm_config

from _corridor import Corridor, N, expert_plan, world as corridor_world  # noqa: I001
from _jit import run_jit  # noqa: I001

TASKS = [(0, 3, [False, True, False, True]), (4, 1, [True, False, True, True]), (2, 0, [False, False, True, True]),
         (1, 4, [True, True, False, False])]


@pytest.fixture(scope="module")
def setup():
    world = corridor_world()
    spec = ex.ExpertSpec(world.space, prompt_len=64, plan_len=40, memory_len=24, feedback_len=6, memory_plan_len=16,
                         max_candidates=8, replan_steps=8)
    cfg = expert_lm_config(world.space, "tiny", max_len=128)
    model = DecoderLM(cfg)
    params = jax.jit(model.init)(jax.random.key(0), jnp.ones((1, 8), jnp.int32))["params"]
    env = Corridor(max_steps=8)
    spec.check(model)
    return world, spec, model, params, env


@pytest.fixture(scope="module")
def starts(setup):
    _, _, _, _, env = setup
    states = [env.reset_to(r, g, d) for r, g, d in TASKS]
    return jax.tree.map(lambda *x: jnp.stack(x), *states)


def _entries(spec, world, fb_texts, plans, steps):
    c = spec.capacity
    fb = np.zeros((c, spec.feedback_len), np.int32)
    pl = np.zeros((c, spec.memory_plan_len), np.int32)
    for i, (f, p) in enumerate(zip(fb_texts, plans)):
        fb[i, : len(world.encode(f))] = world.encode(f)
        pl[i, : len(world.encode(p))] = world.encode(p)
    return MemoryEntries(fail_step=jnp.asarray(np.pad(steps, (0, c - len(steps))), jnp.int32), feedback=jnp.asarray(fb),
                         plan=jnp.asarray(pl), mask=jnp.arange(c) < len(fb_texts))


def test_prompt_layout_and_memory(setup, starts):
    world, spec, _, _, _ = setup
    obs = jax.tree.map(lambda x: x[0], starts.obs)
    toks, n = ex.expert_prompt(spec, obs, None)
    assert world.decode(np.asarray(toks)[: int(n)]) == (
        "<bos> <task> go to room 3 <mem> <obs> you are in room 0 . door 0 is closed . door 1 is open . "
        "door 2 is closed . door 3 is open . <plan>")
    mem = _entries(spec, world, ["nothing happens .", "door 0 open ."], ["step 2: open door 0", "step 1: go to room 1"],
                   [1, 0])
    sec, m = ex.memory_section(spec, mem)
    assert world.decode(np.asarray(sec)[: int(m)]) == (
        "<fail> step 2: nothing happens . <replan> step 2: open door 0 <fail> step 1: door 0 open . <replan> "
        "step 1: go to room 1")
    # a section too small for both keeps the newest entry only
    small = ex.ExpertSpec(world.space, prompt_len=64, memory_len=14, feedback_len=6, memory_plan_len=16)
    sec, m = ex.memory_section(small, mem)
    assert world.decode(np.asarray(sec)[: int(m)]) == "<fail> step 1: door 0 open . <replan> step 1: go to room 1"
    # the observation is cut so that the prompt always ends with <plan>
    tiny = ex.ExpertSpec(world.space, prompt_len=20)
    toks, n = ex.expert_prompt(tiny, obs, None)
    assert int(n) == 20 and int(toks[19]) == world.space.id("<plan>")


def test_next_action_admissible_deterministic_jit(setup, starts):
    world, spec, model, params, env = setup
    fn = lambda o, k: ex.next_action(model, params, None, spec, world, o, None, k, temperature=1.0)  # noqa: E731
    jitted = jax.jit(jax.vmap(fn))
    keys = jax.random.split(jax.random.key(3), 4)
    a1, t1 = jitted(starts.obs, keys)
    a2, _ = jitted(starts.obs, keys)
    np.testing.assert_array_equal(a1, a2)  # same seed, same actions
    rooms = np.asarray(starts.pipeline_state["room"])
    assert np.all(np.asarray(a1) != rooms)  # never the inadmissible "go to the room you are in"
    for i in range(4):  # the returned tokens are the action's text
        np.testing.assert_array_equal(t1[i], world.command_tokens[int(a1[i])])
    n_traces = 0

    def counted(o, k):
        nonlocal n_traces
        n_traces += 1
        return ex.next_action(model, params, None, spec, world, o, None, k)

    g = jax.jit(counted)
    loop = [int(g(jax.tree.map(lambda x: x[i], starts.obs), keys[i])[0]) for i in range(4)]
    assert n_traces == 1  # later calls with new values do not retrace
    greedy = jax.jit(jax.vmap(lambda o, k: ex.next_action(model, params, None, spec, world, o, None, k)))
    assert np.asarray(greedy(starts.obs, keys)[0]).tolist() == loop  # vmap == a loop of single calls



def test_history_in_prompts_run_expert_and_retrospect(setup, starts):
    """ExpertSpec.history_len > 0: the prompts show the episode's newest commands (`<hist> step 1: ...`), the same
    history whether it is kept step by step (run_expert) or read back from a trajectory (history_before)."""
    from emac_jax.agents.tokens import push_history

    world, _, model, params, env = setup
    spec = ex.ExpertSpec(world.space, prompt_len=80, plan_len=40, memory_len=24, feedback_len=6, memory_plan_len=16,
                         max_candidates=8, replan_steps=4, history_len=2)
    ct, _ = world.commands()
    obs = jax.tree.map(lambda x: x[0], starts.obs)
    text = lambda t: world.decode(np.asarray(t[0])[: int(t[1])])  # noqa: E731
    assert " <mem> <hist> <obs> you are in room 0 " in text(ex.expert_prompt(spec, obs, None, None))
    hist = (jnp.zeros((3, ct.shape[1]), jnp.int32), jnp.int32(0))
    for a in (N, N + 1, 2):  # three commands; the prompt shows the newest two, renumbered from 1
        hist = push_history(*hist, ct[a])
    cmd = lambda a: world.decode(ct[a])  # noqa: E731
    shown = text(ex.expert_prompt(spec, obs, None, hist))
    assert f" <mem> <hist> step 1: {cmd(N + 1)} step 2: {cmd(2)} <obs> " in shown, shown
    # history_before reads the same rows back from a trajectory's commands
    cmds = ct[jnp.array([N, N + 1, 2, 3])]
    rows, n = ex.history_before(cmds, 3, 2)
    assert int(n) == 2 and [world.decode(r) for r in rows] == [cmd(N + 1), cmd(2)]
    rows, n = ex.history_before(cmds, 1, 2)
    assert int(n) == 1 and world.decode(rows[0]) == cmd(N) and not np.any(rows[1])
    assert "<hist> <act> step 1:" in text(ex.replan_prompt(spec, obs, ct[N], 3, 0, None, ex.history_before(cmds, 0, 2)))
    # run_expert's step t acts on history_before(its own commands, t): one greedy action per step, same as alone
    s0 = jax.tree.map(lambda x: x[1], starts)
    T = 4
    traj = jax.jit(lambda k: ex.run_expert(model, params, None, spec, world, env.step, s0, None, k, T))(
        jax.random.key(0))
    done = ex.trajectory_commands(world, traj)
    act = jax.jit(lambda o, h: ex.next_action(model, params, None, spec, world, o, None, jax.random.key(0),
                                              history=h)[0])
    for t in range(T):
        if bool(traj.live[t]):
            st = jax.tree.map(lambda x: x[t], traj.states)
            assert int(act(st.obs, ex.history_before(done, t, 2))) == int(traj.actions[t]), t
    # retrospect's Eq. 3 row: the plan prompt after the failing step shows the commands up to and including it
    r = jax.jit(lambda: ex.retrospect(model, params, None, spec, world, env.step, traj, None, jax.random.key(1)))()
    t = int(r.fail_step)
    n = int(r.attention.sum())
    prompt = world.decode(np.asarray(r.tokens)[:n][~np.asarray(r.plan_mask)[:n]])
    shown = [world.decode(c) for c in np.asarray(done)[max(t + 1 - 2, 0): t + 1]]
    assert "<hist> " + " ".join(f"step {i + 1}: {c}" for i, c in enumerate(shown)) + " <obs>" in prompt, prompt
    with pytest.raises(ValueError, match="history_len=99"):
        ex.ExpertSpec(world.space, history_len=99)

def test_plan_sampling_is_seeded(setup, starts):
    world, spec, model, params, _ = setup
    obs = jax.tree.map(lambda x: x[1], starts.obs)
    s = jax.jit(lambda o, k: ex.plan(model, params, None, spec, o, None, k, temperature=1.0))
    k = jax.random.key(5)
    p1 = np.asarray(s(obs, k))
    np.testing.assert_array_equal(p1, s(obs, k))
    assert not np.array_equal(p1, s(obs, jax.random.key(6)))
    eos = np.flatnonzero(p1 == world.space.id("<eos>"))
    if eos.size:  # nothing but padding after the EOS
        assert np.all(p1[eos[0] + 1:] == 0)


def _rows(world, spec, env, tasks):
    """Plan rows (prompt at each state on the scripted path -> the rest of the plan), executed to verify them."""
    toks, att, lm = [], [], []
    step = jax.jit(env.step)

    @jax.jit
    def row(obs, rest):
        target, tn, _ = tw.plan_tokens(world, rest, 1, spec.plan_len)
        p, pn = ex.expert_prompt(spec, obs, None)
        return ex.make_row(p, pn, target, tn, spec.row_len)

    for room, goal, doors in tasks:
        state = jax.jit(env.reset_to)(room, goal, jnp.asarray(doors))
        acts = expert_plan(room, goal, doors)
        for i in range(len(acts)):
            rest = np.full(spec.replan_steps, -1, np.int32)
            rest[: len(acts) - i] = acts[i:]
            r = row(state.obs, rest)
            toks.append(r[0]), att.append(r[1]), lm.append(r[2])
            state = step(state, acts[i])
            assert bool(state.info["valid"])
        assert float(state.metrics["won"]) == 1.0  # verified: the plan achieves the task
    return PlanBatch(tokens=jnp.stack(toks), attention=jnp.stack(att), plan_mask=jnp.stack(lm),
                     weight=jnp.ones((len(toks),), jnp.float32))


WRONG = N + 3  # "open door 3": not next to room 0 in TASKS[0] -> nothing happens


def _replan_row(world, spec, env, s0):
    room, goal, doors = TASKS[0]
    s1 = jax.jit(env.step)(s0, WRONG)
    plan = expert_plan(room, goal, doors)
    ct, cl = world.commands()
    p, pn = ex.replan_prompt(spec, s1.obs, ct[WRONG], cl[WRONG], 0, None)
    rest = np.full(spec.replan_steps, -1, np.int32)
    rest[: len(plan)] = plan
    target, tn, _ = tw.plan_tokens(world, rest, 1, spec.plan_len)
    return s1, plan, rest, (p, pn), target, ex.make_row(p, pn, target, tn, spec.row_len)


@pytest.fixture(scope="module")
def tuned(setup, starts):
    """LoRA (rank 8, q/v) fine-tuned on verified plan rows of TASKS and one verified replan row."""
    world, spec, model, params, env = setup
    batch = _rows(world, spec, env, TASKS)
    *_, rrow = _replan_row(world, spec, env, jax.tree.map(lambda x: x[0], starts))
    train = PlanBatch(tokens=jnp.concatenate([batch.tokens, rrow[0][None]]),
                      attention=jnp.concatenate([batch.attention, rrow[1][None]]),
                      plan_mask=jnp.concatenate([batch.plan_mask, rrow[2][None]]),
                      weight=jnp.ones((batch.tokens.shape[0] + 1,), jnp.float32))
    base = lora.lora_init(jax.random.key(1), params, rank=8, alpha=16, targets=r"(q_proj|v_proj)")
    steps = 300
    tx = optim.adamw(1e-2, total_steps=steps, warmup_steps=10, weight_decay=0.0)
    step = run_jit(make_finetune_step(model, tx))  # a long loop: XLA's optimisations on
    adapters, opt = base, tx.init(base)
    for _ in range(steps):
        adapters, opt, _ = step(adapters, opt, train, params)
    return base, adapters, batch


def test_lora_on_verified_replans_raises_likelihood_and_success(setup, starts, tuned):
    world, spec, model, params, env = setup
    base, adapters, batch = tuned

    def episodes(adapters):
        run = lambda s, k: ex.run_expert(model, params, adapters, spec, world, env.step, s, None, k, 8)  # noqa
        return jax.vmap(run)(starts, jax.random.split(jax.random.key(0), 4))

    run = jax.jit(episodes)
    logp = jax.jit(lambda a: plan_logprobs(model, params, a, batch)[0])
    before, after = run(base), run(adapters)
    gain = np.asarray(logp(adapters) - logp(base))
    assert np.all(gain > 2.0), gain
    assert int(np.sum(after.success)) > int(np.sum(before.success)), (before.success, after.success)
    assert int(np.sum(after.success)) >= 3
    assert np.all(np.asarray(after.live & ~after.ok).sum(1)[np.asarray(after.success)] == 0)
    # textual noise (the robustness figure's): rate 0 is the clean run exactly; at rate 1 every observation token
    # the expert reads is random, and its episodes change
    noisy = jax.jit(lambda r: jax.vmap(lambda s, k: ex.run_expert(model, params, adapters, spec, world, env.step, s,
                                                                  None, k, 8, text_noise=r))(
        starts, jax.random.split(jax.random.key(0), 4)))
    clean, garbled = noisy(0.0), noisy(1.0)
    np.testing.assert_array_equal(clean.actions, after.actions)
    np.testing.assert_array_equal(clean.success, after.success)
    assert not np.array_equal(np.asarray(garbled.actions), np.asarray(after.actions))


def test_retrospect_finds_failure_replans_and_verifies(setup, starts, tuned):
    world, spec, model, params, env = setup
    base, adapters, _ = tuned
    s0 = jax.tree.map(lambda x: x[0], starts)
    s1, plan, rest, (p, pn), target, _ = _replan_row(world, spec, env, s0)
    assert not bool(s1.info["valid"])
    assert world.decode(np.asarray(p)[: int(pn)]).startswith(
        "<bos> <task> go to room 3 <mem> <act> step 1: open door 3 <feedback> nothing happens . you are in room 0")
    # a failed trajectory: the wrong first step, then the episode is over
    T = 3
    states = jax.tree.map(lambda a, b: jnp.stack([a, b, b, b]), s0, s1)
    traj = ex.Trajectory(states=states, actions=jnp.array([WRONG, 0, 0], jnp.int32),
                         ok=jnp.array([False, True, True]), live=jnp.array([True, False, False]),
                         success=jnp.bool_(False), matched=jnp.ones((T,), bool))
    retro_fn = jax.jit(lambda a: ex.retrospect(model, params, a, spec, world, env.step, traj, None, jax.random.key(0)))
    r = retro_fn(adapters)
    assert int(r.fail_step) == 0 and bool(r.failed)
    assert world.decode(r.feedback) == "nothing happens ."
    acts, ok, _ = tw.plan_actions(world, r.replan, spec.replan_steps)
    assert np.asarray(acts)[: len(plan)].tolist() == plan  # the replan from the failing step
    assert bool(r.verified) and int(r.steps) == len(plan)
    assert world.decode(r.plan) == world.decode(tw.plan_tokens(world, rest, 1, spec.memory_plan_len, eos=False)[0])
    # the Eq. 3 row: the plan prompt at the state after the failure -> the executed replan
    n = int(r.attention.sum())
    assert world.decode(np.asarray(r.tokens)[:n][np.asarray(r.plan_mask)[:n]]) == world.decode(target)
    # the base LM's replan does not execute: not verified, so it gets weight 0 and no memory entry
    r0 = retro_fn(base)
    assert not bool(r0.verified)
    both = jax.tree.map(lambda a, b: jnp.stack([a, b]), r, r0)
    mem = ex.push_retrospection(spec.memory(4), jnp.array([0, 1]), both)
    assert np.asarray(mem.count).tolist() == [1, 0, 0, 0]
    assert np.asarray(ex.retro_batch(both).weight).tolist() == [1, 0]
    # a won episode's replan is not executed (steps 0, never verified); vmapped beside the failed one (the
    # execution's while_loop then runs to the longer lane), the failed one gives what it gives alone
    pair = jax.tree.map(lambda a, b: jnp.stack([a, b]), traj, traj.replace(success=jnp.bool_(True)))
    rv = jax.jit(jax.vmap(lambda t: ex.retrospect(model, params, adapters, spec, world, env.step, t, None,
                                                  jax.random.key(0))))(pair)
    assert np.asarray(rv.steps).tolist() == [len(plan), 0] and np.asarray(rv.verified).tolist() == [True, False]
    assert np.array_equal(np.asarray(rv.plan[0]), np.asarray(r.plan)) and not np.asarray(rv.plan[1]).any()


def _replays_to_a_win(world, env, state, plan_tokens, n_steps):
    """Executes a memory plan's commands (`step k: ...`) from `state`: does the task succeed?"""
    acts, ok, _ = tw.plan_actions(world, plan_tokens, n_steps)
    step = jax.jit(env.step)
    for a in np.asarray(acts)[np.asarray(ok)]:
        state = step(state, int(a))
    return bool(state.metrics["won"])


def test_retrospect_closed_loop_and_sampled_replans(setup, starts, tuned):
    """ExpertSpec.replan_closed: a replan shorter than the way to the goal verifies when the expert goes on closed
    loop after it (the kept plan is every command executed); replan_samples: more tries, the greedy one first."""
    import dataclasses

    world, spec, model, params, env = setup
    base, adapters, _ = tuned
    s0 = jax.tree.map(lambda x: x[0], starts)
    s1, plan, rest, *_ = _replan_row(world, spec, env, s0)
    states = jax.tree.map(lambda a, b: jnp.stack([a, b, b, b]), s0, s1)
    traj = ex.Trajectory(states=states, actions=jnp.array([WRONG, 0, 0], jnp.int32),
                         ok=jnp.array([False, True, True]), live=jnp.array([True, False, False]),
                         success=jnp.bool_(False), matched=jnp.ones((3,), bool))
    _, cl = world.commands()
    one_step = 1 + int(cl[plan[0]])  # room for the replan's first step only (marker + command)
    open_ = dataclasses.replace(spec, plan_len=one_step)
    closed = dataclasses.replace(open_, replan_closed=True, memory_plan_len=40)  # a memory plan of every step
    retro = lambda sp, a: jax.jit(lambda: ex.retrospect(model, params, a, sp, world, env.step, traj, None,  # noqa
                                                        jax.random.key(0)))()
    r_open, r_closed = retro(open_, adapters), retro(closed, adapters)
    assert int(r_open.steps) == 1 and not bool(r_open.verified)  # 1 of the 5 commands the task needs
    assert bool(r_closed.verified) and len(plan) <= int(r_closed.steps) <= spec.replan_steps
    first = world.decode(np.asarray(r_closed.plan)).split(" step ")[0]
    assert first == "step 1: " + world.decode(world.command_tokens[plan[0]])  # the replan's own step, then on
    assert _replays_to_a_win(world, env, s1, r_closed.plan, spec.replan_steps)  # the kept plan is what ran
    # sampled tries: on the tuned expert's 4-command episodes (two of the four fail) the greedy try is the
    # one-sample result and the extra tries only add
    run = jax.jit(jax.vmap(lambda s, k: ex.run_expert(model, params, adapters, spec, world, env.step, s, None, k, 4)))
    trajs = run(starts, jax.random.split(jax.random.key(3), 4))
    assert 0 < int(np.sum(trajs.success)) < 4

    def retro_all(sp):
        f = lambda tr, k: ex.retrospect(model, params, adapters, sp, world, env.step, tr, None, k)  # noqa: E731
        return jax.jit(jax.vmap(f))(trajs, jax.random.split(jax.random.key(4), 4))

    wide = dataclasses.replace(spec, replan_closed=True, replan_samples=12, replan_temperature=1.0, memory_plan_len=40)
    r1, r12 = retro_all(dataclasses.replace(wide, replan_samples=1)), retro_all(wide)
    v1, v12 = np.asarray(r1.verified), np.asarray(r12.verified)
    assert np.all(v12 >= v1) and v12.sum() > v1.sum(), (v1, v12)
    np.testing.assert_array_equal(np.asarray(r12.replan)[v1], np.asarray(r1.replan)[v1])  # greedy kept when it wins
    for i in np.flatnonzero(v12):
        after = jax.tree.map(lambda x: x[i, int(r12.fail_step[i]) + 1], trajs.states)
        assert _replays_to_a_win(world, env, after, r12.plan[i], spec.replan_steps), i
    with pytest.raises(ValueError, match="replan_samples=0"):
        dataclasses.replace(spec, replan_samples=0)
    with pytest.raises(ValueError, match="replan_temperature=0.0"):
        dataclasses.replace(spec, replan_samples=2, replan_temperature=0.0)


def test_bad_input(setup):
    world, spec, model, params, _ = setup
    long_obs = " ".join(["door 0 is open ."] * 20)
    with pytest.raises(ValueError, match="prompt needs 109 tokens .*prompt_len=64"):
        ex.plan_text(model, params, None, spec, world, "go to room 1", long_obs)
    with pytest.raises(ValueError, match="cannot encode .*kitchen"):
        ex.plan_text(model, params, None, spec, world, "go to kitchen", "you are in room 0 .")
    with pytest.raises(ValueError, match="exceeds the LM's context"):
        ex.ExpertSpec(world.space, prompt_len=120, plan_len=40).check(model)
    bad_vocab = DecoderLM(expert_lm_config(world.space, "tiny", vocab_size=50))
    with pytest.raises(ValueError, match="vocab_size=50 differs"):
        spec.check(bad_vocab)
    text = ex.plan_text(model, params, None, spec, world, "go to room 1", "you are in room 0 . door 0 is open .")
    assert isinstance(text, str)


def test_fallback_candidates_rank_admissible_commands_by_what_the_lm_said():
    """With many admissible commands the fallback scores those most like the LM's words, not the first ids."""
    # ids: 0 look, 1-3 "go to r", 4 "take apple 1 from desk 1", 5 "take cup 1 from desk 1" (inadmissible)
    ct = jnp.array([[7, 0, 0, 0, 0, 0], [8, 9, 21, 0, 0, 0], [8, 9, 22, 0, 0, 0], [8, 9, 23, 0, 0, 0],
                    [10, 30, 1, 11, 23, 1], [10, 31, 1, 11, 23, 1]], jnp.int32)
    cl = jnp.array([1, 3, 3, 3, 6, 6], jnp.int32)
    adm = jnp.array([True, True, True, True, True, False])
    said = jnp.array([10, 30, 2, 11, 23, 2], jnp.int32)  # "take apple 2 from desk 2": no exact match
    cand = np.asarray(ex.fallback_candidates(said, jnp.int32(6), ct, cl, adm, 3))
    assert cand[0] == 4 and 5 not in cand  # the take it meant first; the inadmissible one never before the rest
    cand = np.asarray(ex.fallback_candidates(said, jnp.int32(0), ct, cl, adm, 6))
    assert cand.tolist() == [0, 1, 2, 3, 4, 5]  # nothing said: admissible by id, then the rest


def test_cycle_steps_flag_a_return_to_where_the_episode_was(setup, starts):
    """ALFWorld's failure signal (`ExpertSpec.fail_on_cycle`): every step executes, but the agent goes back and
    forth; the first step that repeats an earlier command with the same observation after it is the failing one."""
    import dataclasses

    world, spec, model, params, env = setup
    s0 = jax.tree.map(lambda x: x[1], starts)  # TASKS[1]: room 4, goal room 1
    step = jax.jit(env.step)
    acts = [3, 4, 3, 4, 3]  # go to room 3, 4, 3, 4, 3: all execute
    states = [s0]
    for a in acts:
        states.append(step(states[-1], a))
    assert all(bool(s.info["valid"]) for s in states[1:])
    traj = ex.Trajectory(states=jax.tree.map(lambda *x: jnp.stack(x), *states), actions=jnp.array(acts, jnp.int32),
                         ok=jnp.ones((5,), bool), live=jnp.array([True, True, True, True, False]),
                         success=jnp.bool_(False), matched=jnp.ones((5,), bool))
    assert np.asarray(ex.cycle_steps(traj)).tolist() == [False, False, True, True, False]  # the dead step: never
    # the same command with another observation after it is progress, not a cycle
    other = traj.replace(states=traj.states.replace(obs=traj.states.obs.replace(
        text=traj.states.obs.text.at[3, 0].set(IDX_DOT))))
    assert np.asarray(ex.cycle_steps(other)).tolist() == [False, False, False, True, False]
    retro = jax.jit(lambda sp: ex.retrospect(model, params, None, sp, world, env.step, traj, None, jax.random.key(0)),
                    static_argnums=0)
    assert int(retro(spec).fail_step) == 3  # off (the default): no failing step, so the last live one
    assert int(retro(dataclasses.replace(spec, fail_on_cycle=True)).fail_step) == 2


IDX_DOT = 1  # "." in the corridor's words
