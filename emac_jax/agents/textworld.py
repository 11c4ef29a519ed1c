"""Per-domain text-world adapters: the command table of an environment in its own token ids, plus parsing of plans.

The LLM expert writes plans as text (`step 1: pick the red block step 2: ...`); the environment takes int32 action
ids. A `TextWorld` joins the two for one domain:

    world = TextWorld.for_tabletop(senv)            # static command table (the action dictionary's texts)
    world.command_tokens, world.command_len          # int32[A, K], int32[A]: the text of every action id
    world.decode(tokens) -> str; world.encode(text)  # host side, LM token space (env ids + specials + step markers)
    acts, ok = plan_actions(world, plan_tokens, S)   # jittable: a plan's steps matched to action ids

ALFWorld's command texts depend on the scene and the state (`put <held> in/on r`, `take o from <receptacle at the
agent's location>`), so its table is computed inside jit per state by `alfworld_command_tokens(world, scene, gs,
layout)` (jittable, vmappable; no host precompute, so one compiled function serves any mix of games):
`TextWorld.for_alfworld(games)` has `command_tokens=None`, and the expert functions take the `(tokens, len)` pair
through their `commands=` / `commands_fn=` arguments.

Token space: `space = TokenSpace(env_vocab=len(env vocabulary))`: environment ids pass through unchanged, the
specials (`<bos>`, `<plan>`, ...) and the step markers are appended after them.
"""

from __future__ import annotations

import dataclasses
import hashlib
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from emac_jax.agents.tokens import SPECIALS, TokenSpace

__all__ = ["TextWorld", "plan_actions", "plan_tokens", "rows_plan_tokens", "first_step", "match_command",
           "feedback_tokens", "segments", "alfworld_command_tokens"]


@dataclasses.dataclass(frozen=True, eq=False)
class TextWorld:
    """One domain's text interface (static; hashable by content, so a static argument of jitted functions).

    Attributes:
      name: "tamp", "push", "manipulation" or "alfworld".
      space: the LM `TokenSpace` over the environment's vocabulary.
      command_tokens: int32[A, K] env tokens of every action id's text (0-padded), or None when the table depends
        on the state (ALFWorld: use `alfworld_command_tokens`).
      command_len: int32[A] (None with `command_tokens`).
      words: the environment's vocabulary, id -> text piece (for `decode`).
      joiner: how decoded env pieces are joined ("" for ALFWorld's pieces, " " for tabletop words).
      stop_token: the env token that ends a feedback line ("." in both domains).
      success_key: the `State.metrics` entry that says the task is achieved.
      ok_key: the `State.info` entry that says the last action was executed successfully.
      max_command_len: K.
    """

    name: str
    space: TokenSpace
    command_tokens: np.ndarray | None
    command_len: np.ndarray | None
    words: tuple[str, ...]
    joiner: str
    stop_token: int
    success_key: str
    ok_key: str
    max_command_len: int
    encoder: Callable[[str], np.ndarray] | None = None
    templates: tuple | None = None  # ALFWorld: ((kind, (token id | slot name, ...)), ...)

    def _key(self):
        tab = b"" if self.command_tokens is None else np.asarray(self.command_tokens).tobytes()
        return (self.name, self.space, hashlib.sha1(tab).hexdigest(), len(self.words), self.max_command_len,
                self.templates)

    def __hash__(self):
        return hash(self._key())

    def __eq__(self, other):
        return isinstance(other, TextWorld) and self._key() == other._key()

    @property
    def num_actions(self) -> int | None:
        return None if self.command_tokens is None else int(self.command_tokens.shape[0])

    # ------------------------------------------------------------------------------------------------ host
    def env_decode(self, tokens) -> str:
        return self.joiner.join(self.words[int(t)] for t in np.asarray(tokens).tolist() if t != 0)

    def decode(self, tokens) -> str:
        """Host: the text of LM tokens (env pieces, specials by name, `step i:` markers); padding dropped."""
        return self.space.decode(tokens, self.env_decode)

    def encode(self, text: str) -> np.ndarray:
        """Host: int32[n] LM tokens of `text` as `decode` writes it (specials `<...>`, `step i:`, env text).

        Raises a ValueError naming the word that is outside the environment's vocabulary."""
        out: list[int] = []
        pieces = text.split(" ") if self.joiner == " " else None
        if pieces is None:  # ALFWorld: pieces are joined without spaces; specials and markers are space-separated
            return self._encode_pieces(text)
        i = 0
        while i < len(pieces):
            w = pieces[i]
            if not w:
                i += 1
                continue
            if w in SPECIALS:
                out.append(self.space.id(w))
            elif w == "step" and i + 1 < len(pieces) and pieces[i + 1].endswith(":") and pieces[i + 1][:-1].isdigit():
                out.append(int(self._step(int(pieces[i + 1][:-1]))))
                i += 1
            else:
                out.extend(int(t) for t in self._encode_env(w))
            i += 1
        return np.asarray(out, np.int32)

    def _step(self, i: int) -> int:
        if not 1 <= i <= self.space.max_steps:
            raise ValueError(f"`step {i}:` is outside this TokenSpace (max_steps={self.space.max_steps}).")
        return int(self.space.step(i))

    def _encode_env(self, text: str) -> np.ndarray:
        if self.encoder is None:
            raise ValueError(f"TextWorld {self.name!r} has no encoder; build it with a TextWorld.for_* constructor.")
        try:
            return np.asarray(self.encoder(text), np.int32)
        except (KeyError, ValueError) as e:
            raise ValueError(f"cannot encode {text!r} in the {self.name} vocabulary: {e}") from None

    def _encode_pieces(self, text: str) -> np.ndarray:
        import re

        out: list[int] = []
        pat = re.compile(r"(<[a-z]+>|step \d+:)")
        for part in pat.split(text):
            if not part:
                continue
            if part in SPECIALS:
                out.append(self.space.id(part))
            elif pat.fullmatch(part):
                out.append(self._step(int(part[5:-1])))
            else:
                s = part[1:] if part.startswith(" ") and out else part
                s = s[:-1] if s.endswith(" ") else s
                if s:
                    out.extend(int(t) for t in self._encode_env(s))
        return np.asarray(out, np.int32)

    def command_id(self, text: str) -> int:
        """Host: the action id whose text is `text` (static tables only)."""
        if self.command_tokens is None:
            raise ValueError(f"TextWorld {self.name!r} has a state-dependent command table; use "
                             "alfworld_command_tokens.")
        toks = self._encode_env(text)
        hits = [a for a in range(self.num_actions) if int(self.command_len[a]) == len(toks)
                and np.array_equal(self.command_tokens[a, : len(toks)], toks)]
        if not hits:
            raise KeyError(f"{text!r} is no command of the {self.name} action space.")
        return hits[0]

    # --------------------------------------------------------------------------------------- constructors
    @staticmethod
    def for_tabletop(senv, *, max_steps: int = 24) -> "TextWorld":
        """The static command table of a tabletop `SkillEnv` (its action dictionary's texts, `text.encode`d)."""
        from emac_jax.envs.tabletop import text

        table, lens = senv.command_arrays()
        k = senv.command_width
        return TextWorld(name=senv.domain, space=TokenSpace(env_vocab=len(text.VOCAB), max_steps=max_steps),
                         command_tokens=table, command_len=lens, words=tuple(text.VOCAB), joiner=" ",
                         stop_token=text.tok("."), success_key="task_success", ok_key="skill_success",
                         max_command_len=k,
                         encoder=text.encode)

    @staticmethod
    def for_alfworld(games, *, max_steps: int = 24, max_command_len: int = 16) -> "TextWorld":
        """ALFWorld over a `GameSet`'s vocabulary and phrasing; the command table comes per state from
        `alfworld_command_tokens(world, scene, gs, layout)`."""
        from emac_jax.envs.alfworld.commands import command_templates

        v = games.vocab
        templates = command_templates(games)
        return TextWorld(name="alfworld", space=TokenSpace(env_vocab=len(v), max_steps=max_steps),
                         command_tokens=None, command_len=None, words=tuple(v.pieces), joiner="",
                         stop_token=v.id("."), success_key="won", ok_key="valid", max_command_len=max_command_len,
                         encoder=v.encode, templates=templates)

    def commands(self):
        """(int32[A, K], int32[A]) as jnp arrays (static tables only)."""
        if self.command_tokens is None:
            raise ValueError(f"TextWorld {self.name!r}: the command table depends on the state; pass "
                             "`commands=alfworld_command_tokens(...)`.")
        return jnp.asarray(self.command_tokens), jnp.asarray(self.command_len)


# ------------------------------------------------------------------------------------------------ jittable
def segments(space: TokenSpace, plan, num_steps: int, k: int):
    """Splits plan tokens int32[L] into its first `num_steps` steps: (tokens int32[S, K], len int32[S] (K + 1 when a
    step overflows K), present bool[S]). A step's text is the env tokens after its marker up to the next marker;
    the first special token (e.g. `<eos>`) ends the plan."""
    plan = jnp.asarray(plan, jnp.int32)
    n = plan.shape[0]
    is_marker = space.is_step(plan)
    is_env = (plan > 0) & (plan < space.env_vocab)
    is_other = (plan >= space.env_vocab) & ~is_marker
    stop = jnp.cumsum(is_other) > 0
    is_marker &= ~stop
    is_env &= ~stop
    seg = jnp.cumsum(is_marker) - 1  # step index of each position (-1 before the first marker)
    pos = jnp.arange(n)
    start = jax.lax.cummax(jnp.where(is_marker, pos, -1))
    off = pos - start - 1
    ok = is_env & (seg >= 0) & (seg < num_steps)
    row = jnp.where(ok, seg, num_steps)
    col = jnp.where(ok & (off < k), off, k)
    toks = jnp.zeros((num_steps + 1, k + 1), jnp.int32).at[row, col].set(plan, mode="drop")[:num_steps, :k]
    lens = jnp.zeros((num_steps + 1,), jnp.int32).at[row].add(ok.astype(jnp.int32))[:num_steps]
    present = jnp.zeros((num_steps + 1,), bool).at[jnp.where(is_marker & (seg < num_steps), seg, num_steps)].set(
        True)[:num_steps]
    return toks, lens, present


def match_command(tokens, length, command_tokens, command_len):
    """(action int32[], matched bool[]): the first action id whose text equals `tokens[:length]` exactly.

    tokens: int32[K]; length: int32[]; command_tokens: int32[A, K]; command_len: int32[A]."""
    k = command_tokens.shape[-1]
    m = jnp.arange(k) < length
    eq = jnp.all(jnp.where(m[None], command_tokens == jnp.asarray(tokens)[None, :k], command_tokens == 0), -1)
    eq &= command_len == length
    return jnp.argmax(eq).astype(jnp.int32), jnp.any(eq)


def first_step(space: TokenSpace, plan, k: int):
    """(tokens int32[K], length int32[]) of a plan's first step (length 0 when the plan has none)."""
    toks, lens, present = segments(space, plan, 1, k)
    return toks[0], jnp.where(present[0], lens[0], 0)


def plan_actions(world: TextWorld, plan, num_steps: int, commands=None):
    """Jittable: the first `num_steps` steps of plan tokens int32[L] as action ids.

    Returns (actions int32[S] (-1 where a step is absent or matches no command), matched bool[S], present
    bool[S]). `commands`: an (int32[A, K], int32[A]) table; default the world's static one."""
    ct, cl = world.commands() if commands is None else commands
    toks, lens, present = segments(world.space, plan, num_steps, ct.shape[-1])
    act, ok = jax.vmap(lambda t, n: match_command(t, n, ct, cl))(toks, lens)
    ok &= present
    return jnp.where(ok, act, -1), ok, present


def feedback_tokens(world: TextWorld, text, text_len, length: int):
    """int32[length]: an observation's first line, up to and including the first `stop_token` (0-padded)."""
    text = jnp.asarray(text, jnp.int32)
    pos = jnp.arange(text.shape[0])
    hit = (text == world.stop_token) & (pos < text_len)
    end = jnp.where(jnp.any(hit), jnp.argmax(hit) + 1, text_len)
    n = jnp.minimum(end, length)
    out = jnp.zeros((length,), jnp.int32).at[:min(length, text.shape[0])].set(text[:length])
    return jnp.where(jnp.arange(length) < n, out, 0)


def plan_tokens(world: TextWorld, actions, start_step, length: int, commands=None, *, eos: bool = True):
    """Jittable: plan tokens `step s: cmd step s+1: cmd ... <eos>` of action ids int32[S] (-1 = no step).

    Steps that would not fit whole in `length` tokens (with the `<eos>`) are dropped. Returns (tokens int32[length]
    0-padded, n int32[], steps kept int32[])."""
    ct, cl = world.commands() if commands is None else commands
    space = world.space
    actions = jnp.asarray(actions, jnp.int32)
    s = actions.shape[0]
    k = ct.shape[-1]
    a = jnp.maximum(actions, 0)
    valid = (actions >= 0) & (cl[a] > 0)
    valid = jnp.cumprod(valid.astype(jnp.int32)).astype(bool)  # a step after a missing one ends the plan
    step_len = jnp.where(valid, 1 + cl[a], 0)
    fits = jnp.cumsum(step_len) + int(eos) <= length
    keep = valid & fits
    marks = space.step(jnp.asarray(start_step, jnp.int32) + jnp.arange(s))
    seg = jnp.concatenate([marks[:, None], ct[a]], 1)  # [S, 1 + K]
    seg_mask = (jnp.arange(1 + k)[None] < step_len[:, None]) & keep[:, None]
    flat, fmask = seg.reshape(-1), seg_mask.reshape(-1)
    if eos:
        flat = jnp.concatenate([flat, jnp.array([space.id("<eos>")], jnp.int32)])
        fmask = jnp.concatenate([fmask, jnp.ones((1,), bool)])
    pos = jnp.where(fmask, jnp.cumsum(fmask) - 1, length)
    out = jnp.zeros((length,), jnp.int32).at[pos].set(flat, mode="drop")
    return out, jnp.sum(fmask).astype(jnp.int32), jnp.sum(keep).astype(jnp.int32)


def rows_plan_tokens(world: TextWorld, rows, lens, start_step, length: int, *, eos: bool = True):
    """`plan_tokens` of per-step command texts rows int32[S, K] / lens int32[S] (0: no step; a step after one ends
    the plan): for commands read from state-dependent tables (ALFWorld's). Returns as `plan_tokens`."""
    lens = jnp.asarray(lens, jnp.int32)
    s = lens.shape[0]
    return plan_tokens(world, jnp.where(lens > 0, jnp.arange(s), -1), start_step, length, commands=(rows, lens),
                       eos=eos)


# ------------------------------------------------------------------------------------------------ ALFWorld
def alfworld_command_tokens(world: TextWorld, scene, gs, layout):
    """Jittable: (int32[A, K], int32[A]) env tokens of every ALFWorld command id in state `gs` of `scene`
    (one game; vmap for batches), in the layout of `envs.alfworld.commands` and the texts of `command_text`:
    `envs.alfworld.commands.command_tokens` with the world's templates and K = world.max_command_len."""
    from emac_jax.envs.alfworld.commands import command_tokens

    if world.templates is None:
        raise ValueError(f"alfworld_command_tokens: TextWorld {world.name!r} has no ALFWorld templates; build it "
                         "with TextWorld.for_alfworld(games).")
    return command_tokens(world.templates, world.max_command_len, scene, gs, layout)
