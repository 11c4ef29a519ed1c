"""The structured command space: id layout, the admissible mask (jittable), and host-side id <-> string.

Layout (R, O, P from `Limits`), in order: `look`, `inventory`, then R ids each of `go to r`, `open r`, `close r`,
`examine r`, `put <held> in/on r`, `heat <held> with r`, `cool <held> with r`, `clean <held> with r`; then O*P ids
`take o from <the receptacle of rank j at the agent's location>` (id = base + j*O + o: rank-major, so the mask's
block is P rows of O objects, which vectorises over objects); then O ids each of `use o`,
`slice o with <held>`, `examine o`; last, one `noop` id that is never admissible (what unknown strings map to:
the engine answers `Nothing happens.`).
"""

from __future__ import annotations

import dataclasses
import re

import jax.numpy as jnp
import numpy as np

from . import bits
from .scene import OBJ_STATIC, Limits

__all__ = ["Layout", "KINDS", "LAYOUT_VERSION", "admissible_mask", "command_text", "admissible_commands"]

KINDS = ("look", "inventory", "goto", "open", "close", "examine_r", "put", "heat", "cool", "clean", "take", "use",
         "slice", "examine_o", "noop")
_S = {k: i for i, k in enumerate(OBJ_STATIC)}
# Bumped whenever command ids change meaning (cached stages that store ids key on it). 2: `take` ids rank-major.
LAYOUT_VERSION = 2


@dataclasses.dataclass(frozen=True)
class Layout:
    """Offsets of each command kind in the id space (static)."""

    limits: Limits

    @property
    def sizes(self) -> tuple[int, ...]:
        r, o, p = self.limits.max_receptacles, self.limits.max_objects, self.limits.max_per_location
        return (1, 1, r, r, r, r, r, r, r, r, o * p, o, o, o, 1)

    @property
    def offsets(self) -> tuple[int, ...]:
        return tuple(int(x) for x in np.cumsum((0,) + self.sizes)[:-1])

    @property
    def num_actions(self) -> int:
        return sum(self.sizes)

    def id(self, kind: str, arg: int = 0) -> int:
        return self.offsets[KINDS.index(kind)] + arg

    def split(self, action):
        """(kind index int32[], argument int32[]) of an int32 action id (traced or not)."""
        offs = jnp.asarray(self.offsets[1:], jnp.int32)
        kind = jnp.sum(action >= offs).astype(jnp.int32)
        arg = action - jnp.asarray(self.offsets, jnp.int32)[kind]
        return kind, arg

    def take_id(self, o, j):
        """Command id of `take <object o> from <the receptacle of rank j here>` (ints or int arrays)."""
        return self.offsets[KINDS.index("take")] + j * self.limits.max_objects + o

    def take_split(self, arg):
        """(object, rank) of a `take` command's argument (the id minus the take block's offset)."""
        return arg % self.limits.max_objects, arg // self.limits.max_objects

    def split_host(self, action: int):
        kind = int(np.searchsorted(np.asarray(self.offsets), action, side="right") - 1)
        return KINDS[kind], action - self.offsets[kind]


def admissible_mask(scene, gs, layout: Layout):
    """bool[A]: which command ids the real engine would list as admissible in state `gs` of `scene`."""
    lim = layout.limits
    here = scene.recep_valid & (scene.recep_loc == gs.loc)
    visible = ~scene.recep_openable | gs.opened
    held_any = gs.held >= 0
    h = jnp.maximum(gs.held, 0)
    hs = scene.obj_static[h] & held_any
    goto = scene.recep_valid & ~here
    opn = here & scene.recep_openable & ~gs.opened
    cls = here & scene.recep_openable & gs.opened
    put = here & visible & held_any & scene.can_put[h]
    heat = here & scene.recep_microwave & hs[_S["heatable"]]
    cool = here & scene.recep_fridge & hs[_S["coolable"]]
    clean = here & scene.recep_sink & hs[_S["cleanable"]]
    slots = scene.loc_slots[gs.loc]
    slot_ok = slots >= 0
    sr = jnp.maximum(slots, 0)
    in_slot = bits.columns_t(gs.in_recep_bits, sr)   # bool[P, O]: in the receptacle of each rank here
    take = in_slot & (slot_ok & visible[sr])[:, None] & (scene.obj_static[:, _S["pickupable"]] & ~held_any)[None, :]
    use = scene.obj_static[:, _S["toggleable"]] & bits.any_in(gs.in_recep_bits, bits.pack(here))
    slc = hs[_S["knife"]] & scene.obj_static[:, _S["sliceable"]] & bits.column(gs.obj_at_bits, gs.loc)
    exo = jnp.arange(lim.max_objects) == gs.held
    t = jnp.ones((1,), bool)
    return jnp.concatenate([t, t, goto, opn, cls, here, put, heat, cool, clean, take.reshape(-1), use, slc, exo,
                            jnp.zeros((1,), bool)])


def command_text(info, layout: Layout, action: int, loc: int, held: int) -> str | None:
    """The command string of id `action` in a state with agent location `loc` and held object `held` (host side).

    `info` is the game's `GameInfo`. Returns None for ids that name nothing (padding, noop).
    """
    kind, arg = layout.split_host(int(action))
    fmt = dict(info.phrases.commands).get(kind)
    if fmt is None:
        return None
    if kind == "take":
        o, j = layout.take_split(arg)
        here = [r for r in info.receptacles if info.recep_loc[r] == info.locations[loc]]
        if o >= len(info.objects) or j >= len(here):
            return None
        return fmt.format(o=info.name[info.objects[o]], r=info.name[here[j]])
    names = {}
    if kind in ("goto", "open", "close", "examine_r", "put", "heat", "cool", "clean"):
        if arg >= len(info.receptacles):
            return None
        names["r"] = info.name[info.receptacles[arg]]
    if kind in ("put", "heat", "cool", "clean", "slice"):
        if held < 0:
            return None
        names["o" if kind != "slice" else "k"] = info.name[info.objects[held]]
    if kind in ("use", "slice", "examine_o"):
        if arg >= len(info.objects):
            return None
        names["o"] = info.name[info.objects[arg]]
    return fmt.format(**names)


def admissible_commands(info, layout: Layout, mask, loc: int, held: int) -> dict[str, int]:
    """{command string: id} of the admissible ids in bool[A] `mask` (host side)."""
    out = {}
    for a in np.flatnonzero(np.asarray(mask)):
        s = command_text(info, layout, int(a), loc, held)
        if s is not None:
            out.setdefault(s, int(a))
    return out


def command_templates(games) -> tuple:
    """The command phrasing of a `GameSet` as token templates: `((kind, parts), ...)`, `parts` env token ids and
    the slot letters "r" (receptacle), "o" (object), "k" (the held tool) (static, hashable)."""
    v = games.vocab
    templates = []
    for kind, fmt in games.infos[0].phrases.commands:
        parts: list = []
        for piece in re.split(r"(\{[rok]\})", fmt):
            if re.fullmatch(r"\{[rok]\}", piece):
                parts.append(piece[1])
            elif piece:
                parts.extend(int(t) for t in v.encode(piece))
        templates.append((kind, tuple(parts)))
    return tuple(templates)


def command_tokens(templates, width: int, scene, gs, layout: Layout):
    """Jittable: (int32[A, K], int32[A]) env tokens of every ALFWorld command id in state `gs` of `scene`
    (one game; vmap for batches), in the layout of `envs.alfworld.commands` and the texts of `command_text`.

    Ids that name nothing (padding receptacles or objects, `put`/`heat`/... or `slice` with empty hands, `take`
    from an empty rank, `noop`) get length 0, so no plan step matches them. K = `width`; `templates` from
    `command_templates`."""
    k = width
    lim = layout.limits
    R, O, P = lim.max_receptacles, lim.max_objects, lim.max_per_location
    tmpl = dict(templates)
    h = jnp.maximum(gs.held, 0)
    have = gs.held >= 0
    held_nm = (scene.obj_name[h], scene.obj_num[h])
    rec = (scene.recep_name, scene.recep_num)

    def build(kind, n, slots, valid):
        cols = []
        for p in tmpl[kind]:
            if isinstance(p, str):
                nm, nu = slots[p]
                cols += [jnp.broadcast_to(nm, (n,)), jnp.broadcast_to(nu, (n,))]
            else:
                cols.append(jnp.full((n,), p, jnp.int32))
        toks = jnp.stack(cols, -1).astype(jnp.int32) if cols else jnp.zeros((n, 0), jnp.int32)
        nz = toks != 0  # an entity without a number has the empty piece (id 0 after squeezing)
        order = jnp.argsort(~nz, axis=-1, stable=True)
        toks = jnp.take_along_axis(jnp.where(nz, toks, 0), order, -1)
        lens = jnp.sum(nz, -1).astype(jnp.int32)
        toks = jnp.pad(toks, ((0, 0), (0, max(k - toks.shape[-1], 0))))[:, :k]
        return toks, jnp.where(valid & (lens <= k), lens, 0)

    one = jnp.ones((1,), bool)
    rows = [build("look", 1, {}, one), build("inventory", 1, {}, one)]
    for kind in ("goto", "open", "close", "examine_r"):
        rows.append(build(kind, R, {"r": rec}, scene.recep_valid))
    for kind in ("put", "heat", "cool", "clean"):
        rows.append(build(kind, R, {"r": rec, "o": held_nm}, scene.recep_valid & have))
    o_idx, j_idx = layout.take_split(jnp.arange(O * P))  # the take block's ids, in order
    r_here = scene.loc_slots[gs.loc][j_idx]
    rh = jnp.maximum(r_here, 0)
    rows.append(build("take", O * P, {"o": (scene.obj_name[o_idx], scene.obj_num[o_idx]),
                                      "r": (scene.recep_name[rh], scene.recep_num[rh])},
                      scene.obj_valid[o_idx] & (r_here >= 0)))
    obj = (scene.obj_name, scene.obj_num)
    rows.append(build("use", O, {"o": obj}, scene.obj_valid))
    rows.append(build("slice", O, {"o": obj, "k": held_nm}, scene.obj_valid & have))
    rows.append(build("examine_o", O, {"o": obj}, scene.obj_valid))
    rows.append((jnp.zeros((1, k), jnp.int32), jnp.zeros((1,), jnp.int32)))  # noop
    return jnp.concatenate([r[0] for r in rows]), jnp.concatenate([r[1] for r in rows])
