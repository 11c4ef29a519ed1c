"""The LLM expert M_l's static shapes (`ExpertSpec`) and its prompts, as pure, jittable functions.

Every function is written for one environment (vmap over environments); the `ExpertSpec` is static. Prompts follow
the paper's plan format in the LM's `TokenSpace`:

    plan:    <bos> <task> TASK <mem> MEMORY [HISTORY] <obs> OBSERVATION <plan>
                                                                  -> step 1: CMD step 2: CMD ... <eos>
    replan:  <bos> <task> TASK <mem> MEMORY [HISTORY] <act> step k: CMD <feedback> OBSERVATION <no> <replan>
                                                                  -> step k: CMD step k+1: ... <eos>
    memory entry (oldest first, newest kept when the section is full): <fail> step k: FEEDBACK <replan> PLAN
    HISTORY (when ExpertSpec.history_len > 0): <hist> step 1: CMD ... step h: CMD, the episode's last h commands

(The history is ReAct's "the interaction so far", commands only: the tabletop text worlds are Markov (`describe`
states the whole scene), ALFWorld is partially observable, so its expert reads which receptacles it has visited.)

(`<no>` answers the appendix's "Was the planned action executed successfully?"; the observation after the failed
step carries the environment's feedback line and the state.) Functions:

    expert_prompt(spec, obs, memory_entries, history=None) -> (int32[P], int32[])
    replan_prompt(spec, obs_after, failed_tokens, failed_len, fail_step, memory_entries, history=None)
                                                      -> (int32[P], int32[])
    make_row(prompt, prompt_n, target, target_n, length) -> (int32[length], bool[length], bool[length])

The expert's decoding, acting and retrospection over these prompts are in `agents.expert`, which also exports
every name of this module.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from emac_jax.agents.memory import Memory, MemoryEntries
from emac_jax.agents.tokens import TokenSpace, history_pieces, pack
from emac_jax.envs.core import Observation
from emac_jax.nn.decoder import DecoderLM

__all__ = ["ExpertSpec", "empty_entries", "memory_section", "history_section", "expert_prompt", "replan_prompt",
           "make_row"]


@dataclasses.dataclass(frozen=True)
class ExpertSpec:
    """Static shapes of the expert's prompts and plans (hashable).

    Attributes:
      space: the LM's TokenSpace. prompt_len: P, prompt tokens. plan_len: tokens a plan may take.
      memory_len: tokens of the prompt's memory section. feedback_len / memory_plan_len: Lf / Lp of `Memory`.
      capacity: memory entries per task. max_candidates: admissible commands scored when a step matches none.
      replan_steps: most steps of a replan executed to verify it.
      replan_closed: how a replan is executed to verify it. False (the paper's reading): its own steps, open loop,
        until one names no command (the replan is then unverified unless the task is already done). True: its steps
        while each names an admissible command, then the expert goes on closed loop (its plan prompt at each state,
        the episode's commands in the history, the memory entries), `replan_steps` commands in all; the replan
        kept is every command executed. For experts whose plans are shorter than the way to the goal (ALFWorld's
        4-command plans).
      replan_samples: replans drawn per failed episode (Reflexion-style tries, all executed): the first greedy (or
        beam search), the others sampled at `replan_temperature` (closed-loop steps too); the first that verifies
        is kept, else the greedy one.
      history_len: past commands of the episode the prompts show (0: none, the tabletop default; ALFWorld needs
        them, being partially observable). At most space.max_steps.
      fail_on_cycle: `retrospect`'s failing step is also the first step that brings the episode back where it was:
        the same command as an earlier step with the same observation after it (going back and forth between
        receptacles, opening what is open). Off by default (a tabletop skill that fails says so); ALFWorld's
        experts pick admissible commands, whose steps all execute, so its failures are of this kind (as
        Reflexion's heuristic of repeated actions).
    """

    space: TokenSpace
    prompt_len: int = 192
    plan_len: int = 64
    memory_len: int = 64
    feedback_len: int = 16
    memory_plan_len: int = 48
    capacity: int = 3
    max_candidates: int = 32
    replan_steps: int = 8
    history_len: int = 0
    fail_on_cycle: bool = False
    replan_closed: bool = False
    replan_samples: int = 1
    replan_temperature: float = 1.0

    def __post_init__(self):
        if not isinstance(self.replan_steps, int) or self.replan_steps < 1:
            raise ValueError(f"ExpertSpec.replan_steps={self.replan_steps!r} must be an int >= 1.")
        if not isinstance(self.replan_samples, int) or self.replan_samples < 1:
            raise ValueError(f"ExpertSpec.replan_samples={self.replan_samples!r} must be an int >= 1 (1: the greedy "
                             "replan only).")
        if self.replan_samples > 1 and not float(self.replan_temperature) > 0:
            raise ValueError(f"ExpertSpec.replan_temperature={self.replan_temperature!r} must be > 0 when "
                             f"replan_samples={self.replan_samples} > 1 (the extra replans are sampled).")
        if not 0 <= self.history_len <= self.space.max_steps:
            raise ValueError(f"ExpertSpec.history_len={self.history_len} must lie in [0, space.max_steps="
                             f"{self.space.max_steps}] (each past command is numbered with a step marker).")

    def prompt_shapes(self) -> dict:
        """The fields that decide prompts and plan targets (what a corpus of rows depends on, e.g. stage A's cache
        key); the acting and retrospection knobs (max_candidates, replan_*, fail_on_cycle) are left out."""
        keep = ("space", "prompt_len", "plan_len", "memory_len", "feedback_len", "memory_plan_len", "capacity",
                "history_len")
        return {k: getattr(self, k) for k in keep}

    @property
    def row_len(self) -> int:
        """Tokens of one training row (prompt + plan)."""
        return self.prompt_len + self.plan_len

    def check(self, model: DecoderLM) -> None:
        """Raises a ValueError when the model cannot read this spec's prompts (context or vocabulary)."""
        cfg = model.config
        if cfg.vocab_size != self.space.vocab_size:
            raise ValueError(f"ExpertSpec: the LM's vocab_size={cfg.vocab_size} differs from the TokenSpace's "
                             f"{self.space.vocab_size}; build the DecoderConfig with vocab_size=space.vocab_size.")
        if self.row_len > cfg.max_len:
            raise ValueError(f"ExpertSpec: prompt_len + plan_len = {self.row_len} exceeds the LM's context "
                             f"max_len={cfg.max_len}; shorten the prompt or raise DecoderConfig.max_len.")

    def memory(self, num_tasks: int) -> Memory:
        return Memory.create(num_tasks, self.capacity, self.feedback_len, self.memory_plan_len)


def empty_entries(spec: ExpertSpec) -> MemoryEntries:
    """One task's empty memory (fields [C, ...])."""
    c = spec.capacity
    return MemoryEntries(fail_step=jnp.zeros((c,), jnp.int32), feedback=jnp.zeros((c, spec.feedback_len), jnp.int32),
                         plan=jnp.zeros((c, spec.memory_plan_len), jnp.int32), mask=jnp.zeros((c,), bool))


def _nonzero_len(x):
    return jnp.sum(x != 0, -1).astype(jnp.int32)


# --------------------------------------------------------------------------------------------------- prompts
def memory_section(spec: ExpertSpec, entries: MemoryEntries | None):
    """(int32[memory_len], int32[]): `<fail> step k: FEEDBACK <replan> PLAN` per entry, oldest first; when they
    do not all fit, the oldest are dropped."""
    s = spec.space
    if entries is None:
        return jnp.zeros((spec.memory_len,), jnp.int32), jnp.int32(0)
    fb_n, pl_n = _nonzero_len(entries.feedback), _nonzero_len(entries.plan)
    size = jnp.where(entries.mask, 4 + fb_n + pl_n, 0)
    suffix = jnp.cumsum(size[::-1])[::-1]  # tokens of this entry and every newer one
    keep = entries.mask & (suffix <= spec.memory_len)
    pieces = []
    for c in range(entries.mask.shape[0]):
        on = keep[c].astype(jnp.int32)
        pieces += [(s.ids("<fail>"), on), (s.step(entries.fail_step[c] + 1)[None], on),
                   (entries.feedback[c], fb_n[c] * on), (s.ids("<replan>"), on), (entries.plan[c], pl_n[c] * on)]
    toks, n, _ = pack(pieces, spec.memory_len)
    return toks, n


def _fit(spec: ExpertSpec, head, tail, body, body_len):
    """Packs head pieces, then `body` cut to the room left, then tail pieces, into prompt_len tokens."""
    fixed = sum(int(np.shape(t)[0]) if n is None else 0 for t, n in head + tail)
    dyn = sum(jnp.asarray(n, jnp.int32) for t, n in head + tail if n is not None)
    room = jnp.maximum(spec.prompt_len - fixed - dyn, 0)
    toks, n, _ = pack(head + [(body, jnp.minimum(body_len, room))] + tail, spec.prompt_len)
    return toks, n


def history_section(spec: ExpertSpec, history=None):
    """`pack` pieces of the prompt's history: `<hist> step 1: CMD ...`, the newest `spec.history_len` commands of
    `history` = (int32[H, K] command tokens, oldest first, int32[] rows in use; as `tokens.push_history` keeps
    them), or just `<hist>` when None (an episode's start). No pieces when spec.history_len == 0."""
    if spec.history_len == 0:
        return []
    if history is None:
        return [(spec.space.ids("<hist>"), None)]
    rows, n = history
    return history_pieces(spec.space, rows, n, spec.history_len)


def expert_prompt(spec: ExpertSpec, obs: Observation, memory_entries: MemoryEntries | None = None, history=None):
    """(tokens int32[P], length int32[]) of the plan prompt; the observation text is cut to fit P (use
    `plan_text` on the host for an error instead). history: (int32[H, K], int32[]) the episode's commands so far
    (read when spec.history_len > 0; see `history_section`)."""
    s = spec.space
    mem, mem_n = memory_section(spec, memory_entries)
    head = [(s.ids("<bos>", "<task>"), None), (obs.task, obs.task_len), (s.ids("<mem>"), None), (mem, mem_n),
            *history_section(spec, history), (s.ids("<obs>"), None)]
    return _fit(spec, head, [(s.ids("<plan>"), None)], obs.text, obs.text_len)


def replan_prompt(spec: ExpertSpec, obs_after: Observation, failed_tokens, failed_len, fail_step,
                  memory_entries: MemoryEntries | None = None, history=None):
    """(tokens int32[P], length int32[]) of the replanning prompt after step `fail_step` (0-based) failed:
    failed_tokens int32[K] / failed_len int32[] are the failed command's text; `obs_after` the observation the
    environment returned for it (its feedback and the state); history: the commands before the failed one."""
    s = spec.space
    mem, mem_n = memory_section(spec, memory_entries)
    head = [(s.ids("<bos>", "<task>"), None), (obs_after.task, obs_after.task_len), (s.ids("<mem>"), None),
            (mem, mem_n), *history_section(spec, history), (s.ids("<act>"), None),
            (s.step(jnp.asarray(fail_step) + 1)[None], None), (failed_tokens, failed_len), (s.ids("<feedback>"), None)]
    return _fit(spec, head, [(s.ids("<no>", "<replan>"), None)], obs_after.text, obs_after.text_len)


def make_row(prompt, prompt_n, target, target_n, length: int):
    """(tokens int32[length], attention bool[length], loss_mask bool[length]): prompt then target, right-padded;
    the loss mask is True on the target's tokens only."""
    toks, n, _ = pack([(prompt, prompt_n), (target, target_n)], length)
    pos = jnp.arange(length)
    return toks, pos < n, (pos >= prompt_n) & (pos < n)

