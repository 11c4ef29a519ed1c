"""Optional hidden dynamics (off unless wrapped): rules the text world does not mention.

`HiddenDynamics(env, sticky=True, slip_every=3)` wraps an `AlfworldEnv`:
  - sticky receptacles: about half of the openable receptacles (fixed per receptacle, from its name token and
    number) stick: the first `open` fails (`Nothing happens.`, nothing changes), the second opens it;
  - slipping objects: every `slip_every`-th admissible `take` of an episode slips (`Nothing happens.`, the
    object stays where it was).
The twin's own semantics are untouched: the wrapper only turns such commands into the never-admissible `noop`,
and keeps its memory in `state.info` (`sticky_tried: bool[R]`, `takes: int32[]`). For the "learns environment
dynamics" experiments; never on for conformance.
"""

from __future__ import annotations

import jax.numpy as jnp

from ..core import State
from .commands import KINDS

__all__ = ["HiddenDynamics", "sticky_mask"]


def sticky_mask(scene):
    """bool[R]: which receptacles stick (openable ones with an odd hash of name token and number)."""
    h = scene.recep_name.astype(jnp.uint32) * jnp.uint32(2654435761) + scene.recep_k.astype(jnp.uint32) * 40503
    return scene.recep_openable & ((h >> 7) % 2 == 1)


class HiddenDynamics:
    """Wraps an AlfworldEnv with sticky receptacles and slipping objects (see module docstring)."""

    def __init__(self, env, *, sticky: bool = True, slip_every: int = 0):
        self.env, self.sticky, self.slip_every = env, sticky, int(slip_every)

    def __getattr__(self, name):
        return getattr(self.env, name)

    def _init(self, state: State) -> State:
        R = state.pipeline_state.scene.recep_valid.shape[0]
        return state.replace(info={**state.info, "sticky_tried": jnp.zeros((R,), bool), "takes": jnp.int32(0)})

    def reset(self, rng) -> State:
        return self._init(self.env.reset(rng))

    def reset_to(self, scene) -> State:
        return self._init(self.env.reset_to(scene))

    def step(self, state: State, action) -> State:
        layout = self.env.layout
        scene = state.pipeline_state.scene
        action = jnp.asarray(action, jnp.int32)
        kind, arg = layout.split(action)
        admissible = state.obs.admissible[action]
        tried, takes = state.info["sticky_tried"], state.info["takes"]
        r = jnp.clip(arg, 0, tried.shape[0] - 1)
        stuck = jnp.bool_(False)
        if self.sticky:
            stuck = admissible & (kind == KINDS.index("open")) & sticky_mask(scene)[r] & ~tried[r]
            tried = tried.at[r].set(tried[r] | ((kind == KINDS.index("open")) & admissible))
        slip = jnp.bool_(False)
        is_take = admissible & (kind == KINDS.index("take"))
        if self.slip_every > 0:
            takes = takes + is_take
            slip = is_take & (takes % self.slip_every == 0)
        act = jnp.where(stuck | slip, layout.id("noop"), action)
        new = self.env.step(state, act)
        return new.replace(info={**new.info, "sticky_tried": tried, "takes": takes})
