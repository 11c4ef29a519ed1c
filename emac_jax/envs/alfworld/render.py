"""Egocentric glyph rendering (placeholder until the renderer lands)."""

import jax.numpy as jnp


def render_image(scene, gs, *, size: int):
    return jnp.zeros((size, size, 3), jnp.uint8)
