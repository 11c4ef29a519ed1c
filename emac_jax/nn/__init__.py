"""Flax linen modules of EMAC+ with explicit parameter pytrees (pure `init` / `apply`).

`ViT`, `QFormer`, `DecoderLM` (Llama-compatible, KV cache), `VLM` (ViT -> Q-Former -> projection -> LM), jittable
decoding (`sample`, `beam_search`) and size presets (`get_preset("tiny" | "small" | "paper")`).
"""

from emac_jax.nn.config import DecoderConfig, QFormerConfig, ViTConfig, VLMConfig
from emac_jax.nn.decoder import DecoderLM, KVCache, init_cache
from emac_jax.nn.generate import beam_search, lm_beam_search, lm_generate, lm_prefill, sample
from emac_jax.nn.presets import PRESETS, get_preset, lm_flops_per_token, param_counts, vision_flops_per_image
from emac_jax.nn.qformer import QFormer
from emac_jax.nn.vit import ViT
from emac_jax.nn.vlm import (
    PROJECTION,
    VLM,
    init_vlm,
    vlm_beam_search,
    vlm_generate,
    vlm_prefill,
    vlm_sequence_logprobs,
)

__all__ = [
    "DecoderConfig", "QFormerConfig", "ViTConfig", "VLMConfig",
    "DecoderLM", "KVCache", "init_cache",
    "beam_search", "lm_beam_search", "lm_generate", "lm_prefill", "sample",
    "PRESETS", "get_preset", "lm_flops_per_token", "param_counts", "vision_flops_per_image",
    "QFormer", "ViT",
    "PROJECTION", "VLM", "init_vlm", "vlm_beam_search", "vlm_generate", "vlm_prefill", "vlm_sequence_logprobs",
]
