"""Building observation token sequences inside jit: lists of entities and concatenation of variable-length parts.

All functions are pure, for one environment (vmap for batches), and never branch on traced values: a list is
compacted with a cumulative sum and read back with gathers; parts are concatenated by computing, for each output
position, which part it falls in.
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["render_list", "assemble", "pad_to"]


def render_list(name, num, indef, mask, *, width, sep: int, last_sep: int, empty: int, join: int, max_tokens: int,
                repeat: int = 1):
    """The grammar's `[a X, a Y, and a Z]` list (or `nothing`), as tokens.

    Args:
      name, num, indef: int32[C] name, number and indefinite-article tokens of the C candidates, in list order.
      mask: bool[C], which candidates are listed, or int32[C] counts in [0, repeat]: candidate c is listed mask[c]
        times in a row.
      width: 5 for `a X 1` items (article, join, name, number, separator) or 3 for `X 1` items (no other value):
        int32[], or a Python int when it is known (a static 5 makes fewer items).
      sep, last_sep, empty, join: token ids of ", ", ", and ", "nothing", " ".
      max_tokens: static length of the output buffer.
      repeat: static bound on the counts in `mask` (1 for a bool mask).
    Returns:
      tokens int32[max_tokens] (0-padded) and length int32[] (which may exceed max_tokens: the caller flags it).
    """
    c = mask.shape[0]
    static_width = width if isinstance(width, int) else None
    n_items = max_tokens // (static_width or 3) + 1
    cnt = mask.astype(jnp.int32)
    ends = jnp.cumsum(cnt)
    n = ends[-1] if c else jnp.int32(0)
    fields = jnp.stack([name, num, indef], axis=1).astype(jnp.int32)  # [C, 3]
    if repeat == 1:  # item k is the candidate of rank k: scatter its fields to row k
        slot = jnp.where(mask, ends - 1, n_items)
        tab = jnp.zeros((n_items, 3), jnp.int32).at[slot].set(fields, mode="drop")
    else:  # item k is the candidate c with ends[c - 1] <= k < ends[c]: the count of runs ending at or before k
        runs = jnp.zeros((n_items,), jnp.int32).at[ends].add(1, mode="drop")
        item = jnp.minimum(jnp.cumsum(runs), max(c - 1, 0))
        tab = jnp.zeros((n_items, 3), jnp.int32).at[jnp.arange(n_items)].set(fields[item])
    # The item table comes out of a scatter, which XLA never fuses into its consumers: the position-level reads
    # below are loads, where a gathered table would be re-gathered for each of the max_tokens positions.
    # Tokens item by item, flattened: position q of a width-w list is token q % w of item q // w, and
    # n_items * w > max_tokens, so the first max_tokens cover every position.
    k = jnp.arange(n_items)
    sep_k = jnp.where(k == n - 2, last_sep, sep)
    nm, nu, ind = tab[:, 0], tab[:, 1], tab[:, 2]
    tok5 = jnp.stack([ind, jnp.full_like(ind, join), nm, nu, sep_k], axis=1).reshape(-1)[:max_tokens]
    if static_width == 5:
        tok = tok5
    else:
        tok3 = jnp.stack([nm, nu, sep_k], axis=1).reshape(-1)[:max_tokens]
        tok = jnp.where(width == 5, tok5, tok3)
    q = jnp.arange(max_tokens)
    length = jnp.where(n > 0, n * width - 1, 1)
    tok = jnp.where(n > 0, tok, jnp.where(q == 0, empty, 0))
    tok = jnp.where(q < length, tok, 0)
    return tok.astype(jnp.int32), length.astype(jnp.int32)


def assemble(parts, max_tokens: int):
    """Concatenates variable-length parts into one buffer.

    Args:
      parts: sequence of (tokens int32[K_i], length int32[]) with length <= K_i.
      max_tokens: static output length.
    Returns:
      tokens int32[max_tokens] (0-padded), total length int32[] (may exceed max_tokens: the caller flags it).
    """
    flat = jnp.concatenate([t for t, _ in parts])
    sizes = [t.shape[0] for t, _ in parts]
    bases = jnp.asarray([sum(sizes[:i]) for i in range(len(sizes))], jnp.int32)
    lens = jnp.stack([jnp.asarray(n, jnp.int32) for _, n in parts])
    ends = jnp.cumsum(lens)
    starts = ends - lens
    q = jnp.arange(max_tokens)
    which = jnp.sum(q[:, None] >= ends[None, :], axis=1)
    which_c = jnp.minimum(which, len(parts) - 1)
    src = bases[which_c] + q - starts[which_c]
    tok = jnp.where(which < len(parts), flat[jnp.clip(src, 0, flat.shape[0] - 1)], 0)
    return tok.astype(jnp.int32), ends[-1]


def pad_to(tokens, size: int):
    """int32[size] from a static-length token array (size >= len)."""
    return jnp.pad(tokens, (0, size - tokens.shape[0]))

