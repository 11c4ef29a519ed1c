"""Stage A's text corpus on ALFWorld, generated in JAX from the twin's searching expert, deterministic by seed.

Rows as `agents.corpus`' (a `Corpus`: the expert's plan and replan prompts, `expert_prompts.expert_prompt` /
`replan_prompt`, followed by the plan, the loss mask on the plan only; agent rows with `agent_spec`).

ALFWorld (`alfworld_corpus`, on the twin's real or generated games): vmapped episodes of the partially observable
searching expert (`envs.alfworld.expert.searching_policy`: it must go to, open and look into receptacles to find the
object, so its plans search), with probability `epsilon` a random admissible command instead. The label at every
visited state is the searching expert's plan from there (its knowledge so far included), rolled forward in the twin
until the game is won or `plan_steps` commands, each command spelled with the command table of the state it is
taken in. Failure rows: at every state one inadmissible command (the twin answers `Nothing happens.`, the state is
unchanged) followed by the replan. With `spec.history_len > 0` every prompt shows the episode's commands so far
(`expert.history_section`), as the expert reads them when it acts (`expert.run_expert`).

    corpus = alfworld_corpus(env, world, spec, jax.random.key(0), num_envs=32, num_steps=24)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from emac_jax.agents import textworld as tw
from emac_jax.agents.corpus import AGENT_KIND, agent_row, check_agent_spec, finish_corpus
from emac_jax.agents.expert_prompts import ExpertSpec, expert_prompt, make_row, replan_prompt
from emac_jax.agents.memory import MemoryEntries
from emac_jax.agents.tokens import push_history

__all__ = ["alfworld_corpus", "alfworld_plan"]

_JIT: dict = {}


def alfworld_plan(env, world: tw.TextWorld, state, carry, num_steps: int):
    """Jittable, one game: the searching expert's next `num_steps` commands from `state` (its `SearchCarry` so far),
    rolled forward in the twin `env` (an `AlfworldEnv`; `render=False` saves the pixels) until won. Returns
    (command tokens int32[S, K], lengths int32[S], action ids int32[S]; -1 after the game is won), each command
    spelled with the command table of the state it is taken in."""
    from emac_jax.envs.alfworld.expert import searching_policy

    def body(c, _):
        st, car = c
        ps = st.pipeline_state
        car, a = searching_policy(car, ps.scene, ps.game, env.layout)
        ct, cl = tw.alfworld_command_tokens(world, ps.scene, ps.game, env.layout)
        live = ~ps.game.won
        nxt = env.step(st, a)
        nxt = jax.tree.map(lambda x, y: jnp.where(live, x, y), nxt, st)
        return (nxt, car), (ct[a], jnp.where(live, cl[a], 0), jnp.where(live, a, -1))

    _, (toks, lens, acts) = jax.lax.scan(body, (state, carry), None, length=num_steps)
    return toks, lens, acts


def _alf_episode(env, world: tw.TextWorld, spec: ExpertSpec, key, num_steps: int, epsilon: float,
                 memory_prob: float, plan_steps: int, agent_spec=None, agent_label: str = "privileged"):
    from emac_jax.envs.alfworld.expert import init_search, privileged_policy, searching_policy

    L = spec.row_len
    layout = env.layout

    def commands(state):
        ps = state.pipeline_state
        return tw.alfworld_command_tokens(world, ps.scene, ps.game, layout)

    def impossible(k, state, cl):
        """A random inadmissible command that names something (cl: the state's command lengths), and the
        observation the twin returns."""
        bad = ~state.obs.admissible & (cl > 0)
        a = jax.random.categorical(k, jnp.where(bad, 0.0, -jnp.inf)).astype(jnp.int32)
        return a, env.step(state, a).obs, jnp.any(bad)

    k_reset, k_run = jax.random.split(key)
    s0 = env.reset(k_reset)
    c0 = init_search(s0.pipeline_state.scene)
    c = spec.capacity
    # the memory entry later rows may show: step 0's inadmissible command and the plan from s0 (set at t = 0)
    entries0 = MemoryEntries(fail_step=jnp.zeros((c,), jnp.int32),
                             feedback=jnp.zeros((c, spec.feedback_len), jnp.int32),
                             plan=jnp.zeros((c, spec.memory_plan_len), jnp.int32), mask=jnp.arange(c) == 0)

    def body(carry, xs):
        state, search, entries, hist, ahist = carry
        t, k = xs
        ks = jax.random.split(k, 4)
        live = state.done == 0
        use_mem = (t > 0) & (jax.random.uniform(ks[0]) < memory_prob)
        mem = jax.tree.map(lambda m: jnp.where(use_mem, m, jnp.zeros_like(m)), entries)
        toks, lens, _ = alfworld_plan(env, world, state, search, plan_steps)
        target, tn, kept = tw.rows_plan_tokens(world, toks, lens, 1, spec.plan_len)
        p, pn = expert_prompt(spec, state.obs, mem, hist)
        plan_r = make_row(p, pn, target, tn, L)
        # an inadmissible command: the twin says "Nothing happens.", the state (and so the plan) is unchanged
        ct, cl = commands(state)
        a_bad, obs_bad, any_bad = impossible(ks[1], state, cl)
        target_r, tn_r, kept_r = tw.rows_plan_tokens(world, toks, lens, t + 1, spec.plan_len)
        p, pn = replan_prompt(spec, obs_bad, ct[a_bad], cl[a_bad], t, None, hist)
        replan_r = make_row(p, pn, target_r, tn_r, L)
        first = entries.replace(
            feedback=entries.feedback.at[0].set(tw.feedback_tokens(world, obs_bad.text, obs_bad.text_len,
                                                                   spec.feedback_len)),
            plan=entries.plan.at[0].set(tw.rows_plan_tokens(world, toks, lens, 1, spec.memory_plan_len, eos=False)[0]))
        entries = jax.tree.map(lambda a, b: jnp.where(t == 0, a, b), first, entries)
        # act: the searching expert, or with probability epsilon a random admissible command
        ps = state.pipeline_state
        search, e_act = searching_policy(search, ps.scene, ps.game, layout)
        ok = state.obs.admissible & (cl > 0)
        rand = jax.random.categorical(ks[2], jnp.where(ok, 0.0, -jnp.inf)).astype(jnp.int32)
        act = jnp.where((jax.random.uniform(ks[3]) < epsilon) & jnp.any(ok), rand, e_act)
        nxt = env.step(state, act)
        rows, valid, kinds = [plan_r, replan_r], [live & (kept > 0), live & any_bad & (kept_r > 0)], [
            jnp.where(use_mem, 1, 0), jnp.int32(2)]
        if agent_spec is not None:  # the VLM's format: task + own history -> the expert's next command
            a_star = privileged_policy(ps.scene, ps.game, layout) if agent_label == "privileged" else e_act
            rows.append(agent_row(agent_spec, state.obs, *ahist, ct[a_star], cl[a_star], L))
            valid.append(live & (cl[a_star] > 0)), kinds.append(jnp.int32(AGENT_KIND))
        state, hist, ahist = jax.tree.map(lambda a, b: jnp.where(live, a, b),
                                          (nxt, push_history(*hist, ct[act]), push_history(*ahist, ct[act])),
                                          (state, hist, ahist))
        rows = jax.tree.map(lambda *x: jnp.stack(x), *rows)
        return (state, search, entries, hist, ahist), (rows, jnp.stack(valid), jnp.stack(kinds), state.done > 0)

    hist0 = (jnp.zeros((spec.history_len, world.max_command_len), jnp.int32), jnp.int32(0))
    h = 0 if agent_spec is None else agent_spec.history_len
    ahist0 = (jnp.zeros((h, world.max_command_len), jnp.int32), jnp.int32(0))
    _, (rows, ok, kinds, won) = jax.lax.scan(body, (s0, c0, entries0, hist0, ahist0),
                                             (jnp.arange(num_steps), jax.random.split(k_run, num_steps)))
    return rows, ok, kinds, (won[-1], s0.info["game"])


def alfworld_corpus(env, world: tw.TextWorld, spec: ExpertSpec, key, *, num_envs: int = 32, num_steps: int = 24,
                    epsilon: float = 0.2, memory_prob: float = 0.3, plan_steps: int = 12,
                    agent_spec=None, agent_label: str = "privileged", return_stats: bool = False):
    """A corpus from `num_envs` vmapped episodes of `num_steps` commands in the ALFWorld twin `env` (an
    `AlfworldEnv`; each episode a random game of its set; see the module docstring). Rows per visited live state:
    one plan row, one inadmissible-command replan and, with `agent_spec` (the VLM agent's `PolicySpec`), one
    agent row, labelled with the privileged expert's next command (`agent_label="privileged"`, stage C's label) or
    the searching expert's (`"searching"`, the plan rows' first command). Deterministic in `key`. With
    `return_stats`, returns
    `(corpus, stats)`: `stats["episodes_won"]`, the fraction of episodes the (epsilon-perturbed) expert won;
    `stats["games"]`, each episode's game (its index in `env.games`)."""
    from emac_jax.envs.alfworld import AlfworldEnv

    if not isinstance(env, AlfworldEnv):
        raise ValueError("alfworld_corpus: `env` is not an ALFWorld twin (AlfworldEnv(load_games(paths))); for the "
                         "tabletop domains use skill_corpus.")
    if world.templates is None:
        raise ValueError("alfworld_corpus: `world` has no ALFWorld command templates; build it with "
                         "TextWorld.for_alfworld(games) of the same games.")
    check_agent_spec("alfworld_corpus", agent_spec, spec, world.max_command_len)
    if agent_label not in ("privileged", "searching"):
        raise ValueError(f"alfworld_corpus: agent_label must be 'privileged' or 'searching' (got {agent_label!r}).")
    text_only = AlfworldEnv(env.games, render=False)  # the corpus needs no pixels
    ck = (id(env.games), world, spec, num_steps, epsilon, memory_prob, plan_steps, agent_spec, agent_label)
    fn = _JIT.get(ck)
    if fn is None:
        fn = _JIT[ck] = jax.jit(jax.vmap(lambda k: _alf_episode(text_only, world, spec, k, num_steps, epsilon,
                                                                memory_prob, plan_steps, agent_spec,
                                                                agent_label)))
    rows, ok, kinds, (won, game) = fn(jax.random.split(key, num_envs))
    corpus = finish_corpus(rows, ok, kinds)
    if return_stats:
        return corpus, {"episodes_won": float(np.mean(np.asarray(won))), "games": np.asarray(game).tolist()}
    return corpus
