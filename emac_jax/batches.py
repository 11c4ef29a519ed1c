"""The batch types that cross floors: built by `agents` (prompts, pairs), consumed by `train` (DPO, BC)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from emac_jax import checks

__all__ = ["PreferenceBatch", "concat_padded"]


@struct.dataclass
class PreferenceBatch:
    """B preference pairs sharing an image and a prompt. Text is right-padded `[prompt, response, pad...]`.

    Attributes:
      image: uint8 or float[B, S, S, 3].
      chosen_tokens, rejected_tokens: int32[B, T] (prompt + response). x_a* (expert) is chosen, x_a (agent) rejected.
      chosen_attention, rejected_attention: bool[B, T], False on padding.
      chosen_response, rejected_response: bool[B, T], True on the response tokens (the scored ones).
    """

    image: jax.Array
    chosen_tokens: jax.Array
    chosen_attention: jax.Array
    chosen_response: jax.Array
    rejected_tokens: jax.Array
    rejected_attention: jax.Array
    rejected_response: jax.Array

    def validate(self) -> None:
        fn = "PreferenceBatch"
        b, t = checks.check_rank(fn, "chosen_tokens", self.chosen_tokens, 2, "int32[B, T]")
        checks.check_integer(fn, "chosen_tokens", self.chosen_tokens, "int32[B, T]")
        checks.check_integer(fn, "rejected_tokens", self.rejected_tokens, "int32[B, T]")
        for name in ("chosen_attention", "chosen_response", "rejected_tokens", "rejected_attention",
                     "rejected_response"):
            checks.check_shape(fn, name, getattr(self, name), (b, t), "[B, T]", "the shape of `chosen_tokens`")
        if jnp.shape(self.image)[:1] != (b,):
            raise ValueError(f"{fn}: `image` has shape {jnp.shape(self.image)}; expected [B={b}, S, S, 3].")


def concat_padded(a, b):
    """Two batches of one structure (`PreferenceBatch`, `SequenceExample`, ...) as one ([Ba + Bb]): every leaf
    concatenated on its batch axis, the `[B, T]` text leaves (tokens, attention, response) first right-padded to the
    longer T with zeros (padding: attention and response False). The other leaves (images) must agree past the batch
    axis."""
    def cat(x, y):
        if x.ndim == 2:
            t = max(x.shape[1], y.shape[1])
            x, y = (jnp.pad(z, ((0, 0), (0, t - z.shape[1]))) for z in (x, y))
        return jnp.concatenate([x, y])

    return jax.tree.map(cat, a, b)
