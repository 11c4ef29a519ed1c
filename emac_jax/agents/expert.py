"""The LLM expert M_l as pure, jittable functions over a `DecoderLM` with optional LoRA adapters.

Every function is written for one environment (vmap over environments); the model, the `ExpertSpec` and the
`TextWorld` are static. The expert's spec and prompts (the paper's plan and replan formats, its memory and history
sections) are in `agents.expert_prompts` and exported here too. Functions:

    expert_prompt(spec, obs, memory_entries, history=None) -> (int32[P], int32[])
    plan(model, params, adapters, spec, obs, memory_entries, key, beam_size=1) -> int32[plan_len]
    next_action(model, params, adapters, spec, world, obs, memory_entries, key, history=None)
                                                      -> (int32[], int32[K])
    run_expert(...) -> Trajectory                     # the expert acting in its text world (lax.scan)
    retrospect(...) -> Retrospection                  # first failing step, replan, verify it by execution
    push_retrospection(memory, task_ids, retro); retro_batch(retro) -> PlanBatch   # P and Eq. 3's batch

Decisions: `next_action` decodes only the first step (K + 2 tokens), matches it exactly against the command
table, and when that text names no admissible command it takes the admissible command the LM scores highest
(`sum log p(cmd | prompt, step 1:)` plus the probability that the step ends there), over the `max_candidates`
admissible ids whose text shares the most tokens with what it said (`fallback_candidates`), so the expert's action
is always admissible. A trajectory's first failing step is the first live step whose action did not execute
(`world.ok_key`); a failed episode without one (it ran out of steps) is replanned from its last state. A replan
is executed open loop from the state after the failing step (`replan_steps` steps at most) and verified when the
task succeeds with every executed step matching a command; with `ExpertSpec.replan_closed` the expert goes on
closed loop after the replan's last admissible step, and with `replan_samples > 1` more replans are sampled and
the first that verifies is kept (Reflexion's tries, in one vmapped program).
The Eq. 3 row of a verified replan is the plan prompt at that state (state s_t and goal g) with the executed
steps, renumbered from 1, as the target; its memory entry holds the executed steps, numbered from the failing one.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from emac_jax.agents import textworld as tw
from emac_jax.agents.expert_prompts import (ExpertSpec, empty_entries, expert_prompt, history_section, make_row,
                                            memory_section, replan_prompt)
from emac_jax.agents.finetune import PlanBatch
from emac_jax.agents.memory import Memory, push
from emac_jax.agents.tokens import fallback_candidates, push_history
from emac_jax.envs.noise import replace_tokens
from emac_jax.envs.core import Observation, select
from emac_jax.lora import with_lora
from emac_jax.nn.decoder import DecoderLM
from emac_jax.nn.generate import beam_search, lm_prefill, sample

__all__ = ["ExpertSpec", "expert_prompt", "replan_prompt", "memory_section", "make_row", "plan", "next_action",
           "score_commands", "Trajectory", "run_expert", "Retrospection", "retrospect", "push_retrospection",
           "retro_batch", "empty_entries", "plan_text", "fallback_candidates", "history_section",
           "trajectory_commands", "history_before", "cycle_steps"]


# -------------------------------------------------------------------------------------------------- decoding
def _left(tokens, n):
    p = tokens.shape[0]
    return jnp.roll(tokens, p - n)[None], (jnp.arange(p) >= p - n)[None]


def _generate(model, params, adapters, spec, prompt, n, key, *, beam_size, temperature, max_new):
    tok, mask = _left(prompt, n)
    first, cache, decode_fn = lm_prefill(model, params, tok, mask, cache_len=spec.prompt_len + max_new,
                                         adapters=adapters)
    eos = spec.space.id("<eos>")
    if beam_size > 1:
        seqs, _ = beam_search(first, cache, decode_fn, beam_size=beam_size, max_new_tokens=max_new, eos_id=eos)
        return seqs[0, 0]
    out, _ = sample(first, cache, decode_fn, max_new_tokens=max_new, key=key, temperature=temperature, eos_id=eos)
    return out[0]


def plan(model: DecoderLM, params, adapters, spec: ExpertSpec, obs: Observation, memory_entries, key, *,
         beam_size: int = 1, temperature: float = 0.0, history=None):
    """int32[plan_len]: plan tokens (`step 1: ... <eos>`, 0 after the EOS), greedy, sampled or beam search."""
    prompt, n = expert_prompt(spec, obs, memory_entries, history)
    return _generate(model, params, adapters, spec, prompt, n, key, beam_size=beam_size, temperature=temperature,
                     max_new=spec.plan_len)


def score_commands(model: DecoderLM, params, adapters, spec: ExpertSpec, prompt, n, cand_tokens, cand_len):
    """float32[M]: log p(`step 1: CMD` ending there | prompt) of M candidate command texts int32[M, K]."""
    s = spec.space
    m, k = cand_tokens.shape
    tok, mask = _left(prompt, n)
    first, cache, _ = lm_prefill(model, params, tok, mask, cache_len=spec.prompt_len + k + 1, adapters=adapters)
    lp_step = jax.nn.log_softmax(first[0])[s.step(1)]
    seq = jnp.concatenate([jnp.full((m, 1), s.step(1), jnp.int32), cand_tokens], 1)  # [M, 1 + K]
    logits, _ = with_lora(model.apply)(params, adapters, seq, jnp.ones_like(seq, bool), cache=cache.repeat(m))
    logp = jax.nn.log_softmax(logits, -1)  # [M, 1 + K, V]: position j predicts token j + 1
    tok_lp = jnp.take_along_axis(logp[:, :k], cand_tokens[..., None], -1)[..., 0]
    body = jnp.sum(jnp.where(jnp.arange(k)[None] < cand_len[:, None], tok_lp, 0.0), -1)
    end = logp[jnp.arange(m), cand_len]  # [M, V], the distribution after the command's last token
    stop = jnp.logaddexp(end[:, s.step(2)], end[:, s.id("<eos>")])
    return lp_step + body + stop


def _act(model, params, adapters, spec, world, obs, memory_entries, key, commands, temperature, history=None):
    ct, cl = world.commands() if commands is None else commands
    k = ct.shape[-1]
    prompt, n = expert_prompt(spec, obs, memory_entries, history)
    gen = _generate(model, params, adapters, spec, prompt, n, key, beam_size=1, temperature=temperature,
                    max_new=k + 2)
    st, sl = tw.first_step(spec.space, gen, k)
    a, matched = tw.match_command(st, sl, ct, cl)
    adm = obs.admissible & (cl > 0)
    matched &= adm[a]
    mc = min(spec.max_candidates, ct.shape[0])
    cand = fallback_candidates(st, sl, ct, cl, adm, mc)
    scores = score_commands(model, params, adapters, spec, prompt, n, ct[cand], cl[cand])
    scores = jnp.where(adm[cand], scores, -jnp.inf)
    best = cand[jnp.argmax(scores)]
    action = jnp.where(matched, a, best).astype(jnp.int32)
    return action, ct[action], matched


def next_action(model: DecoderLM, params, adapters, spec: ExpertSpec, world: tw.TextWorld, obs: Observation,
                memory_entries, key, *, commands=None, temperature: float = 0.0, history=None):
    """(action int32[], action_tokens int32[K]): the plan's first step as an admissible action id.

    commands: (int32[A, K], int32[A]) for state-dependent tables (ALFWorld); default `world.commands()`.
    history: (int32[H, K], int32[]) the episode's commands so far (see `history_section`)."""
    action, toks, _ = _act(model, params, adapters, spec, world, obs, memory_entries, key, commands, temperature,
                           history)
    return action, toks


# ------------------------------------------------------------------------------------------ acting, retrospect
@struct.dataclass
class Trajectory:
    """One episode of T steps. states: the env `State`s s_0..s_T ([T + 1] leading axis; frozen once done);
    actions: int32[T]; ok: bool[T] (the action executed, `world.ok_key`); live: bool[T] (taken before the episode
    ended); success: bool[]; matched: bool[T] (the expert's plan step named an admissible command exactly)."""

    states: object
    actions: jax.Array
    ok: jax.Array
    live: jax.Array
    success: jax.Array
    matched: jax.Array


def run_expert(model: DecoderLM, params, adapters, spec: ExpertSpec, world: tw.TextWorld, env_step: Callable,
               state0, memory_entries, key, num_steps: int, *, commands_fn: Callable | None = None,
               temperature: float = 0.0, text_noise=None) -> Trajectory:
    """The expert acting closed loop (replanning every step) for `num_steps` steps from `state0` (lax.scan); its
    prompts show the commands it has taken (`spec.history_len` of them).

    text_noise: None, or a rate (float or traced float32[]): the expert reads each observation with every token
    replaced by a random one w.p. the rate (the robustness figure's textual noise; `envs.alfworld.noise`); the
    recorded states stay clean."""
    def body(carry, step_key):
        state, won, hist = carry
        cmds = None if commands_fn is None else commands_fn(state)
        obs = state.obs
        if text_noise is not None:  # its own stream: the expert's decoding keys unchanged
            obs = obs.replace(text=replace_tokens(jax.random.fold_in(step_key, 5), obs.text, obs.text_len,
                                                  text_noise, spec.space.env_vocab))
        a, toks, matched = _act(model, params, adapters, spec, world, obs, memory_entries, step_key, cmds,
                                temperature, hist)
        nxt = env_step(state, a)
        live = (state.done == 0) & ~won
        won = won | (live & nxt.metrics[world.success_key].astype(bool))
        ok = nxt.info[world.ok_key].astype(bool)
        state = select(live, nxt, state)
        hist = select(live, push_history(*hist, toks), hist)
        return (state, won, hist), (state, a, ok, live, matched)

    hist0 = (jnp.zeros((spec.history_len, world.max_command_len), jnp.int32), jnp.int32(0))
    (_, won, _), (states, acts, ok, live, matched) = jax.lax.scan(
        body, (state0, jnp.bool_(False), hist0), jax.random.split(key, num_steps))
    states = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), state0, states)
    return Trajectory(states=states, actions=acts, ok=ok, live=live, success=won, matched=matched)


@struct.dataclass
class Retrospection:
    """A failed episode's retrospective feedback (one environment).

    Attributes:
      failed: bool[], the episode failed (so a replan was made). verified: bool[], the replan succeeded when executed.
      fail_step: int32[] (0-based). feedback: int32[Lf], the environment's feedback line at the failing step.
      plan: int32[Lp], the executed replan (`step k: ...`, numbered from the failing step) for the memory.
      replan: int32[plan_len], the LM's raw replan. steps: int32[], replan steps executed.
      tokens, attention, plan_mask: int32/bool[prompt_len + plan_len], the Eq. 3 row (plan prompt at the failing
      state -> the executed replan numbered from 1).
    """

    failed: jax.Array
    verified: jax.Array
    fail_step: jax.Array
    feedback: jax.Array
    plan: jax.Array
    replan: jax.Array
    steps: jax.Array
    tokens: jax.Array
    attention: jax.Array
    plan_mask: jax.Array


def trajectory_commands(world: tw.TextWorld, traj: Trajectory, commands_fn: Callable | None = None):
    """int32[T, K]: the text of each step's command of a trajectory, each in its own state's table."""
    if commands_fn is None:
        return world.commands()[0][traj.actions]
    states = jax.tree.map(lambda x: x[:-1], traj.states)
    return jax.vmap(lambda st, a: commands_fn(st)[0][a])(states, traj.actions)


def history_before(commands, t, history_len: int):
    """(int32[history_len, K], int32[]): a history (as `push_history` keeps it) of the last `history_len` of the
    commands int32[T, K] before step t (0-based), oldest first."""
    t_max = commands.shape[0]
    first = jnp.maximum(t - history_len, 0)
    idx = first + jnp.arange(history_len)
    n = jnp.minimum(t, history_len).astype(jnp.int32)
    rows = jnp.where((jnp.arange(history_len) < n)[:, None], commands[jnp.clip(idx, 0, t_max - 1)], 0)
    return rows, n


def retrospect(model: DecoderLM, params, adapters, spec: ExpertSpec, world: tw.TextWorld, env_step: Callable,
               traj: Trajectory, memory_entries, key, *, commands_fn: Callable | None = None,
               beam_size: int = 1) -> Retrospection:
    """Finds the first failing step of `traj`, replans from there with the environment's feedback in the prompt,
    executes the replan from the state after the failing step (`env_step`, `_execute`) and verifies it
    (`spec.replan_closed`, `spec.replan_samples`: how, and how many tries). A won episode's replan is not executed
    (its retrospection is never verified: steps 0, no executed commands)."""
    t_max = traj.actions.shape[0]
    bad = traj.live & ~traj.ok
    if spec.fail_on_cycle:
        bad = bad | cycle_steps(traj)
    n_live = jnp.sum(traj.live).astype(jnp.int32)
    t = jnp.where(jnp.any(bad), jnp.argmax(bad), jnp.maximum(n_live - 1, 0)).astype(jnp.int32)
    at = lambda i: jax.tree.map(lambda x: x[i], traj.states)  # noqa: E731
    s_before, s_after = at(t), at(jnp.minimum(t + 1, t_max))
    ct, cl = world.commands() if commands_fn is None else commands_fn(s_before)
    a = traj.actions[t]
    k = ct.shape[-1]
    if spec.history_len:  # the commands before step i, read back from the trajectory
        done = trajectory_commands(world, traj, commands_fn)
        before = lambda i: history_before(done, i, spec.history_len)  # noqa: E731
        hist_after = before(t + 1)
    else:
        before = lambda i: None  # noqa: E731
        hist_after = (jnp.zeros((0, k), jnp.int32), jnp.int32(0))
    prompt, n = replan_prompt(spec, s_after.obs, ct[a], cl[a], t, memory_entries, before(t))

    def attempt(key, temperature: float, beam: int):
        replan = _generate(model, params, adapters, spec, prompt, n, key, beam_size=beam, temperature=temperature,
                           max_new=spec.plan_len)
        return (replan,) + _execute(model, params, adapters, spec, world, env_step, s_after, replan, k, hist_after,
                                    memory_entries, jax.random.fold_in(key, 1), temperature, commands_fn,
                                    going=~traj.success)

    replan, won, used, rows, lens = attempt(key, 0.0, beam_size)
    if spec.replan_samples > 1:  # more tries, sampled; the first that verifies is kept (else the greedy one)
        keys = jax.random.split(jax.random.fold_in(key, 2), spec.replan_samples - 1)
        more = jax.vmap(lambda kk: attempt(kk, float(spec.replan_temperature), 1))(keys)
        every = jax.tree.map(lambda x, y: jnp.concatenate([x[None], y]), (replan, won, used, rows, lens), more)
        pick = jnp.argmax(every[1])
        replan, won, used, rows, lens = jax.tree.map(lambda x: x[pick], every)
    failed = ~traj.success
    verified = failed & won
    feedback = tw.feedback_tokens(world, s_after.obs.text, s_after.obs.text_len, spec.feedback_len)
    mem_plan, _, _ = tw.rows_plan_tokens(world, rows, lens, t + 1, spec.memory_plan_len, eos=False)
    target, tn, _ = tw.rows_plan_tokens(world, rows, lens, 1, spec.plan_len)
    p_toks, p_n = expert_prompt(spec, s_after.obs, memory_entries, before(t + 1))
    toks, att, lm = make_row(p_toks, p_n, target, tn, spec.row_len)
    return Retrospection(failed=failed, verified=verified, fail_step=t, feedback=feedback, plan=mem_plan,
                         replan=replan, steps=used, tokens=toks, attention=att, plan_mask=lm)


def _execute(model, params, adapters, spec: ExpertSpec, world: tw.TextWorld, env_step, state0, replan, k: int,
             hist0, memory_entries, key, temperature: float, commands_fn, going=True):
    """Executes a replan from `state0` for `spec.replan_steps` steps at most (see `ExpertSpec.replan_closed`); with
    `going` False nothing runs. Returns (won bool[], steps executed int32[], the executed commands' texts
    int32[S, K] and lengths int32[S], 0 after the last).

    A `lax.while_loop` that ends once the replan has ended (won, or off its plan): vmapped over a batch's scenes it
    stops with the batch's longest execution, not after `replan_steps` environment steps for every scene (the
    tabletop's env step, physics, is most of a retrospection's time)."""
    S = spec.replan_steps
    seg_t, seg_n, present = tw.segments(spec.space, replan, S, k)

    def body(carry):
        i, state, won, on_plan, going, hist, rows, lens, used = carry
        ct_i, cl_i = world.commands() if commands_fn is None else commands_fn(state)
        act, ok = tw.match_command(seg_t[i], seg_n[i], ct_i, cl_i)
        if spec.replan_closed:  # the replan's steps while admissible, then the expert closed loop
            on_plan = on_plan & present[i] & ok & state.obs.admissible[act]
            a_c, _, _ = _act(model, params, adapters, spec, world, state.obs, memory_entries,
                             jax.random.fold_in(key, i), (ct_i, cl_i), temperature, hist)
            act = jnp.where(on_plan, act, a_c)
            go = going & ~won
        else:  # the replan's own steps only; one that names no command ends the execution
            on_plan = on_plan & present[i] & ok
            go = going & ~won & on_plan
        nxt = env_step(state, act)
        state = select(go, nxt, state)
        won = won | (go & nxt.metrics[world.success_key].astype(bool))
        rows = rows.at[i].set(jnp.where(go, ct_i[act], 0))
        lens = lens.at[i].set(jnp.where(go, cl_i[act], 0).astype(jnp.int32))
        if spec.replan_closed:  # only the closed-loop prompts read the history
            hist = select(go, push_history(*hist, ct_i[act]), hist)
        return i + 1, state, won, on_plan, go, hist, rows, lens, used + go.astype(jnp.int32)

    def cond(carry):
        i, _, won, _, going = carry[:5]
        return (i < S) & going & ~won

    init = (jnp.int32(0), state0, jnp.bool_(False), jnp.bool_(True), jnp.asarray(going, bool), hist0,
            jnp.zeros((S, k), jnp.int32), jnp.zeros((S,), jnp.int32), jnp.int32(0))
    _, _, won, _, _, _, rows, lens, used = jax.lax.while_loop(cond, body, init)
    return won, used, rows, lens


def cycle_steps(traj: Trajectory) -> jax.Array:
    """bool[T]: live steps that repeat an earlier live step's command with the same observation after it (the
    episode is back where it was; `ExpertSpec.fail_on_cycle`)."""
    obs = traj.states.obs
    text, n = obs.text[1:], obs.text_len[1:]  # what each step's command led to
    same_obs = jnp.all(text[:, None] == text[None, :], axis=-1) & (n[:, None] == n[None, :])
    same = same_obs & (traj.actions[:, None] == traj.actions[None, :]) & traj.live[None, :] & traj.live[:, None]
    t = traj.actions.shape[0]
    earlier = jnp.arange(t)[None, :] < jnp.arange(t)[:, None]  # [t, s]: s < t
    return jnp.any(same & earlier, axis=1)


def push_retrospection(memory: Memory, task_ids, retro: Retrospection) -> Memory:
    """Pushes the verified replans of a batch (retro fields [B, ...]; task_ids int32[B]) into memory P."""
    return push(memory, task_ids, retro.fail_step, retro.feedback, retro.plan, retro.verified)


def retro_batch(retro: Retrospection) -> PlanBatch:
    """The Eq. 3 batch of a batch of retrospections: verified rows weigh 1, the others 0."""
    return PlanBatch(tokens=retro.tokens, attention=retro.attention, plan_mask=retro.plan_mask,
                     weight=retro.verified.astype(jnp.float32))


# -------------------------------------------------------------------------------------------------- host API
def plan_text(model: DecoderLM, params, adapters, spec: ExpertSpec, world: tw.TextWorld, task: str,
              observation: str, *, key=None, beam_size: int = 1) -> str:
    """Host: the expert's plan for a task and a text observation (at an episode's start: no memory, no history),
    as text. Raises a ValueError on a word outside the environment's vocabulary, or a prompt longer than
    `spec.prompt_len`."""
    spec.check(model)
    task_t, obs_t = world._encode_env(task), world._encode_env(observation)
    specials = 5 + int(spec.history_len > 0)  # <bos> <task> <mem> [<hist>] <obs> <plan>
    need = len(task_t) + len(obs_t) + specials
    if need > spec.prompt_len:
        raise ValueError(f"plan_text: the prompt needs {need} tokens (task {len(task_t)}, observation "
                         f"{len(obs_t)}, {specials} specials) but ExpertSpec.prompt_len={spec.prompt_len}; shorten the "
                         "observation or raise prompt_len (and the LM's max_len).")
    pad = lambda x: np.pad(x, (0, spec.prompt_len - len(x)))  # noqa: E731
    obs = Observation(image=jnp.zeros((1, 1, 3), jnp.uint8), text=jnp.asarray(pad(obs_t)),
                      text_len=jnp.int32(len(obs_t)), task=jnp.asarray(pad(task_t)), task_len=jnp.int32(len(task_t)),
                      admissible=jnp.zeros((1,), bool))
    fn = _PLAN_JIT.setdefault((id(model), spec, beam_size), jax.jit(
        lambda p, a, o, k: plan(model, p, a, spec, o, None, k, beam_size=beam_size)))
    out = fn(params, adapters, obs, jax.random.key(0) if key is None else key)
    return world.decode(np.asarray(out))


_PLAN_JIT: dict = {}
