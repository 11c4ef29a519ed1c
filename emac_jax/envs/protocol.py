"""The skill-level environment protocol: what EMAC+'s training, agents and experiments may ask of a world.

Both worlds implement `Env`: the ALFWorld twin (`envs.alfworld.AlfworldEnv`) and the MJX tabletop skill
environment (`envs.tabletop.SkillEnv`). Training code takes any `Env` and never asks which world it holds:

    state = env.reset(rng)                     # brax.envs.base.State; state.obs an envs.core.Observation
    state = env.step(state, action)            # action: int32[] command id in [0, env.num_actions)
    env.task_id(state), env.won(state)         # int32[] in [0, env.num_tasks), bool[]
    env.expert_action(state)                   # int32[]: the privileged scripted expert (reads the full state)
    tokens, lens = env.command_table(state)    # int32[A, K], int32[A]: every command id's text in env tokens
    env.horizon, env.command_width             # skills per episode, K (static ints)
    env.fingerprint()                          # JSON-able: what identifies the env in a stage cache

Every method is written for one environment (vmap for batches), as in Brax's `Env`. A command id whose text
names nothing in the current state has length 0 in the command table.
"""

from __future__ import annotations

import abc
from typing import Any

import jax
from brax.envs.base import State

__all__ = ["Env", "State"]


class Env(abc.ABC):
    """A skill-level environment (one instance; vmap its methods for a batch). Subclasses set the static sizes."""

    @property
    @abc.abstractmethod
    def num_actions(self) -> int:
        """A: the size of the command-id space (static)."""

    @property
    @abc.abstractmethod
    def num_tasks(self) -> int:
        """How many distinct task ids `task_id` returns (ALFWorld: the games of the set; tabletop: task rows)."""

    @property
    @abc.abstractmethod
    def horizon(self) -> int:
        """The number of skills an episode is given by default."""

    @property
    @abc.abstractmethod
    def command_width(self) -> int:
        """K: the width of `command_table`'s token rows (static)."""

    @abc.abstractmethod
    def reset(self, rng: jax.Array) -> State:
        """A fresh episode."""

    @abc.abstractmethod
    def step(self, state: State, action: jax.Array) -> State:
        """One skill (command id int32[])."""

    @abc.abstractmethod
    def task_id(self, state: State) -> jax.Array:
        """int32[] in [0, num_tasks): the task of the episode (what per-task statistics are keyed by)."""

    @abc.abstractmethod
    def won(self, state: State) -> jax.Array:
        """bool[]: the episode's task is achieved in `state`."""

    @abc.abstractmethod
    def expert_action(self, state: State) -> jax.Array:
        """int32[]: the command the privileged scripted expert takes in `state` (it replans every step)."""

    @abc.abstractmethod
    def command_table(self, state: State | None = None) -> tuple[jax.Array, jax.Array]:
        """`(tokens int32[A, K], len int32[A])`: the text of every command id in env tokens. Worlds whose
        commands depend on the state (ALFWorld's) need `state`; static tables ignore it."""

    @abc.abstractmethod
    def fingerprint(self) -> Any:
        """A JSON-able value that changes whenever the env would produce other episodes (stage caches key on it)."""
