"""The environment protocol shared by the ALFWorld twin and the MJX tabletop skill environments.

EMAC+ acts at the level of *skills* (ALFWorld commands, tabletop action-dictionary entries), and sees each
state twice: as pixels (the visual world E_v) and as text (the parallel text world E_l). Every skill-level
environment in this package follows one protocol, Brax's:

    env.reset(rng: PRNGKey) -> State
    env.step(state: State, action: int32[]) -> State

with `State` being Brax's own `brax.envs.base.State` (fields `pipeline_state, obs, reward, done, metrics,
info`), so Brax's wrappers (`VmapWrapper`, `EpisodeWrapper`, `AutoResetWrapper`) compose with our
environments unchanged. `state.obs` is an `Observation` (below). Actions are int32 ids into the environment's
fixed command space of size `env.num_actions`; `obs.admissible` masks the ids that are valid now.

Batching is by `jax.vmap` (or Brax's `VmapWrapper`): every function here is written for one environment. What training asks
of an environment beyond `reset` and `step` is the protocol `envs.protocol.Env`.
"""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
from brax.envs.base import State
from flax import struct

__all__ = ["Observation", "State", "select"]


def select(pred: jax.Array, new, old):
    """`new` where `pred`, else `old`, leaf by leaf over two pytrees of one structure (env states, `mjx.Data`).

    `pred` is a bool[] (one environment, as under `vmap`) or broadcasts against every leaf. An `mjx.Data` inside
    the trees merges by MJX's own `Data.where`: under MuJoCo Warp (`impl="warp"`) the contact and constraint
    buffers are one array for the whole batch, not one per scene, so they are taken from `new` whole instead of
    being selected per scene (a plain `jnp.where` would give them a batch axis that Warp rejects). Those buffers
    are rebuilt by every physics step, so nothing that persists is lost.
    """
    mjx = sys.modules.get("mujoco.mjx")  # no mjx.Data can exist before MJX is imported (the ALFWorld twin needs none)
    is_data = (lambda x: False) if mjx is None else (lambda x: isinstance(x, mjx.Data))  # noqa: E731

    def leaf(n, o):
        return n.where(~pred, o) if is_data(n) else jnp.where(pred, n, o)

    return jax.tree.map(leaf, new, old, is_leaf=is_data)


@struct.dataclass
class Observation:
    """What the agent observes at one step (one environment; add a leading batch axis under vmap).

    Attributes:
      image: uint8[H, W, 3], the visual observation s_v.
      text: int32[L], tokens of the text observation s_l (the environment's `Vocab`), padded with 0.
      text_len: int32[], number of valid tokens in `text`.
      task: int32[Lt], tokens of the task instruction x_task, padded with 0.
      task_len: int32[], number of valid tokens in `task`.
      admissible: bool[A], which of the `A = env.num_actions` command ids are admissible now.
    """

    image: jax.Array
    text: jax.Array
    text_len: jax.Array
    task: jax.Array
    task_len: jax.Array
    admissible: jax.Array
