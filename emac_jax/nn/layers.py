"""Building blocks shared by the ViT and the Q-Former: multi-head attention and a GELU MLP; remat policies."""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from emac_jax.nn.config import dtype_of

__all__ = ["Attention", "MLP", "remat_policy", "maybe_remat"]


def remat_policy(name: str):
    """The `jax.checkpoint` policy for a config's `remat` value (None for "none" and "full")."""
    return {
        "none": None,
        "full": None,
        "dots": jax.checkpoint_policies.checkpoint_dots,
        "dots_no_batch": jax.checkpoint_policies.checkpoint_dots_with_no_batch_dims,
    }[name]


def maybe_remat(module_cls, remat: str, static_argnums: tuple[int, ...] = ()):
    """`nn.remat(module_cls)` with the named policy, or the class itself for remat="none"."""
    if remat == "none":
        return module_cls
    return nn.remat(module_cls, policy=remat_policy(remat), prevent_cse=False, static_argnums=static_argnums)


class Attention(nn.Module):
    """Multi-head attention with `query`/`key`/`value`/`out` Dense projections (BERT / ViT naming).

    `x: float[B, T, D]` attends to `context: float[B, S, Dc]` (default: `x`). `mask: bool[B, 1 or H, T, S]`.
    """

    num_heads: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, context=None, mask=None):
        context = x if context is None else context
        width = x.shape[-1]
        head_dim = width // self.num_heads

        def proj(name, inp):
            y = nn.Dense(width, dtype=self.dtype, param_dtype=self.param_dtype, name=name)(inp)
            return y.reshape(*y.shape[:-1], self.num_heads, head_dim)

        q, k, v = proj("query", x), proj("key", context), proj("value", context)
        out = jax.nn.dot_product_attention(q, k, v, mask=mask)
        out = out.reshape(*out.shape[:-2], width)
        return nn.Dense(width, dtype=self.dtype, param_dtype=self.param_dtype, name="out")(out)


class MLP(nn.Module):
    """Dense(mlp_dim) -> GELU -> Dense(width): `fc1`, `fc2`."""

    mlp_dim: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        width = x.shape[-1]
        h = nn.Dense(self.mlp_dim, dtype=self.dtype, param_dtype=self.param_dtype, name="fc1")(x)
        h = nn.gelu(h, approximate=False)
        return nn.Dense(width, dtype=self.dtype, param_dtype=self.param_dtype, name="fc2")(h)


def dtypes(config) -> tuple[Any, Any]:
    return dtype_of(config.dtype), dtype_of(config.param_dtype)
