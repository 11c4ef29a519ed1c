"""BLIP-2's Q-Former, query-only (EMAC+ removes InstructBLIP's instruction input to the Q-Former).

Learned query tokens pass through BERT-style post-LN layers: self-attention among the queries, cross-attention to
the image features in layers 0, f, 2f, ... (f = `cross_attention_freq`; BLIP-2 uses f = 2), then a GELU MLP.
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from emac_jax import checks
from emac_jax.nn.config import QFormerConfig
from emac_jax.nn.layers import MLP, Attention, dtypes

__all__ = ["QFormer", "QFormerLayer"]


class QFormerLayer(nn.Module):
    config: QFormerConfig
    has_cross_attention: bool

    @nn.compact
    def __call__(self, x, image_features):
        cfg = self.config
        dtype, pdtype = dtypes(cfg)

        def norm(name):
            return nn.LayerNorm(cfg.layer_norm_eps, dtype=dtype, param_dtype=pdtype, name=name)

        x = norm("self_attn_norm")(x + Attention(cfg.num_heads, dtype, pdtype, name="self_attn")(x))
        if self.has_cross_attention:
            cross = Attention(cfg.num_heads, dtype, pdtype, name="cross_attn")(x, image_features)
            x = norm("cross_attn_norm")(x + cross)
        return norm("mlp_norm")(x + MLP(cfg.mlp_dim, dtype, pdtype, name="mlp")(x))


class QFormer(nn.Module):
    """`image_features: float[B, N, encoder_width]` -> `float[B, num_queries, width]`."""

    config: QFormerConfig

    @nn.compact
    def __call__(self, image_features):
        cfg = self.config
        dtype, pdtype = dtypes(cfg)
        shape = checks.check_rank("QFormer", "image_features", image_features, 3, "float[B, N, encoder_width]")
        if shape[-1] != cfg.encoder_width:
            raise ValueError(f"QFormer: `image_features` has width {shape[-1]}; expected encoder_width="
                             f"{cfg.encoder_width} (float[B, N, encoder_width]).")
        queries = self.param("query_tokens", nn.initializers.normal(0.02), (1, cfg.num_queries, cfg.width), pdtype)
        x = jnp.broadcast_to(queries, (shape[0], cfg.num_queries, cfg.width)).astype(dtype)
        x = nn.LayerNorm(cfg.layer_norm_eps, dtype=dtype, param_dtype=pdtype, name="embed_norm")(x)
        feats = image_features.astype(dtype)
        for i in range(cfg.depth):
            x = QFormerLayer(cfg, i % cfg.cross_attention_freq == 0, name=f"layer_{i}")(x, feats)
        return x
