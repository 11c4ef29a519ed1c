"""Vision Transformer: patch embedding, class token, learned positions, pre-LN blocks (scanned), final LayerNorm."""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from emac_jax import checks
from emac_jax.lora import COLLECTION as _LORA
from emac_jax.nn.config import ViTConfig
from emac_jax.nn.layers import MLP, Attention, dtypes, maybe_remat

__all__ = ["ViT", "ViTBlock", "preprocess_image"]

# CLIP's normalisation (InstructBLIP's EVA-CLIP ViT uses the same constants).
_MEAN = jnp.array([0.48145466, 0.4578275, 0.40821073], jnp.float32)
_STD = jnp.array([0.26862954, 0.26130258, 0.27577711], jnp.float32)


def preprocess_image(image, image_size: int):
    """uint8[B, H, W, 3] (0..255) or float[B, H, W, 3] (0..1) -> normalised float32[B, H, W, 3].

    Raises a ValueError naming the expected shape when the image is not `[B, image_size, image_size, 3]`.
    """
    shape = checks.check_rank("ViT", "image", image, 4, "uint8 or float[B, H, W, 3]")
    checks.check_shape("ViT", "image", image, (shape[0], image_size, image_size, 3), "[B, H, W, 3]",
                        f"the config's image_size={image_size}")
    x = image.astype(jnp.float32)
    if jnp.issubdtype(image.dtype, jnp.integer):
        x = x / 255.0
    return (x - _MEAN) / _STD


class ViTBlock(nn.Module):
    """Pre-LN block: `x + attn(LN(x))`, then `x + mlp(LN(x))`. Scan-shaped: returns `(x, None)`."""

    config: ViTConfig

    @nn.compact
    def __call__(self, x, _):
        cfg = self.config
        dtype, pdtype = dtypes(cfg)
        h = nn.LayerNorm(cfg.layer_norm_eps, dtype=dtype, param_dtype=pdtype, name="norm1")(x)
        x = x + Attention(cfg.num_heads, dtype, pdtype, name="attn")(h)
        h = nn.LayerNorm(cfg.layer_norm_eps, dtype=dtype, param_dtype=pdtype, name="norm2")(x)
        x = x + MLP(cfg.mlp_dim, dtype, pdtype, name="mlp")(h)
        return x, None


class ViT(nn.Module):
    """`image: uint8 or float[B, S, S, 3]` -> `float[B, 1 + (S / patch)^2, width]` (class token first)."""

    config: ViTConfig

    @nn.compact
    def __call__(self, image):
        cfg = self.config
        dtype, pdtype = dtypes(cfg)
        x = preprocess_image(image, cfg.image_size).astype(dtype)
        p = cfg.patch_size
        x = nn.Conv(cfg.width, (p, p), strides=(p, p), padding="VALID", dtype=dtype, param_dtype=pdtype,
                    name="patch_embed")(x)
        b = x.shape[0]
        x = x.reshape(b, -1, cfg.width)
        cls = self.param("cls_token", nn.initializers.normal(0.02), (1, 1, cfg.width), pdtype)
        x = jnp.concatenate([jnp.broadcast_to(cls, (b, 1, cfg.width)).astype(dtype), x], axis=1)
        pos = self.param("pos_embed", nn.initializers.normal(0.02), (1, x.shape[1], cfg.width), pdtype)
        x = x + pos.astype(dtype)
        block = maybe_remat(ViTBlock, cfg.remat)
        x, _ = nn.scan(
            block,
            variable_axes={"params": 0, _LORA: 0},
            split_rngs={"params": True},
            length=cfg.depth,
            metadata_params={nn.PARTITION_NAME: "layers"},
        )(cfg, name="blocks")(x, None)
        return nn.LayerNorm(cfg.layer_norm_eps, dtype=dtype, param_dtype=pdtype, name="post_layernorm")(x)
