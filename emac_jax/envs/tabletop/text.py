"""The parallel text world: a closed vocabulary and `describe(data)`, the physics state as tokens.

`describe` renders, for every object in the scene, where it is ("the red block is on the green block .",
"... is on the table left .", "... is in the bowl .", "... is in the gripper ."), whether cans stand or lie,
the left-to-right order of the objects, what the gripper holds and whether the drawer is open, as int32 tokens
of `VOCAB` (0 is padding). It is jittable: fixed-size phrase slots with masks, compacted in order.

`scene_code(data, info)` is the same scene at a fixed width, two tokens per object slot in the scene's object order:
its colour and where it is (the colour of the object it rests on; the table's third, `left` / `centre` / `right`,
when on the table; `gripper`, `bowl` or `drawer`), `<pad> <pad>` for an absent object. Fixed positions make it the
text twin of the VLM's visual tokens: stage A's agent and VQA rows read it where the VLM has its visual tokens, and
stage B aligns each visual token with the embedding of its code token (`train.stages.make_align_step`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from emac_jax.envs.tabletop import physics
from emac_jax.envs.tabletop.scene import COLOURS, KINDS, TABLE_X, SceneInfo

__all__ = ["VOCAB", "encode", "decode", "describe", "scene_code", "scene_code_len", "tok", "TEXT_LEN"]

_WORDS = (
    "<pad>", "<unk>", ".", ",", ":", "?",
    *COLOURS, *KINDS,
    "the", "is", "on", "in", "into", "from", "of", "to", "near", "at", "and", "it", "a",
    "table", "bowl", "drawer", "gripper", "holds", "nothing", "open", "closed", "standing", "lying",
    "left", "right", "centre", "top", "bottom", "corner", "forward", "back", "side",
    "pick", "place", "push", "move", "knock", "over", "upright", "close", "sort", "by", "colors", "corners",
    "all", "blocks", "block", "that", "are", "together", "without", "bringing", "any", "other", "same", "color",
    "there", "closest", "how", "grasp", "stack", "can", "which", "many", "yes", "no", "done", "failed",
    "happens", "you", "stack", "what", "was", "executed", "successfully", "policy", "do", "here", "this",
    "sequence", "be", "zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "counter",
    "does", "control", "robot", "by", "then", "task", "object", "relation", "plan", "feasible", "skills",
    "where",  # agents.vqa: q1 "where is the X on the table ?"
)
VOCAB: tuple[str, ...] = tuple(dict.fromkeys(_WORDS))  # de-duplicated, order kept
_INDEX = {w: i for i, w in enumerate(VOCAB)}
TEXT_LEN = 192


def tok(word: str) -> int:
    """Token id of `word` (raises with the fix when the word is outside the closed vocabulary)."""
    if word not in _INDEX:
        raise KeyError(f"word {word!r} is not in the tabletop vocabulary; add it to text._WORDS")
    return _INDEX[word]


def encode(text: str, length: int | None = None) -> np.ndarray:
    """Host-side: int32[len] (or padded/truncated to `length`) tokens of a space-separated string."""
    ids = [tok(w) for w in text.replace(".", " .").replace(",", " ,").replace("?", " ?").split()]
    if length is not None:
        if len(ids) > length:
            raise ValueError(f"text of {len(ids)} tokens does not fit length={length}: {text!r}")
        ids = ids + [0] * (length - len(ids))
    return np.array(ids, np.int32)


def decode(tokens, length=None) -> str:
    """Host-side: the string of int32 tokens (stops at `length` or drops padding)."""
    t = np.asarray(tokens).tolist()
    if length is not None:
        t = t[: int(length)]
    return " ".join(VOCAB[i] for i in t if i != 0)


def compact(tokens: jax.Array, mask: jax.Array, length: int) -> tuple[jax.Array, jax.Array]:
    """Moves the masked-in tokens to the front in order: returns (int32[length] padded with 0, int32[] count)."""
    order = jnp.argsort(~mask, stable=True)
    t = jnp.where(mask[order], tokens[order], 0)
    n = jnp.sum(mask).astype(jnp.int32)
    if t.shape[0] < length:
        t = jnp.pad(t, (0, length - t.shape[0]))
    return t[:length], jnp.minimum(n, length)


def _name_tokens(info: SceneInfo) -> np.ndarray:
    return np.array([[tok(o.colour), tok(o.kind)] for o in info.spec.objects], np.int32)


def _region_tokens(pos: jax.Array) -> jax.Array:
    """int32[N]: `left` / `centre` / `right`, the third of the table under each object (positions float[N, 3])."""
    reg = jnp.clip(jnp.floor((pos[:, 0] + TABLE_X) / (2 * TABLE_X / 3)), 0, 2).astype(jnp.int32)
    return jnp.asarray([tok("left"), tok("centre"), tok("right")])[reg]


def describe(data: mjx.Data, info: SceneInfo, length: int = TEXT_LEN) -> tuple[jax.Array, jax.Array]:
    """The text observation of the physics state: (tokens int32[length], count int32[])."""
    n = info.num_objects
    names = jnp.asarray(_name_tokens(info))
    pos = physics.object_pos(data, info)
    pres = physics.present(data, info)
    held = physics.held_object(data, info)
    on = physics.on_top(data, info)
    up = physics.upright(data, info)
    is_can = jnp.asarray([o.kind == "can" for o in info.spec.objects])
    # Import here to avoid a cycle: skills imports layout, text is imported by skill_env.
    from emac_jax.envs.tabletop.skills import containment

    cont = containment(data, info)
    under = jnp.argmax(on, -1)
    on_obj = jnp.any(on, -1)
    reg_tok = _region_tokens(pos)
    T = lambda w: jnp.int32(tok(w))  # noqa: E731
    slots, masks = [], []
    for i in range(n):
        c, k = names[i, 0], names[i, 1]
        pose = jnp.where(up[i], T("standing"), T("lying"))
        # the <c k> is [standing] <where> .
        in_grip = held == i
        in_bowl, in_drawer = cont[i, 0], cont[i, 1]
        where_a = jnp.where(in_grip | in_bowl | in_drawer, T("in"), T("on"))
        where_b = T("the")
        where_c = jnp.select([in_grip, in_bowl, in_drawer, on_obj[i]], [T("gripper"), T("bowl"), T("drawer"),
                                                                         names[under[i], 0]], T("table"))
        where_d = jnp.where(~(in_grip | in_bowl | in_drawer) & on_obj[i], names[under[i], 1], reg_tok[i])
        show_d = ~(in_grip | in_bowl | in_drawer)
        slot = jnp.stack([T("the"), c, k, T("is"), pose, where_a, where_b, where_c, where_d, T(".")])
        m = jnp.array([True, True, True, True, False, True, True, True, False, True])
        m = m.at[4].set(is_can[i] & ~in_grip).at[8].set(show_d)
        slots.append(slot)
        masks.append(m & pres[i])
    # the gripper holds the <c k> | nothing .
    hc = jnp.where(held >= 0, names[jnp.maximum(held, 0), 0], T("nothing"))
    slots.append(jnp.stack([T("the"), T("gripper"), T("holds"), T("the"), hc, names[jnp.maximum(held, 0), 1], T(".")]))
    masks.append(jnp.array([True, True, True, False, True, False, True]).at[3].set(held >= 0).at[5].set(held >= 0))
    if info.drawer_qadr >= 0:
        st = jnp.where(physics.drawer_opening(data, info) > 0.05, T("open"), T("closed"))
        slots.append(jnp.stack([T("the"), T("drawer"), T("is"), st, T(".")]))
        masks.append(jnp.ones(5, bool))
    # from left to right : <c k> , <c k> , ... .
    order = jnp.argsort(jnp.where(pres, pos[:, 0], jnp.inf))
    seq = jnp.stack([names[order, 0], names[order, 1], jnp.full((n,), T(","))], -1).reshape(-1)
    seq_m = jnp.repeat(pres[order], 3)
    last = jnp.sum(pres) * 3 - 1
    seq = jnp.where(jnp.arange(3 * n) == last, T("."), seq)
    slots.append(jnp.concatenate([jnp.stack([T("from"), T("left"), T("to"), T("right"), T(":")]), seq]))
    masks.append(jnp.concatenate([jnp.ones(5, bool), seq_m]))
    return compact(jnp.concatenate(slots), jnp.concatenate(masks), length)


def scene_code_len(info: SceneInfo) -> int:
    """The width of `scene_code`: two tokens per object slot."""
    return 2 * info.num_objects


def scene_code(data: mjx.Data, info: SceneInfo) -> jax.Array:
    """int32[2 N]: the scene at a fixed width (module docstring), `(colour, where)` per object slot in order.

    Raises a ValueError when two objects share a colour (the code names objects by colour alone)."""
    colours = [o.colour for o in info.spec.objects]
    if len(set(colours)) != len(colours):
        raise ValueError(f"scene_code: the scene's objects share colours ({colours}); the code names an object by "
                         "its colour, so it needs a scene of distinct colours (the TAMP domain's).")
    names = jnp.asarray(_name_tokens(info))
    pos = physics.object_pos(data, info)
    pres = physics.present(data, info)
    held = physics.held_object(data, info)
    on = physics.on_top(data, info)
    from emac_jax.envs.tabletop.skills import containment  # (a cycle at import time, as in describe)

    cont = containment(data, info)
    n = info.num_objects
    reg_tok = _region_tokens(pos)
    in_grip = held == jnp.arange(n)
    where = jnp.select([in_grip, cont[:, 0], cont[:, 1], jnp.any(on, -1)],
                       [jnp.int32(tok("gripper")), jnp.int32(tok("bowl")), jnp.int32(tok("drawer")),
                        names[jnp.argmax(on, -1), 0]], reg_tok)
    code = jnp.stack([names[:, 0], where], -1)
    return jnp.where(pres[:, None], code, 0).reshape(-1).astype(jnp.int32)

