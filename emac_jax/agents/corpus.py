"""Text corpora for the expert's prior (stage A), generated in JAX from the scripted experts, deterministic by seed.

Every row is a prompt in the expert's plan format (`expert_prompts.expert_prompt`) followed by the plan of the
remaining actions, `step 1: CMD step 2: CMD ... <eos>`, with the loss mask on the plan only; failure rows use the
replanning prompt (`expert_prompts.replan_prompt`: the failed step, the environment's feedback, `<no> <replan>`) and
the replan `step k: ...` from the failing step. Some plan rows carry a memory entry from earlier in their episode,
so the LM learns to read memory P.

    corpus = tamp_corpus(senv, world, spec, jax.random.key(0), num_envs=32, num_steps=6)
    batch = corpus.batch(np.arange(16))            # an agents.finetune.PlanBatch

TAMP (`tamp_corpus`, or `skill_corpus` for any domain in `CORPUS_DOMAINS`): vmapped physics rollouts of
`envs.tabletop.experts.expert_action` in which, with probability `epsilon`, a random admissible skill is taken instead
(so states off the expert's path appear, and the prior is good but imperfect); at every visited state the label is
the expert's plan from that state for the episode's task and for `extra_tasks` other tasks valid in the scene. The
plan is the privileged expert's decision rule rolled forward on the symbolic relations read from physics
(`tamp_plan`; its first step equals `expert_action`). Failure rows: skills that failed physically in the rollouts,
and, at every state, one impossible skill (the environment answers `nothing happens .`, the state is unchanged)
followed by the replan. Manipulation (`skill_corpus` of a "manipulation" env): the same rollouts; a task is one RT-1
skill, so its plan is that skill (`manipulation_plan`). Pushing (`skill_corpus` of a "push" env, the paper's three
long-horizon tasks): the pushing expert's rule rolled forward on block positions, each push taken to reach its aim
(`push_plan`; its first step equals `expert_action`).

ALFWorld's corpus (`agents.alfworld_corpus`) is built of the same rows and returns a `Corpus` too.

Agent rows (`agent_spec`, the VLM agent's `policy.PolicySpec`; both domains): at every visited live state, the
agent's own prompt, `<bos> <task> x <hist> step 1: a ... <act>`, with the episode's last commands as its history,
followed by the privileged expert's next command and `<eos>` (stage C's behaviour-cloning sequence,
`policy.bc_example`; no observation: inside the VLM the visual tokens supply it). The VLM's LM is stage A's, frozen;
without these rows it has only read the plan format and answers `<act>` with plan fragments (`the white block
step 3:`), which no projection trained for 100 steps turns into commands: measured in `experiments/results/
rt1_tamp.md`, Run 8. Without an observation the LM acts from the task alone (it picks the task's block even when it
is covered: Run 19); `scene_prefix=True` (TAMP) puts the scene code (`envs.tabletop.text.scene_code`) first in each
agent row, where the VLM has its visual tokens, and `vqa_rows` adds embodied-VQA questions answered after it (Run 20).
"""

from __future__ import annotations

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from emac_jax.agents import textworld as tw
from emac_jax.agents.expert_prompts import ExpertSpec, expert_prompt, make_row, replan_prompt
from emac_jax.agents.finetune import PlanBatch
from emac_jax.agents.memory import MemoryEntries
from emac_jax.agents.tokens import push_history
from emac_jax.envs.core import select

__all__ = ["Corpus", "KINDS", "AGENT_KIND", "tamp_plan", "push_plan", "manipulation_plan", "skill_corpus",
           "tamp_corpus", "CORPUS_DOMAINS", "finish_corpus", "agent_row", "check_agent_spec", "VQA_KIND", "VLM_KINDS"]


KINDS = ("plan", "plan with memory", "replan", "agent action", "vqa answer")  # Corpus.kind's values, by index
AGENT_KIND = KINDS.index("agent action")  # the VLM agent's rows (`agent_spec`), not the expert's prompt format
VQA_KIND = KINDS.index("vqa answer")  # embodied-VQA answers read from the scene code (`vqa_rows`)
VLM_KINDS = (AGENT_KIND, VQA_KIND)  # the rows in the VLM's formats (the expert's own LM may leave them out)
_FIELDS = ("tokens", "attention", "loss_mask", "kind")  # a Corpus's arrays, one row each


@struct.dataclass
class Corpus:
    """N rows: tokens int32[N, T] (unshifted, right-padded), attention bool[N, T], loss_mask bool[N, T] (the plan
    tokens), kind int32[N] (`KINDS`: 0 plan, 1 plan with memory, 2 replan, 3 agent action, 4 vqa answer)."""

    tokens: jax.Array
    attention: jax.Array
    loss_mask: jax.Array
    kind: jax.Array

    def __len__(self) -> int:
        return int(self.tokens.shape[0])

    def batch(self, idx) -> PlanBatch:
        """The rows `idx` (int[B]) as a `PlanBatch` (weight 1)."""
        idx = jnp.asarray(idx)
        return PlanBatch(tokens=self.tokens[idx], attention=self.attention[idx], plan_mask=self.loss_mask[idx],
                         weight=jnp.ones(idx.shape, jnp.float32))

    def select(self, keep) -> "Corpus":
        """Host: the rows where `keep` (bool[N]) is True, in order (e.g. `corpus.kind != AGENT_KIND`)."""
        keep = np.asarray(keep, bool)
        if keep.shape != (len(self),):
            raise ValueError(f"Corpus.select: keep has shape {keep.shape}; expected ({len(self)},), one per row.")
        return Corpus(**{k: np.asarray(getattr(self, k))[keep] for k in _FIELDS})

    def save(self, path) -> None:
        np.savez_compressed(path, **{k: np.asarray(getattr(self, k)) for k in _FIELDS})

    @staticmethod
    def load(path) -> "Corpus":
        with np.load(pathlib.Path(path)) as z:
            return Corpus(**{k: z[k] for k in _FIELDS})

    @staticmethod
    def concat(corpora) -> "Corpus":
        t = max(c.tokens.shape[1] for c in corpora)
        pad = lambda x: np.pad(np.asarray(x), ((0, 0), (0, t - x.shape[1])))  # noqa: E731
        return Corpus(tokens=np.concatenate([pad(c.tokens) for c in corpora]),
                      attention=np.concatenate([pad(c.attention) for c in corpora]),
                      loss_mask=np.concatenate([pad(c.loss_mask) for c in corpora]),
                      kind=np.concatenate([np.asarray(c.kind) for c in corpora]))


def finish_corpus(rows, valid, kind, multiple: int = 16) -> Corpus:
    """Host: the `Corpus` of rows = (tokens int32[..., T], attention bool[..., T], loss_mask bool[..., T]) with
    valid bool[...] and kind int32[...]: keeps the valid rows (in order) and trims padding columns to a multiple of
    `multiple`."""
    toks, att, lm = (np.asarray(x).reshape(-1, np.shape(x)[-1]) for x in rows)
    keep = np.asarray(valid).reshape(-1)
    kind = np.asarray(kind).reshape(-1)[keep]
    toks, att, lm = toks[keep], att[keep], lm[keep]
    used = int(att.sum(1).max()) if len(toks) else 1
    t = min(toks.shape[1], -(-used // multiple) * multiple)
    return Corpus(tokens=toks[:, :t], attention=att[:, :t], loss_mask=lm[:, :t], kind=kind.astype(np.int32))


def agent_row(agent_spec, obs, hist, hlen, action_tokens, action_len, length: int, prefix=None):
    """The VLM agent's behaviour-cloning sequence (`policy.bc_example`: task, own history, `<act>` -> the expert's
    action + `<eos>`), as a corpus row of `length`. Its observation: none (`prefix=None`: the LM learns the marginal
    over scenes), or the scene code `prefix` int32[Q] read first, where the VLM has its Q visual tokens."""
    from emac_jax.agents.policy import bc_example

    ex_ = bc_example(agent_spec, obs, hist, hlen, action_tokens, action_len)
    return prefixed_row(prefix, ex_.tokens, ex_.attention, ex_.response, length)


def prefixed_row(prefix, tokens, attention, loss_mask, length: int):
    """A sequence `(tokens, attention, loss_mask)` as a corpus row of `length`, after `prefix` int32[Q] (attended,
    not scored; None: no prefix), right-padded."""
    if prefix is not None:
        q = prefix.shape[0]
        tokens = jnp.concatenate([prefix.astype(tokens.dtype), tokens])
        attention = jnp.concatenate([jnp.ones((q,), bool), attention])
        loss_mask = jnp.concatenate([jnp.zeros((q,), bool), loss_mask])
    pad = lambda x: jnp.pad(x, (0, length - x.shape[0]))  # noqa: E731
    return pad(tokens), pad(attention), pad(loss_mask)


def check_agent_spec(fn: str, agent_spec, spec: ExpertSpec, k: int, prefix_len: int = 0) -> None:
    """Raises a ValueError (naming `fn`) when the agent's rows (`agent_spec`, or None for none) do not fit: its
    action width must be the world's command width `k`, its sequences (after a prefix of `prefix_len`) at most
    `spec.row_len`."""
    if agent_spec is None:
        return
    if agent_spec.action_len != k:
        raise ValueError(f"{fn}: agent_spec.action_len={agent_spec.action_len} but the world's commands are {k} "
                         "tokens wide; build it with PolicySpec.for_env(env, world.space).")
    if agent_spec.seq_len + prefix_len > spec.row_len:
        raise ValueError(f"{fn}: the agent's rows ({agent_spec.seq_len} tokens: agent_spec.seq_len, after a "
                         f"{prefix_len}-token scene code) do not fit the corpus rows ({spec.row_len}: spec.row_len); "
                         "shorten the agent's history_len.")


# ---------------------------------------------------------------------------------------------------- TAMP
def tamp_plan(senv, lut, data, row, num_steps: int, start=None):
    """int32[S]: the privileged TAMP expert's plan from `data` for task row (family, x, y) (-1 after the task is
    achieved), by its decision rule (`experts._tamp`) applied to symbolic relations read from physics: pick a
    clears the hand and a's top, place a on b / on the table releases it. (`start` is unused: TAMP tasks do not
    depend on the episode's start.)"""
    from emac_jax.envs.tabletop import physics, skills

    del start

    info = senv.info
    K = skills.K
    n = info.num_objects
    fam, x, y = row[0], row[1], row[2]
    held0 = physics.held_object(data, info)
    on0 = physics.on_top(data, info)
    on0 = jnp.where((jnp.arange(n) == held0)[:, None], False, on0)
    region = jnp.where(physics.object_pos(data, info)[x, 0] > 0, 0, 2)
    table = jnp.asarray(senv.dictionary.table)

    def achieved(held, on):
        return jnp.where(fam == 0, held == x, on[x, y] & (held != x))

    def body(carry, _):
        held, on, done = carry
        done = done | achieved(held, on)
        has_above = jnp.any(on, 0)
        above = jnp.where(has_above, jnp.argmax(on, 0), -1)
        top = jnp.arange(n)
        for _ in range(n):
            top = jnp.where(above[top] >= 0, above[top], top)
        clear = ~has_above
        h = jnp.maximum(held, 0)
        put_down = lut[K["place_table"], h, region]
        pick_top_x, pick_top_y = lut[K["pick"], top[x], 0], lut[K["pick"], top[y], 0]
        pick_x, place_xy = lut[K["pick"], x, 0], lut[K["place_on"], x, y]
        p1 = jnp.select([(held >= 0) & (held != x), ~clear[x]], [put_down, pick_top_x], pick_x)
        p2 = jnp.select([held == x, held >= 0, ~clear[x], ~clear[y]],
                        [jnp.where(clear[y], place_xy, put_down), put_down, pick_top_x, pick_top_y], pick_x)
        act = jnp.maximum(jnp.where(fam == 0, p1, p2), 0)
        kind, a, b = table[act]
        on_p = jnp.where(kind == K["pick"], on.at[a].set(False), on)
        on_p = jnp.where(kind == K["place_on"], on_p.at[a, b].set(True), on_p)
        held_p = jnp.where(kind == K["pick"], a, jnp.where((kind == K["place_on"]) | (kind == K["place_table"]), -1,
                                                           held))
        held, on = jnp.where(done, held, held_p), jnp.where(done, on, on_p)
        return (held, on, done), jnp.where(done, -1, act).astype(jnp.int32)

    _, acts = jax.lax.scan(body, (held0, on0, jnp.bool_(False)), None, length=num_steps)
    return acts


def manipulation_plan(senv, lut, data, row, num_steps: int, start=None):
    """int32[S]: the plan of a manipulation task (one RT-1 skill, task row (0, k, 0)): skill k, then nothing. After
    a failed attempt the replan is the same skill again (the retry the environment's dynamics may need)."""
    del senv, lut, data, start
    return jnp.full((num_steps,), -1, jnp.int32).at[0].set(row[1])


def push_plan(senv, lut, data, row, num_steps: int, start=None):
    """int32[S]: the privileged pushing expert's plan (`experts.push_rule`: task 1, push the block to its partner;
    task 2, push the block farthest from its colour's corner to that corner; task 3, push the side's block farthest
    from the block nearest the side's centroid (the anchor, chosen once) to that block), rolled forward on block
    positions read from physics, a pushed block ending where its push aims; -1 once the task's success test
    (`tasks.task_success`'s thresholds) holds on those positions.

    Args:
      row: int32[3] the task row (family, side, 0) of `tasks.make_tasks("push")`.
      start: `(task_args int32[4], pos0 float32[N, 3])` of the episode whose task this is (`state.info`); None for a
        task posed at `data` itself (its arguments and start positions are then `data`'s, as at a reset).
    """
    from emac_jax.envs.tabletop import experts, physics, skills, tasks

    info = senv.info
    fam, side = row[0], row[1]
    pos = physics.object_pos(data, info)
    args, pos0 = (tasks.task_args(data, info, row), pos) if start is None else start
    pres = physics.present(data, info)
    corner = jnp.asarray(skills.CORNER_XY)[jnp.asarray(tasks.colour_ids(info)) % 4]
    mine = pres & ((pos0[:, 0] > 0) == (side == 1))
    a, b = args[0], args[1]
    anchor = experts.push_anchor(pos[:, :2], mine)  # kept for the whole plan

    def dist(p, q):
        return jnp.linalg.norm(p - q, axis=-1)

    def body(carry, _):
        p, done = carry
        cen = jnp.sum(jnp.where(mine[:, None], p, 0.0), 0) / jnp.maximum(jnp.sum(mine), 1)
        t1_done = dist(p[a], p[b]) < tasks.PUSH_TOUCH
        t2_done = jnp.all(jnp.where(pres, dist(p, corner), -1.0) < tasks.PUSH_CORNER)
        t3_done = jnp.all(jnp.where(mine, dist(p, cen) < tasks.PUSH_TOUCH, True))
        done = done | jnp.select([fam == 0, fam == 1], [t1_done, t2_done], t3_done)
        act, moved, goal = experts.push_rule(senv, lut, fam, args, p, pres, mine, anchor)
        p = jnp.where(done, p, p.at[moved].set(goal))
        return (p, done), jnp.where(done, -1, jnp.maximum(act, 0)).astype(jnp.int32)

    _, acts = jax.lax.scan(body, (pos[:, :2], jnp.bool_(False)), None, length=num_steps)
    return acts


_PLANS = {"tamp": tamp_plan, "push": push_plan, "manipulation": manipulation_plan}
CORPUS_DOMAINS = tuple(_PLANS)


def _with_task(senv, obs, task):
    return obs.replace(task=jnp.asarray(senv.tasks.tokens)[task], task_len=jnp.asarray(senv.tasks.lengths)[task])


def _episode(senv, world: tw.TextWorld, spec: ExpertSpec, key, num_steps: int, epsilon: float,
             extra_tasks: int, memory_prob: float, plan_steps: int, agent_spec=None, scene_prefix: bool = False,
             vqa_rows: int = 0):
    from emac_jax.agents import vqa, vqa_questions
    from emac_jax.envs.tabletop import experts, tasks, text

    plan_of = _PLANS[senv.domain]

    lut = jnp.asarray(experts.id_lookup(senv))
    rows_tab = jnp.asarray(senv.tasks.rows)
    L = spec.row_len
    ct, cl = world.commands()  # the action dictionary's texts (constant)

    def start_of(state):
        return state.info["task_args"], state.info["pos0"]

    def plan_row(obs, data, task, entries, start):
        acts = plan_of(senv, lut, data, rows_tab[task], plan_steps, start)
        target, tn, kept = tw.plan_tokens(world, acts, 1, spec.plan_len)
        p, pn = expert_prompt(spec, obs, entries)
        return make_row(p, pn, target, tn, L), kept > 0, acts

    def replan_row(obs_after, data_after, task, failed, t, start):
        acts = plan_of(senv, lut, data_after, rows_tab[task], plan_steps, start)
        target, tn, kept = tw.plan_tokens(world, acts, t + 1, spec.plan_len)
        p, pn = replan_prompt(spec, obs_after, ct[failed], cl[failed], t, None)
        return make_row(p, pn, target, tn, L), kept > 0

    def impossible(k, state):
        """A random inadmissible skill and the observation it returns (state unchanged)."""
        bad = ~state.obs.admissible
        a = jax.random.categorical(k, jnp.where(bad, 0.0, -jnp.inf)).astype(jnp.int32)
        fb, m = senv._feedback(a, False, False, False)
        return a, senv._observe(state.pipeline_state, state.info["task"], fb, m), jnp.any(bad)

    k_reset, k_mem, k_run = jax.random.split(key, 3)
    s0 = senv.reset(k_reset)
    # the memory entry every later row may show: an impossible skill at step 0 and the plan from s0
    a0, obs_f0, _ = impossible(k_mem, s0)
    acts0 = plan_of(senv, lut, s0.pipeline_state, rows_tab[s0.info["task"]], plan_steps, start_of(s0))
    mem_plan, _, _ = tw.plan_tokens(world, acts0, 1, spec.memory_plan_len, eos=False)
    c = spec.capacity
    entries = MemoryEntries(
        fail_step=jnp.zeros((c,), jnp.int32),
        feedback=jnp.zeros((c, spec.feedback_len), jnp.int32).at[0].set(
            tw.feedback_tokens(world, obs_f0.text, obs_f0.text_len, spec.feedback_len)),
        plan=jnp.zeros((c, spec.memory_plan_len), jnp.int32).at[0].set(mem_plan),
        mask=jnp.arange(c) == 0)

    def body(carry, xs):
        state, hist, hlen = carry
        t, k = xs
        ks = jax.random.split(k, 5 + extra_tasks)
        live = state.done == 0
        data, obs, task = state.pipeline_state, state.obs, state.info["task"]
        use_mem = (t > 0) & (jax.random.uniform(ks[0]) < memory_prob)
        mem = jax.tree.map(lambda m: jnp.where(use_mem, m, jnp.zeros_like(m)), entries)
        out, ok = [], []
        r, v, _ = plan_row(obs, data, task, mem, start_of(state))
        out.append(r), ok.append(live & v)
        kinds = [jnp.where(use_mem, 1, 0)]
        for j in range(extra_tasks):
            tj = tasks.sample_task(ks[5 + j], data, senv.info, senv.tasks, senv.domain,
                                   jnp.asarray(senv.dictionary.table))
            r, v, _ = plan_row(_with_task(senv, obs, tj), data, tj, None, None)  # a task posed now
            out.append(r), ok.append(live & v), kinds.append(jnp.int32(0))
        a_bad, obs_bad, any_bad = impossible(ks[1], state)
        r, v = replan_row(obs_bad, data, task, a_bad, t, start_of(state))
        out.append(r), ok.append(live & v & any_bad), kinds.append(jnp.int32(2))
        # act: the expert, or with probability epsilon a random admissible skill
        rand = jax.random.categorical(ks[2], jnp.where(obs.admissible, 0.0, -jnp.inf)).astype(jnp.int32)
        e_act = experts.expert_action(senv, state)
        code = text.scene_code(data, senv.info) if scene_prefix else None  # where the VLM has its visual tokens
        if agent_spec is not None:  # the VLM's format: task + own history -> the expert's action (stage C's label)
            out.append(agent_row(agent_spec, obs, hist, hlen, ct[e_act], cl[e_act], L, code))
            ok.append(live & (cl[e_act] > 0)), kinds.append(jnp.int32(AGENT_KIND))
        if vqa_rows:  # the VLM's questions about this scene, answered from its code
            qs = vqa_questions.sample_questions(senv, state, ks[4], vqa_rows)
            for j in range(vqa_rows):
                ex_ = vqa.vqa_example(agent_spec.space, obs.image, jax.tree.map(lambda x: x[j], qs))
                out.append(prefixed_row(code, ex_.tokens, ex_.attention, ex_.response, L))
                ok.append(live & qs.valid[j]), kinds.append(jnp.int32(VQA_KIND))
        own = plan_of(senv, lut, data, rows_tab[task], 1, start_of(state))[0]
        agree = ~live | (own == e_act) | (own < 0)
        act = jnp.where(jax.random.uniform(ks[3]) < epsilon, rand, e_act)
        nxt = senv.step(state, act)
        failed = live & ~nxt.info["skill_success"]
        r, v = replan_row(nxt.obs, nxt.pipeline_state, task, act, t, start_of(state))
        out.append(r), ok.append(failed & v & (nxt.done == 0)), kinds.append(jnp.int32(2))
        new_hist = push_history(hist, hlen, ct[act])
        state, hist, hlen = select(live, (nxt, *new_hist), (state, hist, hlen))
        stack = lambda *xs: jnp.stack(xs)  # noqa: E731
        return (state, hist, hlen), (jax.tree.map(stack, *out), jnp.stack(ok), jnp.stack(kinds), agree)

    h = 0 if agent_spec is None else agent_spec.history_len
    init = (s0, jnp.zeros((h, world.max_command_len), jnp.int32), jnp.int32(0))
    _, (rows, ok, kinds, agree) = jax.lax.scan(body, init, (jnp.arange(num_steps), jax.random.split(k_run, num_steps)))
    return rows, ok, kinds, agree


def skill_corpus(senv, world: tw.TextWorld, spec: ExpertSpec, key, *, num_envs: int = 32, num_steps: int = 6,
                 epsilon: float = 0.3, extra_tasks: int = 3, memory_prob: float = 0.3, plan_steps: int = 8,
                 agent_spec=None, scene_prefix: bool = False, vqa_rows: int = 0, return_stats: bool = False):
    """A corpus from `num_envs` vmapped episodes of `num_steps` skills (see the module docstring) of a tabletop
    `SkillEnv` of a domain in `CORPUS_DOMAINS` (`render=False` saves the camera's cost): TAMP plans from `tamp_plan`,
    pushing plans from `push_plan`, manipulation plans (one skill per task) from `manipulation_plan`.

    Rows per visited live state: 1 + extra_tasks plan rows, 1 impossible-skill replan, 1 replan after a
    physically failed skill, and with `agent_spec` (the VLM agent's `PolicySpec`) 1 agent row (see the module
    docstring). `scene_prefix`: the agent rows read the scene code (`envs.tabletop.text.scene_code`) first, where
    the VLM has its visual tokens; `vqa_rows`: that many embodied-VQA questions about each state
    (`agents.vqa_questions`, the VLM's question format), answered after the scene code (needs `scene_prefix` and
    `agent_spec`, whose TokenSpace they use). Deterministic in `key`. With `return_stats`, returns `(corpus, stats)`;
    `stats["expert_agreement"]` is the fraction of visited live states where the plan's first step equals
    `expert_action`.
    """
    if senv.domain not in _PLANS:
        raise ValueError(f"skill_corpus: no plan labels for domain {senv.domain!r}; corpora exist for "
                         f"{', '.join(CORPUS_DOMAINS)} (make_skill_env(domain) with one of them).")
    if world.command_tokens is None or world.num_actions != senv.num_actions:
        raise ValueError("skill_corpus: `world` is not this env's TextWorld; use TextWorld.for_tabletop(senv).")
    if spec.history_len:
        raise ValueError(f"skill_corpus: spec.history_len={spec.history_len}, but the tabletop corpora have no "
                         "command history (their text worlds are Markov: `describe` states the whole scene); use "
                         "ExpertSpec(history_len=0).")
    if (scene_prefix or vqa_rows) and (agent_spec is None or senv.domain != "tamp"):
        raise ValueError(f"skill_corpus: scene_prefix={scene_prefix}, vqa_rows={vqa_rows} need the agent's rows "
                         f"(agent_spec) of a TAMP env (got domain {senv.domain!r}); the scene code is TAMP's.")
    if vqa_rows and not scene_prefix:
        raise ValueError(f"skill_corpus: vqa_rows={vqa_rows} answers from the scene code: pass scene_prefix=True.")
    from emac_jax.envs.tabletop import text

    check_agent_spec("skill_corpus", agent_spec, spec, world.max_command_len,
                     text.scene_code_len(senv.info) if scene_prefix else 0)
    ck = (id(senv), world, spec, num_steps, epsilon, extra_tasks, memory_prob, plan_steps, agent_spec, scene_prefix,
          vqa_rows)
    fn = _JIT.get(ck)
    if fn is None:
        fn = _JIT[ck] = jax.jit(jax.vmap(lambda k: _episode(senv, world, spec, k, num_steps, epsilon, extra_tasks,
                                                            memory_prob, plan_steps, agent_spec, scene_prefix,
                                                            vqa_rows)))
    rows, ok, kinds, agree = fn(jax.random.split(key, num_envs))
    corpus = finish_corpus(rows, ok, kinds)
    if return_stats:
        return corpus, {"expert_agreement": float(np.mean(np.asarray(agree)))}
    return corpus


def tamp_corpus(senv, world: tw.TextWorld, spec: ExpertSpec, key, **kwargs):
    """`skill_corpus` of a "tamp" `SkillEnv` (raises for another domain)."""
    if senv.domain != "tamp":
        raise ValueError(f"tamp_corpus: senv is of domain {senv.domain!r}; build it with make_skill_env('tamp').")
    return skill_corpus(senv, world, spec, key, **kwargs)


_JIT: dict = {}
