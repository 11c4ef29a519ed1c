"""pi_theta, the VLM agent, as pure jittable functions: prompts, acting, and training examples.

The agent sees the image s_v (as the VLM's visual tokens, prepended by the VLM itself), the task and its own
last `H` actions, and writes the action text:

    prompt    <bos> <task> x_task <hist> step 1: a_{t-h} step 2: ... step h: a_{t-1} <act>
    response  a_t <eos>

(`TokenSpace` ids; the step markers separate the past actions, oldest first). The LM is stage A's, frozen; stage
A's corpus holds this prompt too, followed by the expert's action (`agents.corpus`' agent rows), so the LM answers it
with a command before the VLM has trained at all. The action text is mapped to the environment's action
dictionary by **exact token match** against a command table `int32[A, K]` (row `a` = the tokens of command id `a`,
`command_len[a] = 0` for ids that name nothing): `act` returns the matching id, or
**-1 when the text is no command**. An invalid action is not repaired silently: the environment answers
"nothing happens" as it does for a real agent's mistyped command (`env_action` maps -1 to an inadmissible id, which
both of this package's environments answer so), and the DPO step then learns from the expert's preferred action.
`fallback="score"` instead picks, among the *admissible* commands, the one the VLM scores highest (an option for
evaluations that want every step to act; it costs `A` extra scored sequences); `fallback="nearest"` scores only the
`candidates` admissible commands sharing the most tokens with what the VLM said (`tokens.fallback_candidates`, as
the expert's own fallback), for large command spaces (ALFWorld's).

Sequence layout for scoring (`vlm_sequence_logprobs`, `dpo.PreferenceBatch`, behaviour cloning): right-padded
`[prompt, response, pad...]` of static length `T = prompt_len + action_len + 1`, `attention` False on padding and
`response` True exactly on the response tokens (the action and its `<eos>`). For generation the prompt is
left-padded; rotary positions count only real tokens, so both layouts give the model the same positions.

Command tables come from the environment (`env.command_table(state)` of the `envs.protocol.Env`): constant for the
tabletop skill envs (the action dictionary's texts), per state inside jit for the ALFWorld twin (names of the
game's receptacles and objects, the held object; exactly the strings ALFWorld lists, as `Vocab` pieces).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from emac_jax.agents.tokens import TokenSpace, fallback_candidates, history_pieces, pack, push_history, tokens_length
from emac_jax.batches import PreferenceBatch
from emac_jax.envs.core import Observation
from emac_jax.nn.vlm import VLM, vlm_generate, vlm_sequence_logprobs

__all__ = ["PolicySpec", "SequenceExample", "agent_prompt", "act", "match_command", "env_action", "push_history",
           "preference_example", "bc_example", "caption_example", "tokens_length"]

FALLBACKS = ("invalid", "score", "nearest")


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """Static shapes of the agent's prompts (hashable: a static argument of jitted functions).

    Attributes:
      space: the LM's `TokenSpace`.
      prompt_len: P, the prompt's static length; must hold the longest prompt (`min_prompt_len`).
      action_len: K, the most tokens of one command (the command table's width); responses are K + 1 long.
      history_len: H, how many past actions the prompt shows (<= space.max_steps).
      task_len: Lt, the width of `obs.task` (the environment's padded task length).
    """

    space: TokenSpace
    prompt_len: int
    action_len: int
    history_len: int
    task_len: int

    def __post_init__(self):
        for name in ("prompt_len", "action_len", "task_len"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"PolicySpec.{name}={getattr(self, name)!r} must be a positive int.")
        if not 0 <= self.history_len <= self.space.max_steps:
            raise ValueError(f"PolicySpec.history_len={self.history_len} must lie in [0, space.max_steps="
                             f"{self.space.max_steps}] (each past action gets a step marker); raise max_steps.")
        if self.prompt_len < self.min_prompt_len:
            raise ValueError(f"PolicySpec.prompt_len={self.prompt_len} cannot hold the longest prompt "
                             f"({self.min_prompt_len} tokens: 4 specials + task_len={self.task_len} + history_len="
                             f"{self.history_len} x (action_len={self.action_len} + 1)); use "
                             f"prompt_len={self.min_prompt_len} or shorten the history.")

    @property
    def min_prompt_len(self) -> int:
        return 4 + self.task_len + self.history_len * (self.action_len + 1)

    @property
    def seq_len(self) -> int:
        """T: prompt + response (K action tokens + <eos>)."""
        return self.prompt_len + self.action_len + 1

    @staticmethod
    def for_env(env, space: TokenSpace, history_len: int = 4) -> "PolicySpec":
        """The spec that fits `env`'s task width and command table, with the smallest prompt."""
        task_len = int(jax.eval_shape(env.reset, jax.random.key(0)).obs.task.shape[-1])
        k = env.command_width
        return PolicySpec(space=space, prompt_len=4 + task_len + history_len * (k + 1), action_len=k,
                          history_len=history_len, task_len=task_len)


@struct.dataclass
class SequenceExample:
    """One scored sequence (add a leading batch axis under vmap).

    Attributes:
      image: uint8[S, S, 3]. tokens: int32[T] right-padded prompt + response. attention: bool[T] False on padding.
      response: bool[T] True on the response tokens (the scored ones).
    """

    image: jax.Array
    tokens: jax.Array
    attention: jax.Array
    response: jax.Array


def _check_obs(spec: PolicySpec, obs: Observation, history):
    fn = "agent_prompt"
    if obs.task.shape != (spec.task_len,):
        raise ValueError(f"{fn}: `obs.task` has shape {obs.task.shape}; expected int32[Lt={spec.task_len}] (one "
                         "environment; vmap for batches, or build the spec with PolicySpec.for_env).")
    if history.shape != (spec.history_len, spec.action_len):
        raise ValueError(f"{fn}: `history` has shape {history.shape}; expected int32[H={spec.history_len}, "
                         f"K={spec.action_len}] (past action tokens, oldest first, 0-padded).")


def _pieces(spec: PolicySpec, obs: Observation, history, history_len):
    s = spec.space
    pieces = [(s.ids("<bos>", "<task>"), None), (obs.task, obs.task_len)]
    pieces += history_pieces(s, history, history_len, spec.history_len)
    pieces.append((s.ids("<act>"), None))
    return pieces


def agent_prompt(spec: PolicySpec, obs: Observation, history: jax.Array, history_len: jax.Array, *,
                 left_pad: bool = True) -> tuple[jax.Array, jax.Array]:
    """The agent's prompt for one environment.

    Args:
      obs: one `Observation` (its task is used; the image goes to the VLM separately).
      history: int32[H, K] the last actions' tokens, oldest first, 0-padded; history_len: int32[] rows in use.
      left_pad: True (generation): padding first; False (scoring): padding last.

    Returns:
      (tokens int32[P], attention bool[P]).
    """
    _check_obs(spec, obs, history)
    toks, n, _ = pack(_pieces(spec, obs, history, history_len), spec.prompt_len)
    attn = jnp.arange(spec.prompt_len) < n
    if left_pad:
        shift = spec.prompt_len - n
        toks, attn = jnp.roll(toks, shift), jnp.roll(attn, shift)
    return toks, attn


def _sequence(spec: PolicySpec, obs, history, history_len, response, response_len) -> SequenceExample:
    """[prompt, response, <eos>] right-padded to T, the response mask on the response and its <eos>."""
    eos = spec.space.id("<eos>")
    pieces = _pieces(spec, obs, history, history_len)
    _, n_prompt, _ = pack(pieces, spec.prompt_len)
    toks, n, _ = pack(pieces + [(response, response_len), (jnp.array([eos], jnp.int32), None)], spec.seq_len)
    pos = jnp.arange(spec.seq_len)
    return SequenceExample(image=obs.image, tokens=toks, attention=pos < n, response=(pos >= n_prompt) & (pos < n))


def _check_response(fn, spec, name, tokens):
    if tokens.shape != (spec.action_len,):
        raise ValueError(f"{fn}: `{name}` has shape {tokens.shape}; expected int32[K={spec.action_len}] (one "
                         "action's tokens, 0-padded; vmap for batches).")


def bc_example(spec: PolicySpec, obs: Observation, history, history_len, action_tokens, action_len
               ) -> SequenceExample:
    """A behaviour-cloning example: the agent's prompt + the expert's action `int32[K]` (its first `action_len`
    tokens) + `<eos>`, the response mask on those `action_len + 1` tokens."""
    _check_obs(spec, obs, history)
    _check_response("bc_example", spec, "action_tokens", action_tokens)
    return _sequence(spec, obs, history, history_len, action_tokens, action_len)


def preference_example(spec: PolicySpec, obs: Observation, history, history_len, chosen_tokens, chosen_len,
                       rejected_tokens, rejected_len):
    """One DPO pair as a `dpo.PreferenceBatch` without the batch axis (vmap for a batch): chosen = the expert's
    action x_a*, rejected = the agent's x_a, each `int32[K]` with its length; both share the prompt and image."""

    _check_obs(spec, obs, history)
    _check_response("preference_example", spec, "chosen_tokens", chosen_tokens)
    _check_response("preference_example", spec, "rejected_tokens", rejected_tokens)
    c = _sequence(spec, obs, history, history_len, chosen_tokens, chosen_len)
    r = _sequence(spec, obs, history, history_len, rejected_tokens, rejected_len)
    return PreferenceBatch(image=obs.image, chosen_tokens=c.tokens, chosen_attention=c.attention,
                           chosen_response=c.response, rejected_tokens=r.tokens, rejected_attention=r.attention,
                           rejected_response=r.response)


def caption_example(space: TokenSpace, image, text, text_len, caption_len: int) -> SequenceExample:
    """Stage B's example: `<bos> <caption>` -> the text observation (its first `caption_len` tokens) + `<eos>`.

    Args: image uint8[S, S, 3]; text int32[L] environment tokens; text_len int32[]. Returns T = caption_len + 3.
    """
    n_text = jnp.minimum(text_len, caption_len)
    pieces = [(space.ids("<bos>", "<caption>"), None), (text, n_text), (space.ids("<eos>"), None)]
    toks, n, _ = pack(pieces, caption_len + 3)
    pos = jnp.arange(caption_len + 3)
    return SequenceExample(image=image, tokens=toks, attention=pos < n, response=(pos >= 2) & (pos < n))


def match_command(space: TokenSpace, generated: jax.Array, command_tokens: jax.Array, command_len: jax.Array,
                  admissible: jax.Array | None = None) -> jax.Array:
    """int32[]: the id whose tokens + `<eos>` equal the generated text `int32[K + 1]` exactly, -1 if none.

    Args:
      generated: int32[K + 1] decoded tokens (0 after `<eos>`, as `nn.sample` pads).
      command_tokens: int32[A, K] 0-padded; command_len: int32[A] (0: the id names nothing, never matched).
      admissible: bool[A]; when several ids share the text (ALFWorld's take slots), an admissible one wins.
    """
    a, k = command_tokens.shape
    if generated.shape != (k + 1,):
        raise ValueError(f"match_command: `generated` has shape {generated.shape}; expected int32[K + 1 = {k + 1}] "
                         f"for a command table of width K={k}.")
    pos = jnp.arange(k + 1)
    eos = space.id("<eos>")
    table = jnp.pad(command_tokens, ((0, 0), (0, 1)))
    table = jnp.where(pos[None] < command_len[:, None], table, 0)
    table = jnp.where(pos[None] == command_len[:, None], eos, table)
    hit = jnp.all(table == generated[None], axis=-1) & (command_len > 0)
    score = hit.astype(jnp.int32) * 2
    if admissible is not None:
        score = score + (hit & admissible).astype(jnp.int32)
    return jnp.where(jnp.any(hit), jnp.argmax(score), -1).astype(jnp.int32)


def env_action(action: jax.Array, admissible: jax.Array) -> jax.Array:
    """The id to send to `env.step`: `action`, or for -1 (no command) an inadmissible id, which the environments
    answer with "nothing happens" and leave unchanged (ALFWorld's `noop` is never admissible; in the tabletop,
    picking while holding or placing while empty-handed are). With every id admissible, id 0 is sent."""
    return jnp.where(action >= 0, action, jnp.argmin(admissible)).astype(jnp.int32)


def _score_commands(model: VLM, params, spec, obs, history, history_len, command_tokens, command_len):
    """float32[A]: log pi(command + <eos> | image, prompt) for every command (length-averaged)."""
    seqs = jax.vmap(lambda t, n: _sequence(spec, obs, history, history_len, t, n))(command_tokens, command_len)
    a = command_tokens.shape[0]
    feats = model.apply({"params": params}, obs.image[None], method=VLM.image_features)
    feats = jnp.broadcast_to(feats, (a,) + feats.shape[1:])
    return vlm_sequence_logprobs(model, params, None, seqs.tokens, seqs.attention, seqs.response, average=True,
                                 features=feats)


def act(model: VLM, params, spec: PolicySpec, obs: Observation, history: jax.Array, history_len: jax.Array,
        command_tokens: jax.Array, command_len: jax.Array, key: jax.Array, *, greedy: bool = True,
        temperature: float = 1.0, fallback: str = "invalid", candidates: int = 8) -> tuple[jax.Array, jax.Array]:
    """pi_theta for one environment (vmap for batches): decode the action text, map it to a command id.

    Args:
      obs: one `Observation` (image uint8[S, S, 3] at the ViT's size). history: int32[H, K]; history_len: int32[].
      command_tokens: int32[A, K]; command_len: int32[A] (from `env.command_table`).
      key: PRNG key (used when `greedy=False`: temperature sampling).
      fallback: "invalid" (default): -1 when the text is no command. "score": the admissible command the VLM
        scores highest instead (length-averaged log-prob). "nearest": the same over the `candidates` admissible
        commands with the most tokens of what it said.

    Returns:
      (action int32[] command id or -1, action_tokens int32[K]: the generated text up to `<eos>`, 0-padded; what
      the agent said, the rejected side of a DPO pair).
    """
    if fallback not in FALLBACKS:
        raise ValueError(f"act: fallback={fallback!r}; valid: {', '.join(FALLBACKS)}.")
    if fallback == "nearest" and (not isinstance(candidates, int) or candidates < 1):
        raise ValueError(f"act: candidates={candidates!r} must be an int >= 1 (admissible commands scored by the "
                         "'nearest' fallback).")
    size = model.config.vit.image_size
    if obs.image.shape != (size, size, 3):
        raise ValueError(f"act: `obs.image` has shape {obs.image.shape}; the VLM's ViT takes [{size}, {size}, 3] "
                         "(set the environment's image_size to the preset's vit.image_size).")
    if command_tokens.shape[1:] != (spec.action_len,) or command_len.shape != command_tokens.shape[:1]:
        raise ValueError(f"act: command table shapes {command_tokens.shape}, {command_len.shape}; expected "
                         f"int32[A, K={spec.action_len}] and int32[A].")
    k = spec.action_len
    eos = spec.space.id("<eos>")
    toks, attn = agent_prompt(spec, obs, history, history_len)
    gen, _ = vlm_generate(model, params, obs.image[None], toks[None], attn[None], max_new_tokens=k + 1,
                          eos_id=eos, key=key, temperature=0.0 if greedy else temperature)
    gen = gen[0]
    action = match_command(spec.space, gen, command_tokens, command_len, obs.admissible)
    said = gen[:k]
    said = jnp.where(jnp.cumsum(said == eos) > 0, 0, said)
    if fallback != "invalid":  # the admissible command the VLM scores highest, among every id or the nearest ones
        ok = obs.admissible & (command_len > 0)
        a = command_tokens.shape[0]
        cand = (jnp.arange(a) if fallback == "score" else
                fallback_candidates(said, tokens_length(said), command_tokens, command_len, ok, min(candidates, a)))
        scores = _score_commands(model, params, spec, obs, history, history_len, command_tokens[cand],
                                 command_len[cand])
        best = cand[jnp.argmax(jnp.where(ok[cand], scores, -jnp.inf))].astype(jnp.int32)
        action = jnp.where((action < 0) & jnp.any(ok), best, action)
    return action, said
