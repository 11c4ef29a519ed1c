"""The language models' token space: an environment's vocabulary plus the prompt's special tokens.

Both language models of EMAC+ (the expert M_l and the VLM's frozen LM) read and write one token space per domain:

    ids [0, env_vocab)            the environment's own tokens (0 = padding), so observations, task texts and
                                  command texts go into prompts without re-tokenising;
    ids [env_vocab, vocab_size)   the specials below, then the plan's step markers `step 1:` ... `step N:`.

Prompts are built inside jit by `pack`: a list of variable-length pieces (padded arrays with their lengths)
concatenated in order into one fixed-size row, padding squeezed out. Everything here is shape-static.

    space = TokenSpace(env_vocab=len(VOCAB), max_steps=8)
    toks, n, overflow = pack([(space.ids("<bos>", "<task>"), 2), (task, task_len), (space.ids("<plan>"), 1)], 64)
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["SPECIALS", "TokenSpace", "pack", "segment", "tokens_length", "push_history", "history_pieces",
           "fallback_candidates"]

SPECIALS = ("<bos>", "<eos>", "<task>", "<obs>", "<hist>", "<act>", "<plan>", "<mem>", "<feedback>", "<replan>",
            "<yes>", "<no>", "<fail>", "<caption>")


@dataclasses.dataclass(frozen=True)
class TokenSpace:
    """`env_vocab` environment ids, then `SPECIALS`, then `max_steps` step markers (`step i:`, i = 1..max_steps).

    Hashable (a static argument of jitted functions)."""

    env_vocab: int
    max_steps: int = 16

    def __post_init__(self):
        if self.env_vocab < 2:
            raise ValueError(f"TokenSpace.env_vocab={self.env_vocab}: need at least padding and one token.")
        if self.max_steps < 1:
            raise ValueError(f"TokenSpace.max_steps={self.max_steps} must be >= 1.")

    @property
    def vocab_size(self) -> int:
        """The LM's vocabulary size (its `DecoderConfig.vocab_size`)."""
        return self.env_vocab + len(SPECIALS) + self.max_steps

    def id(self, name: str) -> int:
        """The id of one special token, e.g. `space.id("<eos>")`."""
        if name not in SPECIALS:
            raise KeyError(f"{name!r} is not a special token; valid: {', '.join(SPECIALS)}.")
        return self.env_vocab + SPECIALS.index(name)

    def ids(self, *names: str) -> np.ndarray:
        """int32[len(names)]: the ids of several special tokens (a constant piece for `pack`)."""
        return np.array([self.id(n) for n in names], np.int32)

    def step(self, i) -> jax.Array:
        """The id of the marker `step i:` (1-based; jittable; clipped to `max_steps`)."""
        i = jnp.clip(jnp.asarray(i, jnp.int32), 1, self.max_steps)
        return self.env_vocab + len(SPECIALS) + i - 1

    def is_step(self, token) -> jax.Array:
        """bool[...]: which tokens are step markers."""
        base = self.env_vocab + len(SPECIALS)
        token = jnp.asarray(token)
        return (token >= base) & (token < base + self.max_steps)

    def decode(self, tokens, env_decode: Callable[[Sequence[int]], str], *, sep: str = " ") -> str:
        """Host-side text of LM tokens: runs of environment tokens through `env_decode`, specials by name, step
        markers as `step i:`; padding dropped."""
        out, run = [], []

        def flush():
            if run:
                out.append(env_decode(np.asarray(run, np.int32)))
                run.clear()

        for t in np.asarray(tokens).tolist():
            if t == 0:
                continue
            if t < self.env_vocab:
                run.append(t)
                continue
            flush()
            k = t - self.env_vocab
            if k < len(SPECIALS):
                out.append(SPECIALS[k])
            elif k < len(SPECIALS) + self.max_steps:
                out.append(f"step {k - len(SPECIALS) + 1}:")
            else:
                raise ValueError(f"token {t} is outside this TokenSpace (vocab_size={self.vocab_size}).")
        flush()
        return sep.join(s for s in out if s)


def segment(tokens, length=None) -> tuple[jax.Array, jax.Array]:
    """A piece for `pack`: (int32[L] tokens, int32[] length). A constant array's length defaults to its size."""
    tokens = jnp.asarray(tokens, jnp.int32)
    n = tokens.shape[-1] if length is None else length
    return tokens, jnp.asarray(n, jnp.int32)


def pack(pieces, length: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Concatenates variable-length pieces into one fixed row (jittable; vmap for batches).

    Args:
      pieces: a sequence of `(tokens int32[L_i], n int32[])` (or `(tokens, None)` for all of `tokens`): the first
        `n` entries of each piece are kept, in order.
      length: the static output length.

    Returns:
      (tokens int32[length] padded with 0, n int32[] valid tokens, overflow bool[]: the pieces did not fit and were
      cut at `length`).
    """
    if not pieces:
        raise ValueError("pack: pieces is empty; give at least one (tokens, length) pair.")
    toks, keep = [], []
    for i, (t, n) in enumerate(pieces):
        t, n = segment(t, n)
        if t.ndim != 1:
            raise ValueError(f"pack: piece {i} has tokens of shape {t.shape}; expected int32[L] (vmap for batches).")
        toks.append(t)
        keep.append(jnp.arange(t.shape[0]) < n)
    toks, keep = jnp.concatenate(toks), jnp.concatenate(keep)
    total = jnp.sum(keep).astype(jnp.int32)
    # position of each kept token in the output: an exclusive cumulative count (a scatter, cheaper than a sort)
    pos = jnp.where(keep, jnp.cumsum(keep) - 1, length)
    out = jnp.zeros((length,), jnp.int32).at[pos].set(toks, mode="drop")
    return out, jnp.minimum(total, length), total > length


# ----------------------------------------------------------------------------------------- action histories
def tokens_length(tokens: jax.Array) -> jax.Array:
    """int32[...]: valid tokens of 0-padded rows `int32[..., K]` (tokens are never 0 inside a command)."""
    return jnp.sum(tokens != 0, axis=-1).astype(jnp.int32)


def push_history(history: jax.Array, history_len: jax.Array, action_tokens: jax.Array):
    """Appends one action `int32[K]` to the history `int32[H, K]` (oldest first; the oldest is dropped once full).

    Returns (history, history_len)."""
    h = history.shape[0]
    if h == 0:
        return history, history_len
    full = history_len >= h
    shifted = jnp.where(full, jnp.roll(history, -1, axis=0), history)
    row = jnp.where(full, h - 1, history_len)
    return shifted.at[row].set(action_tokens), jnp.minimum(history_len + 1, h)


def history_pieces(space: TokenSpace, history: jax.Array, history_len: jax.Array, shown: int):
    """`pack` pieces of `<hist> step 1: a_1 step 2: a_2 ...`: the newest min(history_len, shown) actions of a
    history `int32[H, K]` (as `push_history` keeps it), oldest first, numbered from 1. Used by both prompts (the
    VLM agent's and the expert's), so the two read one format."""
    if shown > space.max_steps:
        raise ValueError(f"history_pieces: shown={shown} past actions need step markers up to {shown}, but the "
                         f"TokenSpace has max_steps={space.max_steps}; show fewer or raise max_steps.")
    h = history.shape[0]
    lens = tokens_length(history)
    n = jnp.minimum(history_len, shown)
    first = history_len - n  # the rows in use are 0 .. history_len - 1
    pieces = [(space.ids("<hist>"), None)]
    for i in range(min(shown, h)):
        live = i < n
        j = i if shown >= h else jnp.clip(first + i, 0, h - 1)  # every row fits: static rows
        pieces.append((jnp.reshape(space.step(i + 1), (1,)), live.astype(jnp.int32)))
        pieces.append((history[j], jnp.where(live, lens[j], 0)))
    return pieces


# ------------------------------------------------------------------------------------------ command matching
def fallback_candidates(step_tokens, step_len, ct, cl, admissible, m: int):
    """int32[m]: the admissible command ids most like what a model said (the most tokens of its first step found
    in the command's text; ties, and any room left, by id; inadmissible ids last). With a large, state-dependent
    command space (ALFWorld: look, inventory and the `go to`s come first by id) the first m admissible ids would
    leave out the `take` or `put` the LM was trying to say."""
    k = ct.shape[-1]
    said = jnp.where(jnp.arange(step_tokens.shape[0]) < step_len, step_tokens, -1)
    in_cmd = jnp.where(jnp.arange(k)[None] < cl[:, None], ct, -2)  # [A, K]
    overlap = jnp.sum(jnp.any(in_cmd[:, :, None] == said[None, None, :], axis=2), axis=1)  # [A]
    score = jnp.where(admissible, overlap, -1)
    return jnp.argsort(-score, stable=True)[:m].astype(jnp.int32)
