"""Boolean relations packed 32 to a word, and the few operations the rules need on them (pure, jittable).

A relation bool[..., N] (objects x receptacles, say) is held as uint32[..., ceil(N / 32)]: bit j of row i is
word j // 32, bit j % 32. Reading one column, a few columns, or setting one bit then touches W = ceil(N / 32) words
per row with elementwise selects and shifts, where the bool form needs a gather per element (which XLA's CPU backend
runs one element at a time) or a scatter; and a batch of states is 8x smaller.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = ["num_words", "pack", "pack_np", "unpack", "column", "columns", "columns_t", "assign", "any_in", "count_in",
           "first_set"]

_U1 = np.uint32(1)


def num_words(n: int) -> int:
    """Words that hold n bits."""
    return max(1, -(-int(n) // 32))


def pack(mask):
    """bool[..., N] -> uint32[..., num_words(N)] (bit j in word j // 32, position j % 32)."""
    mask = jnp.asarray(mask, bool)
    n = mask.shape[-1]
    w = num_words(n)
    pad = [(0, 0)] * (mask.ndim - 1) + [(0, w * 32 - n)]
    m = jnp.pad(mask, pad).reshape(*mask.shape[:-1], w, 32).astype(jnp.uint32)
    return jnp.sum(m << jnp.arange(32, dtype=jnp.uint32), axis=-1, dtype=jnp.uint32)


def pack_np(mask) -> np.ndarray:
    """`pack` on the host (numpy), for load-time tables."""
    mask = np.asarray(mask, bool)
    n = mask.shape[-1]
    w = num_words(n)
    padded = np.zeros(mask.shape[:-1] + (w * 32,), bool)
    padded[..., :n] = mask
    return np.ascontiguousarray(np.packbits(padded, axis=-1, bitorder="little")).view("<u4").astype(np.uint32)


def unpack(words, n: int):
    """uint32[..., W] -> bool[..., n] (n <= 32 W)."""
    b = (words[..., :, None] >> jnp.arange(32, dtype=jnp.uint32)) & _U1
    return b.reshape(*words.shape[:-1], words.shape[-1] * 32)[..., :n].astype(bool)


def _word(words, k):
    """words[..., k] for an int array k that broadcasts against words[..., 0], by selects over the W words."""
    if words.shape[-1] == 1:
        return jnp.broadcast_to(words[..., 0], jnp.broadcast_shapes(words.shape[:-1], jnp.shape(k)))
    out = words[..., 0]   # no explicit broadcast: `where` broadcasts inside one fusion (an explicit one costs 2x)
    for i in range(1, words.shape[-1]):
        out = jnp.where(k == i, words[..., i], out)
    return out


def column(words, j):
    """bool[...]: bit j (int32[], traced or not) of every row of uint32[..., W]."""
    j = jnp.asarray(j, jnp.int32)
    return ((_word(words, j >> 5) >> (j & 31).astype(jnp.uint32)) & _U1).astype(bool)


def columns(words, js):
    """bool[..., K]: bits js (int32[K]) of every row of uint32[..., W]."""
    js = jnp.asarray(js, jnp.int32)
    w = _word(words[..., None, :], js >> 5)
    return ((w >> (js & 31).astype(jnp.uint32)) & _U1).astype(bool)


def columns_t(words, js):
    """bool[K, N]: bits js (int32[K]) of every row of uint32[N, W], one output row per bit (`columns(...).T`, built
    in that order so that the inner loop runs over the N rows)."""
    js = jnp.asarray(js, jnp.int32)
    w = _word(words[None, :, :], (js >> 5)[:, None])
    return ((w >> (js & 31).astype(jnp.uint32)[:, None]) & _U1).astype(bool)


def assign(words, i, j, value, active=True):
    """uint32[R, W] with bit (row i, column j) set to `value` where `active` (bools, traced or not); unchanged
    elsewhere. Elementwise over the R x W words (no scatter)."""
    j = jnp.asarray(j, jnp.int32)
    hit = (jnp.arange(words.shape[0])[:, None] == i) & (jnp.arange(words.shape[1])[None, :] == (j >> 5))
    m = jnp.where(hit & active, _U1 << (j & 31).astype(jnp.uint32), jnp.uint32(0))
    return jnp.where(value, words | m, words & ~m)


def any_in(words, sel):
    """bool[...]: each row of uint32[..., W] has a bit in the packed selection uint32[W]."""
    return jnp.any((words & sel) != 0, axis=-1)


def count_in(words, sel):
    """int32[...]: how many of each row's bits lie in the packed selection uint32[W]."""
    return jnp.sum(jnp.bitwise_count(words & sel).astype(jnp.int32), axis=-1)


def first_set(words, k: int):
    """(int32[k] indices, bool[k] found) of the first k set bits of uint32[W], in increasing order (the index
    of a missing one is 0). A few scalar word operations per bit: no prefix sum over the bits."""
    idx, found = [], []
    w = words
    lanes = jnp.arange(words.shape[-1])
    for _ in range(k):
        nz = w != 0
        i = jnp.argmax(nz)                                  # first nonzero word
        word = _word(w, i)
        low = word & (~word + _U1)                          # its lowest set bit
        pos = jnp.bitwise_count(low - _U1).astype(jnp.int32)
        any_ = jnp.any(nz)
        idx.append(jnp.where(any_, i.astype(jnp.int32) * 32 + pos, 0))
        found.append(any_)
        w = jnp.where(lanes == i, w & ~low, w)
    return jnp.stack(idx), jnp.stack(found)
