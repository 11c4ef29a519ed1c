"""Jittable decoding: greedy, temperature sampling and beam search over any model with a KV cache.

The functions take the first next-token logits (from a prefill) and a `decode_fn(tokens: int32[B], cache) ->
(logits: float[B, V], cache)`, so the same code decodes the text-only expert (`DecoderLM`) and the VLM (visual
tokens + prompt in the prefill). `lm_generate` / `lm_beam_search` wrap them for a `DecoderLM`.

All loops are `lax.scan`s of fixed length `max_new_tokens`; after a row emits `eos_id` it emits `pad_id`.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from emac_jax import checks
from emac_jax.nn.decoder import DecoderLM, KVCache, init_cache

__all__ = ["sample", "beam_search", "lm_prefill", "lm_generate", "lm_beam_search"]

DecodeFn = Callable[[jax.Array, KVCache], tuple[jax.Array, KVCache]]


def _pick(logits, key, temperature: float, top_k: int | None):
    if temperature == 0.0:
        return jnp.argmax(logits, axis=-1).astype(jnp.int32)
    logits = logits.astype(jnp.float32) / temperature
    if top_k is not None:
        kth = jax.lax.top_k(logits, top_k)[0][..., -1:]
        logits = jnp.where(logits < kth, -jnp.inf, logits)
    return jax.random.categorical(key, logits, axis=-1).astype(jnp.int32)


def sample(
    first_logits: jax.Array,
    cache: KVCache,
    decode_fn: DecodeFn,
    *,
    max_new_tokens: int,
    key: jax.Array | None = None,
    temperature: float = 0.0,
    top_k: int | None = None,
    eos_id: int | None = None,
    pad_id: int = 0,
) -> tuple[jax.Array, jax.Array]:
    """Greedy (`temperature=0`) or temperature / top-k sampling.

    Args:
      first_logits: float[B, V], the logits that predict the first new token. cache: the cache after the prefill.
      decode_fn: `(int32[B], cache) -> (float[B, V], cache)`.
      max_new_tokens: N (static). key: needed when temperature > 0. eos_id: stops a row (the EOS is kept).

    Returns:
      `(tokens: int32[B, N], lengths: int32[B])`, lengths counting up to and including EOS.
    """
    if temperature < 0:
        raise ValueError(f"sample: temperature must be >= 0 (got {temperature}).")
    if temperature > 0 and key is None:
        raise ValueError("sample: temperature > 0 needs a PRNG `key`.")
    key = jax.random.key(0) if key is None else key
    b = first_logits.shape[0]
    keys = jax.random.split(key, max_new_tokens)
    eos = -1 if eos_id is None else eos_id

    def body(carry, step_key):
        logits, cache, done, length = carry
        tok = jnp.where(done, pad_id, _pick(logits, step_key, temperature, top_k))
        length = length + (~done).astype(jnp.int32)
        done = done | (tok == eos)
        logits, cache = decode_fn(tok, cache)
        return (logits, cache, done, length), tok

    init = (first_logits, cache, jnp.zeros((b,), bool), jnp.zeros((b,), jnp.int32))
    # The last decode_fn call is wasted work; it keeps the loop body uniform (one compiled step).
    (_, _, _, lengths), toks = jax.lax.scan(body, init, keys)
    return toks.T, lengths


def beam_search(
    first_logits: jax.Array,
    cache: KVCache,
    decode_fn: DecodeFn,
    *,
    beam_size: int,
    max_new_tokens: int,
    eos_id: int | None = None,
    pad_id: int = 0,
    length_penalty: float = 1.0,
) -> tuple[jax.Array, jax.Array]:
    """Beam search with `beam_size` live beams; finished beams stay in the beam and keep their score.

    Beams are ranked at the end by `sum log p / length ** length_penalty` (Hugging Face's convention; 0 disables
    length normalisation). With `beam_size=1` it is greedy decoding.

    Returns:
      `(tokens: int32[B, K, N], scores: float32[B, K])`, best beam first.
    """
    if beam_size < 1:
        raise ValueError(f"beam_search: beam_size must be >= 1 (got {beam_size}).")
    b, v = first_logits.shape
    k = beam_size
    if k > v:
        raise ValueError(f"beam_search: beam_size={k} exceeds the vocabulary ({v}).")
    eos = -1 if eos_id is None else eos_id
    logp0 = jax.nn.log_softmax(first_logits.astype(jnp.float32), axis=-1)
    scores, tok = jax.lax.top_k(logp0, k)  # [B, K]
    tok = tok.astype(jnp.int32)
    seqs = jnp.full((b, k, max_new_tokens), pad_id, jnp.int32).at[:, :, 0].set(tok)
    done = tok == eos
    lengths = jnp.ones((b, k), jnp.int32)
    cache = cache.repeat(k)
    finished_row = jnp.full((v,), -jnp.inf).at[pad_id].set(0.0)

    def body(carry, step):
        seqs, scores, tok, done, lengths, cache = carry
        logits, cache = decode_fn(tok.reshape(b * k), cache)
        logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1).reshape(b, k, v)
        logp = jnp.where(done[..., None], finished_row, logp)
        cand = (scores[..., None] + logp).reshape(b, k * v)
        scores, flat = jax.lax.top_k(cand, k)
        beam, tok = flat // v, (flat % v).astype(jnp.int32)
        gather = lambda x: jnp.take_along_axis(x, beam.reshape(b, k, *([1] * (x.ndim - 2))), axis=1)  # noqa
        seqs = gather(seqs).at[:, :, step].set(tok)
        was_done = gather(done)
        lengths = gather(lengths) + (~was_done).astype(jnp.int32)
        done = was_done | (tok == eos)
        cache = cache.gather((jnp.arange(b)[:, None] * k + beam).reshape(b * k))
        return (seqs, scores, tok, done, lengths, cache), None

    carry = (seqs, scores, tok, done, lengths, cache)
    if max_new_tokens > 1:
        carry, _ = jax.lax.scan(body, carry, jnp.arange(1, max_new_tokens))
    seqs, scores, _, _, lengths, _ = carry
    if length_penalty:
        scores = scores / lengths.astype(jnp.float32) ** length_penalty
    order = jnp.argsort(-scores, axis=-1)
    return jnp.take_along_axis(seqs, order[..., None], axis=1), jnp.take_along_axis(scores, order, axis=1)


def _check_prompt(fn, tokens, mask):
    shape = checks.check_rank(fn, "tokens", tokens, 2, "int[B, T]")
    checks.check_integer(fn, "tokens", tokens, "int[B, T]")
    if mask is not None:
        checks.check_shape(fn, "attention_mask", mask, shape, "bool[B, T]", "the shape of `tokens`")
    return shape


def lm_prefill(model: DecoderLM, params, tokens, attention_mask=None, *, cache_len: int, adapters=None):
    """Runs the prompt (left-padded: int[B, T], mask False on padding) into a fresh cache of `cache_len` slots.

    Returns `(first_logits: float32[B, V], cache, decode_fn)`. With `adapters` (LoRA), every call uses them.
    """
    from emac_jax.lora import with_lora  # local: lora imports nothing from nn

    b, t = _check_prompt("lm_prefill", tokens, attention_mask)
    if cache_len < t:
        raise ValueError(f"lm_prefill: cache_len={cache_len} is shorter than the prompt ({t} tokens).")
    apply = with_lora(model.apply)
    cache = init_cache(model.config, b, cache_len)
    logits, cache = apply(params, adapters, tokens, attention_mask, cache=cache)

    def decode_fn(tok, cache):
        logits, cache = apply(params, adapters, tok[:, None], cache=cache)
        return logits[:, -1], cache

    return logits[:, -1], cache, decode_fn


def lm_generate(model: DecoderLM, params, tokens, attention_mask=None, *, max_new_tokens: int, adapters=None,
                **kwargs):
    """`sample` from a DecoderLM after a left-padded prompt. Returns `(tokens: int32[B, N], lengths: int32[B])`."""
    first, cache, decode_fn = lm_prefill(model, params, tokens, attention_mask,
                                         cache_len=tokens.shape[1] + max_new_tokens, adapters=adapters)
    return sample(first, cache, decode_fn, max_new_tokens=max_new_tokens, **kwargs)


def lm_beam_search(model: DecoderLM, params, tokens, attention_mask=None, *, beam_size: int, max_new_tokens: int,
                   adapters=None, **kwargs):
    """`beam_search` from a DecoderLM. Returns `(tokens: int32[B, K, N], scores: float32[B, K])`."""
    first, cache, decode_fn = lm_prefill(model, params, tokens, attention_mask,
                                         cache_len=tokens.shape[1] + max_new_tokens, adapters=adapters)
    return beam_search(first, cache, decode_fn, beam_size=beam_size, max_new_tokens=max_new_tokens, **kwargs)
