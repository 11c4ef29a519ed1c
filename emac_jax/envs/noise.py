"""Observation noise for the robustness figure: visual (crop, enlarge, random patch) and textual (token
replacement), each applied at a given rate. Pure, jittable, one observation at a time (vmap for batches).

Visual functions take `image: uint8[H, W, 3]` and return the same shape; each is applied with probability
`rate` (drawn from `rng`), else the image is returned unchanged. `replace_tokens` replaces each valid token
independently with probability `rate`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["crop", "enlarge", "random_patch", "noisy_image", "replace_tokens", "noisy_observation"]


def _apply(rng, rate, noisy, clean):
    return jnp.where(jax.random.uniform(rng) < rate, noisy, clean)


def crop(rng, image, rate, *, min_keep: float = 0.5, max_keep: float = 0.85):
    """Keeps a random window covering `min_keep`..`max_keep` of each side; the rest is black (same size)."""
    h, w = image.shape[:2]
    k1, k2, k3, k4 = jax.random.split(rng, 4)
    keep = jax.random.uniform(k2, (), minval=min_keep, maxval=max_keep)
    wh, ww = keep * h, keep * w
    y0 = jax.random.uniform(k3) * (h - wh)
    x0 = jax.random.uniform(k4) * (w - ww)
    yy = jnp.arange(h)[:, None] + 0.5
    xx = jnp.arange(w)[None, :] + 0.5
    inside = (yy >= y0) & (yy < y0 + wh) & (xx >= x0) & (xx < x0 + ww)
    return _apply(k1, rate, jnp.where(inside[..., None], image, 0).astype(image.dtype), image)


def enlarge(rng, image, rate, *, min_zoom: float = 1.25, max_zoom: float = 2.0):
    """Zooms in by a random factor around a random centre (nearest-neighbour), same size."""
    h, w = image.shape[:2]
    k1, k2, k3, k4 = jax.random.split(rng, 4)
    z = jax.random.uniform(k2, (), minval=min_zoom, maxval=max_zoom)
    cy = jax.random.uniform(k3, (), minval=h / (2 * z), maxval=h - h / (2 * z))
    cx = jax.random.uniform(k4, (), minval=w / (2 * z), maxval=w - w / (2 * z))
    ys = jnp.clip(jnp.floor(cy + (jnp.arange(h) + 0.5 - h / 2) / z).astype(jnp.int32), 0, h - 1)
    xs = jnp.clip(jnp.floor(cx + (jnp.arange(w) + 0.5 - w / 2) / z).astype(jnp.int32), 0, w - 1)
    return _apply(k1, rate, image[ys][:, xs], image)


def random_patch(rng, image, rate, *, frac: float = 0.3):
    """Substitutes a random square patch (side `frac` of the image) with uniform random pixels."""
    h, w = image.shape[:2]
    k1, k2, k3, k4 = jax.random.split(rng, 4)
    s = int(round(frac * min(h, w)))
    y0 = jax.random.randint(k2, (), 0, h - s + 1)
    x0 = jax.random.randint(k3, (), 0, w - s + 1)
    yy = jnp.arange(h)[:, None]
    xx = jnp.arange(w)[None, :]
    inside = (yy >= y0) & (yy < y0 + s) & (xx >= x0) & (xx < x0 + s)
    noise = jax.random.randint(k4, image.shape, 0, 256).astype(image.dtype)
    return _apply(k1, rate, jnp.where(inside[..., None], noise, image), image)


def _visual(keys, image, crop_rate, enlarge_rate, patch_rate):
    """Crop, then enlarge, then a random patch, with keys[0], keys[1], keys[2]."""
    return random_patch(keys[2], enlarge(keys[1], crop(keys[0], image, crop_rate), enlarge_rate), patch_rate)


def noisy_image(rng, image, rate):
    """The paper's visual noise at one rate: crop, enlarge and random patch, each applied w.p. `rate` (0: exact)."""
    return _visual(jax.random.split(rng, 3), image, rate, rate, rate)


def replace_tokens(rng, tokens, length, rate, vocab_size: int):
    """Replaces each of the first `length` tokens (int32[L]) with a random non-pad token w.p. `rate`."""
    k1, k2 = jax.random.split(rng)
    pos = jnp.arange(tokens.shape[0])
    hit = (jax.random.uniform(k1, tokens.shape) < rate) & (pos < length)
    rand = jax.random.randint(k2, tokens.shape, 1, vocab_size)
    return jnp.where(hit, rand, tokens).astype(tokens.dtype)


def noisy_observation(rng, obs, *, vocab_size: int, crop_rate=0.0, enlarge_rate=0.0, patch_rate=0.0,
                      text_rate=0.0):
    """An `Observation` with every noise applied at its rate (0 leaves that channel exact)."""
    k = jax.random.split(rng, 4)
    img = _visual(k, obs.image, crop_rate, enlarge_rate, patch_rate)
    text = replace_tokens(k[3], obs.text, obs.text_len, text_rate, vocab_size)
    return obs.replace(image=img, text=text)
