"""A Llama-compatible decoder LM with a functional KV cache that works inside `jit`.

Layout and names follow Hugging Face's `LlamaForCausalLM` so that real checkpoints map onto them:
`embed_tokens`, `layers/{input_layernorm, self_attn/{q,k,v,o}_proj, post_attention_layernorm,
mlp/{gate,up,down}_proj}`, `norm`, `lm_head`. The layers are one `nn.scan` (parameters stacked on a leading
layer axis), which keeps compile time flat in depth.

Padding convention: pass `attention_mask` (bool[B, T], False on padding). Rotary positions count only real tokens
(`cumsum(mask) - 1`), so left-padded prompts (what batched generation wants) and right-padded training sequences
both work. The KV cache is a pytree (`KVCache`) threaded through calls:

    cache = init_cache(config, batch=B, max_len=S)
    logits, cache = model.apply(v, prompt, prompt_mask, cache=cache)     # prefill: writes T slots
    logits, cache = model.apply(v, next_token[:, None], cache=cache)      # decode: writes 1 slot
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from emac_jax import checks
from emac_jax.lora import COLLECTION as _LORA
from emac_jax.nn.config import DecoderConfig
from emac_jax.nn.layers import dtypes, maybe_remat

__all__ = ["DecoderLM", "KVCache", "init_cache", "RMSNorm", "rotary", "rope_inv_freq"]


@struct.dataclass
class KVCache:
    """Keys and values of every layer for `S` slots.

    Attributes:
      k, v: float[L, B, S, H_kv, Dh].
      mask: bool[B, S], slots that hold a real (non-padding) token.
      index: int32[], the next slot to write (the same for every row).
      positions: int32[B], the rotary position of each row's next real token.
    """

    k: jax.Array
    v: jax.Array
    mask: jax.Array
    index: jax.Array
    positions: jax.Array

    @property
    def max_len(self) -> int:
        return self.k.shape[2]

    def repeat(self, n: int) -> "KVCache":
        """Each row repeated `n` times (row b -> rows b*n .. b*n + n - 1), e.g. for beam search."""
        rep = lambda x, axis: jnp.repeat(x, n, axis=axis)  # noqa: E731
        return self.replace(k=rep(self.k, 1), v=rep(self.v, 1), mask=rep(self.mask, 0),
                            positions=rep(self.positions, 0))

    def gather(self, rows: jax.Array) -> "KVCache":
        """Rows reordered: new row i = old row `rows[i]` (`rows: int32[B']`)."""
        return self.replace(k=self.k[:, rows], v=self.v[:, rows], mask=self.mask[rows],
                            positions=self.positions[rows])


def init_cache(config: DecoderConfig, batch: int, max_len: int | None = None, dtype: Any = None) -> KVCache:
    """An empty cache for `batch` rows and `max_len` slots (default: `config.max_len`)."""
    max_len = config.max_len if max_len is None else max_len
    if max_len > config.max_len:
        raise ValueError(f"init_cache: max_len={max_len} exceeds the model's max_len={config.max_len}.")
    dtype = dtypes(config)[0] if dtype is None else dtype
    shape = (config.num_layers, batch, max_len, config.num_kv_heads, config.resolved_head_dim)
    return KVCache(
        k=jnp.zeros(shape, dtype), v=jnp.zeros(shape, dtype), mask=jnp.zeros((batch, max_len), bool),
        index=jnp.zeros((), jnp.int32), positions=jnp.zeros((batch,), jnp.int32),
    )


class RMSNorm(nn.Module):
    """`x / rms(x) * weight`, computed in float32 (Llama)."""

    eps: float = 1e-6
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        weight = self.param("weight", nn.initializers.ones, (x.shape[-1],), self.param_dtype)
        x32 = x.astype(jnp.float32)
        x32 = x32 * jax.lax.rsqrt(jnp.mean(x32 * x32, axis=-1, keepdims=True) + self.eps)
        return (x32 * weight.astype(jnp.float32)).astype(self.dtype)


def rope_inv_freq(cfg: DecoderConfig) -> jax.Array:
    """float32[head_dim / 2]: the rotary frequencies, with `cfg.rope_scaling` applied (as Hugging Face does)."""
    d = cfg.resolved_head_dim
    inv_freq = 1.0 / (cfg.rope_theta ** (jnp.arange(0, d, 2, dtype=jnp.float32) / d))
    if cfg.rope_scaling == "linear":
        return inv_freq / cfg.rope_factor
    if cfg.rope_scaling == "llama3":
        factor, low, high, old = (cfg.rope_factor, cfg.rope_low_freq_factor, cfg.rope_high_freq_factor,
                                  cfg.rope_original_max_len)
        wavelen = 2 * jnp.pi / inv_freq
        scaled = jnp.where(wavelen > old / low, inv_freq / factor, inv_freq)
        smooth = (old / wavelen - low) / (high - low)
        smoothed = (1 - smooth) * scaled / factor + smooth * scaled
        medium = (wavelen >= old / high) & (wavelen <= old / low)
        return jnp.where(medium, smoothed, scaled)
    return inv_freq


def rotary(x: jax.Array, positions: jax.Array, theta: float, inv_freq: jax.Array | None = None) -> jax.Array:
    """Rotary embedding, Hugging Face Llama's `rotate_half` layout. `x: [B, T, H, D]`, `positions: int[B, T]`.

    `inv_freq: float[D / 2]` overrides the frequencies `theta ** (-2i / D)` (see `rope_inv_freq`)."""
    d = x.shape[-1]
    if inv_freq is None:
        inv_freq = 1.0 / (theta ** (jnp.arange(0, d, 2, dtype=jnp.float32) / d))
    angles = positions.astype(jnp.float32)[..., None] * inv_freq  # [B, T, D/2]
    angles = jnp.concatenate([angles, angles], axis=-1)[:, :, None, :]
    x32 = x.astype(jnp.float32)
    half = jnp.concatenate([-x32[..., d // 2:], x32[..., : d // 2]], axis=-1)
    return (x32 * jnp.cos(angles) + half * jnp.sin(angles)).astype(x.dtype)


class SelfAttention(nn.Module):
    config: DecoderConfig

    @nn.compact
    def __call__(self, x, positions, mask, lengths, layer_kv, cache_index):
        cfg = self.config
        dtype, pdtype = dtypes(cfg)
        b, t, _ = x.shape
        hd = cfg.resolved_head_dim

        def proj(name, heads):
            y = nn.Dense(heads * hd, use_bias=False, dtype=dtype, param_dtype=pdtype, name=name)(x)
            return y.reshape(b, t, heads, hd)

        inv_freq = rope_inv_freq(cfg)
        q = rotary(proj("q_proj", cfg.num_heads), positions, cfg.rope_theta, inv_freq)
        k = rotary(proj("k_proj", cfg.num_kv_heads), positions, cfg.rope_theta, inv_freq)
        v = proj("v_proj", cfg.num_kv_heads)
        if layer_kv is not None:
            ck, cv = layer_kv
            ck = jax.lax.dynamic_update_slice(ck, k.astype(ck.dtype), (0, cache_index, 0, 0))
            cv = jax.lax.dynamic_update_slice(cv, v.astype(cv.dtype), (0, cache_index, 0, 0))
            k, v, new_kv = ck.astype(dtype), cv.astype(dtype), (ck, cv)
        else:
            new_kv = None
        if cfg.attention_impl == "cudnn" and layer_kv is None:
            # cuDNN's fused attention takes causality and right padding as lengths, not as a dense mask.
            out = jax.nn.dot_product_attention(q, k, v, is_causal=True, query_seq_lengths=lengths,
                                               key_value_seq_lengths=lengths, implementation="cudnn")
        else:
            out = jax.nn.dot_product_attention(q, k, v, mask=mask)
        out = out.reshape(b, t, cfg.num_heads * hd)
        return nn.Dense(cfg.dim, use_bias=False, dtype=dtype, param_dtype=pdtype, name="o_proj")(out), new_kv


class MLP(nn.Module):
    config: DecoderConfig

    @nn.compact
    def __call__(self, x):
        cfg = self.config
        dtype, pdtype = dtypes(cfg)
        dense = lambda n, name: nn.Dense(n, use_bias=False, dtype=dtype, param_dtype=pdtype, name=name)  # noqa
        return dense(cfg.dim, "down_proj")(nn.silu(dense(cfg.mlp_dim, "gate_proj")(x)) * dense(cfg.mlp_dim,
                                                                                            "up_proj")(x))


class DecoderLayer(nn.Module):
    """Pre-norm Llama layer. Scan-shaped: `(x, layer_kv) -> (x, new_layer_kv)`."""

    config: DecoderConfig

    @nn.compact
    def __call__(self, x, layer_kv, positions, mask, lengths, cache_index):
        cfg = self.config
        dtype, pdtype = dtypes(cfg)
        h = RMSNorm(cfg.norm_eps, dtype, pdtype, name="input_layernorm")(x)
        attn, new_kv = SelfAttention(cfg, name="self_attn")(h, positions, mask, lengths, layer_kv, cache_index)
        x = x + attn
        h = RMSNorm(cfg.norm_eps, dtype, pdtype, name="post_attention_layernorm")(x)
        return x + MLP(cfg, name="mlp")(h), new_kv


class DecoderLM(nn.Module):
    """Causal LM. `__call__(tokens, attention_mask=None, *, inputs_embeds=None, cache=None) -> (logits, cache)`.

    Args (to `__call__`):
      tokens: int[B, T], or None when `inputs_embeds` is given.
      attention_mask: bool[B, T], False on padding (default: all True).
      inputs_embeds: float[B, T, dim], used instead of embedding `tokens` (e.g. visual tokens + prompt).
      cache: a `KVCache` to extend (incremental decoding), or None (a full forward pass).

    Returns:
      `(logits: float32[B, T, vocab], cache)`: the updated cache, or None when none was given.
    """

    config: DecoderConfig

    def setup(self):
        cfg = self.config
        dtype, pdtype = dtypes(cfg)
        self.embed_tokens = nn.Embed(cfg.vocab_size, cfg.dim, dtype=dtype, param_dtype=pdtype,
                                     embedding_init=nn.initializers.normal(0.02))
        layer = maybe_remat(DecoderLayer, cfg.remat)
        self.layers = nn.scan(
            layer,
            variable_axes={"params": 0, _LORA: 0},
            split_rngs={"params": True, "lora_dropout": True},
            in_axes=(0, nn.broadcast, nn.broadcast, nn.broadcast, nn.broadcast),
            out_axes=0,
            length=cfg.num_layers,
        )(cfg)
        self.norm = RMSNorm(cfg.norm_eps, dtype, pdtype)
        if not cfg.tie_embeddings:
            self.lm_head = nn.Dense(cfg.vocab_size, use_bias=False, dtype=dtype, param_dtype=pdtype)

    def embed(self, tokens):
        """int[B, T] -> float[B, T, dim]. Raises on non-integer tokens."""
        checks.check_integer("DecoderLM.embed", "tokens", tokens, "int[B, T]")
        return self.embed_tokens(tokens)

    def __call__(self, tokens=None, attention_mask=None, *, inputs_embeds=None, cache: KVCache | None = None):
        cfg = self.config
        fn = "DecoderLM"
        if (tokens is None) == (inputs_embeds is None):
            raise ValueError(f"{fn}: pass exactly one of `tokens` (int[B, T]) and `inputs_embeds` (float[B, T, D]).")
        if inputs_embeds is None:
            checks.check_rank(fn, "tokens", tokens, 2, "int[B, T]")
            x = self.embed(tokens)
        else:
            checks.check_rank(fn, "inputs_embeds", inputs_embeds, 3, "float[B, T, dim]")
            if inputs_embeds.shape[-1] != cfg.dim:
                raise ValueError(f"{fn}: `inputs_embeds` has width {inputs_embeds.shape[-1]}; expected "
                                 f"dim={cfg.dim} (float[B, T, dim]).")
            x = inputs_embeds.astype(dtypes(cfg)[0])
        b, t = x.shape[:2]
        if attention_mask is None:
            attention_mask = jnp.ones((b, t), bool)
        checks.check_shape(fn, "attention_mask", attention_mask, (b, t), "bool[B, T]", "the tokens' shape")
        attention_mask = attention_mask.astype(bool)
        steps = jnp.cumsum(attention_mask.astype(jnp.int32), axis=-1)

        if cache is None:
            if t > cfg.max_len:
                raise ValueError(f"{fn}: sequence length {t} exceeds max_len={cfg.max_len}; truncate the input "
                                 "or raise DecoderConfig.max_len.")
            positions = jnp.maximum(steps - 1, 0)
            causal = jnp.tril(jnp.ones((t, t), bool))
            mask = causal[None, None] & attention_mask[:, None, None, :]
            layer_kv, index = None, jnp.zeros((), jnp.int32)
        else:
            if t > cache.max_len:
                raise ValueError(f"{fn}: {t} new tokens do not fit a cache of {cache.max_len} slots.")
            if cache.k.shape[1] != b:
                raise ValueError(f"{fn}: the cache holds {cache.k.shape[1]} rows; the input has {b}.")
            index = cache.index
            positions = cache.positions[:, None] + jnp.maximum(steps - 1, 0)
            slot_mask = jax.lax.dynamic_update_slice(cache.mask, attention_mask, (0, index))
            slots = jnp.arange(cache.max_len)
            causal = slots[None, :] <= (index + jnp.arange(t))[:, None]  # [T, S]
            mask = causal[None, None] & slot_mask[:, None, None, :]
            layer_kv = (cache.k, cache.v)

        lengths = steps[:, -1].astype(jnp.int32)  # real tokens per row (the cuDNN path assumes right padding)
        x, new_kv = self.layers(x, layer_kv, positions, mask, lengths, index)
        x = self.norm(x)
        if cfg.tie_embeddings:
            logits = self.embed_tokens.attend(x)
        else:
            logits = self.lm_head(x)
        logits = logits.astype(jnp.float32)
        if cache is None:
            return logits, None
        new_cache = cache.replace(
            k=new_kv[0], v=new_kv[1], mask=slot_mask, index=index + t, positions=cache.positions + steps[:, -1]
        )
        return logits, new_cache
