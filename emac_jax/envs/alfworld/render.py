"""Egocentric glyph rendering of what the agent faces, in JAX (inside the step).

The picture (square, `size` px, 64 to 224): a floor and wall; the first receptacle at the agent's location as a
large box coloured by its type, with tabs along the top for the other receptacles there; closed receptacles
show a door with a handle, open or open-top ones show their inside, with up to 16 objects in a 4x4 grid, each a
5x5 glyph (shape and colour fixed by its type) above its instance number in a 3x5 digit font; the held object
in a hand box at the bottom right; a glowing disc at the top left when a lamp here is switched on. In the middle
of the room (no receptacle here) only floor and wall are drawn. Colours and glyphs are hashed from the name
token, so they are the same in every game that shares the Vocab.

Pure per-pixel arithmetic on coordinate grids and gathers: no Python branching on traced values.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from . import bits
from .scene import STATE_COLS, Scene

__all__ = ["render_image", "MIN_SIZE", "MAX_SIZE"]

MIN_SIZE, MAX_SIZE = 64, 224
_GRID = 4  # objects drawn in a 4x4 grid

# 3x5 digit font, rows top to bottom, 3 bits per row (MSB = left column).
_DIGITS = np.array([
    [7, 5, 5, 5, 7], [2, 6, 2, 2, 7], [7, 1, 7, 4, 7], [7, 1, 7, 1, 7], [5, 5, 7, 1, 1],
    [7, 4, 7, 1, 7], [7, 4, 7, 5, 7], [7, 1, 1, 1, 1], [7, 5, 7, 5, 7], [7, 5, 7, 1, 7]], np.int32)


def _hash(x):
    x = x.astype(jnp.uint32)
    x = (x ^ (x >> 16)) * jnp.uint32(0x45D9F3B)
    x = (x ^ (x >> 16)) * jnp.uint32(0x45D9F3B)
    return x ^ (x >> 16)


def _color(tok):
    """float32[..., 3] in [0.25, 1] from a name token."""
    h = _hash(tok)
    rgb = jnp.stack([(h >> 0) & 255, (h >> 8) & 255, (h >> 16) & 255], -1).astype(jnp.float32) / 255.0
    return 0.25 + 0.75 * rgb


def _glyph_bit(tok, gu, gv):
    """bool: the 5x5 glyph of a type at column gu, row gv (left-right mirrored, 15 free bits)."""
    h = _hash(tok + 7919)
    col = jnp.where(gu > 2, 4 - gu, gu)
    bit = gv * 3 + col
    return ((h >> bit) & 1) == 1


def _digit_bit(d, gu, gv):
    rows = jnp.asarray(_DIGITS)[jnp.clip(d, 0, 9), jnp.clip(gv, 0, 4)]
    return ((rows >> (2 - jnp.clip(gu, 0, 2))) & 1) == 1


def _box(xx, yy, x0, y0, x1, y1):
    return (xx >= x0) & (xx < x1) & (yy >= y0) & (yy < y1)


def _object_cell(u, v, tok, k, valid):
    """bool glyph mask, bool digit mask within a cell at local coords u, v in [0, 1)."""
    gu = jnp.floor(u * 7).astype(jnp.int32) - 1          # 5 glyph columns inside a 7-column cell
    gv = jnp.floor(v * 10).astype(jnp.int32) - 1         # glyph rows 0..4 (v in [0.1, 0.6))
    glyph = (gu >= 0) & (gu < 5) & (gv >= 0) & (gv < 5) & _glyph_bit(tok, gu, gv)
    # two digits (tens, ones) in rows v in [0.65, 0.95)
    du = jnp.floor(u * 9).astype(jnp.int32) - 1          # 0..2 tens, 4..6 ones
    dv = jnp.floor((v - 0.65) * 5 / 0.3).astype(jnp.int32)
    tens, ones = (k // 10) % 10, k % 10
    in_t = (du >= 0) & (du < 3)
    in_o = (du >= 4) & (du < 7)
    digit = jnp.where(in_t, tens, ones)
    dcol = jnp.where(in_t, du, du - 4)
    show = (in_t & (tens > 0)) | in_o
    dmask = show & (dv >= 0) & (dv < 5) & (v >= 0.65) & _digit_bit(digit, dcol, dv)
    return glyph & valid, dmask & valid


def render_image(scene: Scene, gs, *, size: int):
    """uint8[size, size, 3] egocentric view of one game state (see module docstring)."""
    if not MIN_SIZE <= size <= MAX_SIZE:
        raise ValueError(f"image size {size} is outside [{MIN_SIZE}, {MAX_SIZE}]; set Limits(image_size=...).")
    ax = (jnp.arange(size, dtype=jnp.float32) + 0.5) / size
    yy, xx = jnp.meshgrid(ax, ax, indexing="ij")
    img = jnp.where((yy > 0.62)[..., None], jnp.array([0.42, 0.36, 0.30]), jnp.array([0.78, 0.78, 0.74]))
    img = jnp.broadcast_to(img, (size, size, 3))
    here = scene.recep_valid & (scene.recep_loc == gs.loc)
    any_here = jnp.any(here)
    r0 = jnp.argmax(here)
    visible = ~scene.recep_openable[r0] | gs.opened[r0]
    col_r = _color(scene.recep_name[r0])
    body = _box(xx, yy, 0.06, 0.16, 0.94, 0.86) & any_here
    img = jnp.where(body[..., None], col_r * 0.55, img)
    inner = _box(xx, yy, 0.10, 0.20, 0.90, 0.82) & any_here
    img = jnp.where((inner & visible)[..., None], 0.35 + 0.65 * col_r, img)
    door = inner & ~visible
    img = jnp.where(door[..., None], col_r * 0.8, img)
    handle = _box(xx, yy, 0.80, 0.45, 0.85, 0.58) & door
    img = jnp.where(handle[..., None], jnp.array([0.1, 0.1, 0.1]), img)
    # tabs for every receptacle at this location (the first is the box itself)
    P = scene.loc_slots.shape[1]
    slots = scene.loc_slots[gs.loc]
    tab = jnp.clip(jnp.floor((xx - 0.06) / 0.88 * P).astype(jnp.int32), 0, P - 1)
    tab_r = slots[tab]
    tab_mask = _box(xx, yy, 0.06, 0.08, 0.94, 0.14) & (tab_r >= 0) & any_here
    img = jnp.where(tab_mask[..., None], _color(scene.recep_name[jnp.maximum(tab_r, 0)]), img)
    # objects inside, first 16 by index, in a 4x4 grid
    inside = bits.column(gs.in_recep_bits, r0) & visible & any_here
    rank = jnp.cumsum(inside) - 1
    n_cells = _GRID * _GRID
    cell_obj = jnp.full((n_cells,), -1, jnp.int32).at[jnp.where(inside, rank, n_cells)].set(
        jnp.arange(inside.shape[0], dtype=jnp.int32), mode="drop")
    gx = (xx - 0.10) / 0.80 * _GRID
    gy = (yy - 0.20) / 0.62 * _GRID
    cx = jnp.clip(jnp.floor(gx).astype(jnp.int32), 0, _GRID - 1)
    cy = jnp.clip(jnp.floor(gy).astype(jnp.int32), 0, _GRID - 1)
    o = cell_obj[cy * _GRID + cx]
    oc = jnp.maximum(o, 0)
    glyph, digits = _object_cell(gx - cx, gy - cy, scene.obj_name[oc], scene.obj_k[oc], inner & (o >= 0))
    img = jnp.where(glyph[..., None], _color(scene.obj_name[oc]), img)
    img = jnp.where(digits[..., None], jnp.array([0.0, 0.0, 0.0]), img)
    # held object in the hand box
    h = jnp.maximum(gs.held, 0)
    hand = _box(xx, yy, 0.74, 0.84, 0.98, 0.99)
    img = jnp.where(hand[..., None], jnp.array([0.95, 0.87, 0.75]), img)
    hu, hv = (xx - 0.74) / 0.24, (yy - 0.84) / 0.15
    hg, hd = _object_cell(hu, hv, scene.obj_name[h], scene.obj_k[h], hand & (gs.held >= 0))
    img = jnp.where(hg[..., None], _color(scene.obj_name[h]), img)
    img = jnp.where(hd[..., None], jnp.array([0.0, 0.0, 0.0]), img)
    # a lit lamp here
    lit = jnp.any(scene.obj_static[:, 4] & gs.props[:, STATE_COLS.index("istoggled")]
                  & bits.any_in(gs.in_recep_bits, bits.pack(here)))
    glow = ((xx - 0.1) ** 2 + (yy - 0.06) ** 2 < 0.06 ** 2) & lit
    img = jnp.where(glow[..., None], jnp.array([1.0, 0.95, 0.3]), img)
    return jnp.clip(img * 255.0 + 0.5, 0, 255).astype(jnp.uint8)
