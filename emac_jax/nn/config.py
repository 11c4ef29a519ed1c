"""Configurations of the VLM's parts: frozen (hashable) dataclasses, so they can be static arguments of `jit`."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp

__all__ = ["ViTConfig", "QFormerConfig", "DecoderConfig", "VLMConfig", "REMAT_POLICIES", "ATTENTION_IMPLS"]

REMAT_POLICIES = ("none", "full", "dots", "dots_no_batch")
ROPE_SCALINGS = ("none", "linear", "llama3")
ATTENTION_IMPLS = ("xla", "cudnn")
_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}


def dtype_of(name: str) -> Any:
    if name not in _DTYPES:
        raise ValueError(f"unknown dtype {name!r}; valid: {', '.join(_DTYPES)}.")
    return _DTYPES[name]


def _positive(cls: str, **values: int) -> None:
    for key, v in values.items():
        if not isinstance(v, int) or v <= 0:
            raise ValueError(f"{cls}.{key} must be a positive int (got {v!r}).")


def _common(cls: str, dtype: str, param_dtype: str, remat: str, attention_impl: str = "xla") -> None:
    dtype_of(dtype)
    dtype_of(param_dtype)
    if remat not in REMAT_POLICIES:
        raise ValueError(f"{cls}.remat={remat!r}; valid: {', '.join(REMAT_POLICIES)}.")
    if attention_impl not in ATTENTION_IMPLS:
        raise ValueError(f"{cls}.attention_impl={attention_impl!r}; valid: {', '.join(ATTENTION_IMPLS)}.")


@dataclasses.dataclass(frozen=True)
class ViTConfig:
    """A pre-LN Vision Transformer (CLIP/EVA style: class token, learned positions, final LayerNorm)."""

    image_size: int = 224
    patch_size: int = 14
    width: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_dim: int = 4096
    layer_norm_eps: float = 1e-6
    dtype: str = "float32"
    param_dtype: str = "float32"
    remat: str = "none"

    def __post_init__(self):
        _positive("ViTConfig", image_size=self.image_size, patch_size=self.patch_size, width=self.width,
                  depth=self.depth, num_heads=self.num_heads, mlp_dim=self.mlp_dim)
        if self.image_size % self.patch_size:
            raise ValueError(f"ViTConfig: image_size={self.image_size} is not a multiple of "
                             f"patch_size={self.patch_size}.")
        if self.width % self.num_heads:
            raise ValueError(f"ViTConfig: width={self.width} is not divisible by num_heads={self.num_heads}.")
        _common("ViTConfig", self.dtype, self.param_dtype, self.remat)

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2


@dataclasses.dataclass(frozen=True)
class QFormerConfig:
    """BLIP-2's Q-Former without text input: learned queries, self-attention, cross-attention to image features
    in every `cross_attention_freq`-th layer (layers 0, freq, 2 freq, ...), BERT's post-LN layout."""

    num_queries: int = 32
    width: int = 768
    depth: int = 12
    num_heads: int = 12
    mlp_dim: int = 3072
    cross_attention_freq: int = 2
    encoder_width: int = 1024
    layer_norm_eps: float = 1e-12
    dtype: str = "float32"
    param_dtype: str = "float32"
    remat: str = "none"

    def __post_init__(self):
        _positive("QFormerConfig", num_queries=self.num_queries, width=self.width, depth=self.depth,
                  num_heads=self.num_heads, mlp_dim=self.mlp_dim, cross_attention_freq=self.cross_attention_freq,
                  encoder_width=self.encoder_width)
        if self.width % self.num_heads:
            raise ValueError(f"QFormerConfig: width={self.width} is not divisible by num_heads={self.num_heads}.")
        _common("QFormerConfig", self.dtype, self.param_dtype, self.remat)


@dataclasses.dataclass(frozen=True)
class DecoderConfig:
    """A Llama-compatible decoder: RMSNorm, rotary embeddings, SwiGLU, grouped-query attention.

    `max_len` bounds positions and KV-cache sizes. `dtype` is the compute dtype; `param_dtype` the stored one.
    `rope_scaling` rescales the rotary frequencies as Hugging Face's rope types of the same names do: "linear"
    divides them by `rope_factor`; "llama3" (Llama 3.1+) divides the low ones by `rope_factor` and blends the middle
    band, set by `rope_low_freq_factor`, `rope_high_freq_factor` and `rope_original_max_len`.
    `attention_impl="cudnn"` uses cuDNN's fused (flash) attention on GPUs for full forward passes, which takes the
    padding as per-row lengths: the `attention_mask` must then be right-padded (as training batches are). Cached
    decoding always uses the XLA path.
    """

    vocab_size: int = 32000
    dim: int = 4096
    num_layers: int = 32
    num_heads: int = 32
    num_kv_heads: int = 32
    head_dim: int = 0  # 0: dim // num_heads
    mlp_dim: int = 11008
    max_len: int = 2048
    rope_theta: float = 10000.0
    rope_scaling: str = "none"
    rope_factor: float = 1.0
    rope_low_freq_factor: float = 1.0
    rope_high_freq_factor: float = 4.0
    rope_original_max_len: int = 8192
    norm_eps: float = 1e-6
    tie_embeddings: bool = False
    dtype: str = "float32"
    param_dtype: str = "float32"
    remat: str = "none"
    attention_impl: str = "xla"

    def __post_init__(self):
        _positive("DecoderConfig", vocab_size=self.vocab_size, dim=self.dim, num_layers=self.num_layers,
                  num_heads=self.num_heads, num_kv_heads=self.num_kv_heads, mlp_dim=self.mlp_dim,
                  max_len=self.max_len)
        if self.num_heads % self.num_kv_heads:
            raise ValueError(f"DecoderConfig: num_heads={self.num_heads} is not a multiple of "
                             f"num_kv_heads={self.num_kv_heads} (grouped-query attention needs it).")
        if not self.head_dim and self.dim % self.num_heads:
            raise ValueError(f"DecoderConfig: dim={self.dim} is not divisible by num_heads={self.num_heads}; "
                             "set head_dim explicitly.")
        if self.resolved_head_dim % 2:
            raise ValueError(f"DecoderConfig: head_dim={self.resolved_head_dim} must be even (rotary embeddings).")
        if self.rope_scaling not in ROPE_SCALINGS:
            raise ValueError(f"DecoderConfig.rope_scaling={self.rope_scaling!r}; valid: {', '.join(ROPE_SCALINGS)}.")
        if self.rope_scaling == "llama3" and not self.rope_high_freq_factor > self.rope_low_freq_factor:
            raise ValueError("DecoderConfig: rope_high_freq_factor must exceed rope_low_freq_factor (llama3 RoPE).")
        _common("DecoderConfig", self.dtype, self.param_dtype, self.remat, self.attention_impl)

    @property
    def resolved_head_dim(self) -> int:
        return self.head_dim or self.dim // self.num_heads


@dataclasses.dataclass(frozen=True)
class VLMConfig:
    """ViT -> Q-Former -> projection (Dense, the only part EMAC+ trains) -> DecoderLM."""

    vit: ViTConfig = ViTConfig()
    qformer: QFormerConfig = QFormerConfig()
    lm: DecoderConfig = DecoderConfig()

    def __post_init__(self):
        if self.qformer.encoder_width != self.vit.width:
            raise ValueError(f"VLMConfig: qformer.encoder_width={self.qformer.encoder_width} must equal "
                             f"vit.width={self.vit.width}.")
        if self.qformer.num_queries + 1 > self.lm.max_len:
            raise ValueError(f"VLMConfig: lm.max_len={self.lm.max_len} leaves no room for text after "
                             f"{self.qformer.num_queries} visual tokens.")
