"""`AlfworldTextEnv`: the twin behind textworld.gym's batch interface (strings in, strings out).

    env = AlfworldTextEnv(game_files, batch_size=len(game_files))
    obs, infos = env.reset()                         # obs: list[str]; infos: dict of lists
    obs, scores, dones, infos = env.step(commands)   # commands: list[str], one per slot

This is what ALFWorld's `AlfredTWEnv.init_env(batch_size)` hands to ReAct- and Reflexion-style agents, so their
loops run unchanged. `infos` holds `admissible_commands` (sorted), `won`, `gamefile` and `extra.gamefile`. With
`batch_size == len(game_files)`, slot i plays `game_files[i]`; otherwise each `reset()` deals the next
`batch_size` games in order, cycling. A slot that is done ignores further commands until the next `reset()`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .commands import admissible_commands
from .env import AlfworldEnv
from .scene import Limits, load_games

__all__ = ["AlfworldTextEnv"]


class AlfworldTextEnv:
    """Batched string interface over the jitted twin.

    Args:
      game_files: `game.tw-pddl` paths (or their folders).
      batch_size: number of parallel slots.
      max_episode_steps: if set, a slot is done after this many steps (as textworld.gym's option).
      limits: static `Limits` for the scenes.
    """

    def __init__(self, game_files, batch_size: int = 1, *, max_episode_steps: int | None = None,
                 limits: Limits | None = None):
        self.game_files = [str(p) for p in game_files]
        if not self.game_files:
            raise ValueError("AlfworldTextEnv: no game files given.")
        self.batch_size = int(batch_size)
        self.max_episode_steps = max_episode_steps
        self.games = load_games(self.game_files, limits)
        self.env = AlfworldEnv(self.games, render=False)
        self._reset = jax.jit(jax.vmap(self.env.reset_to))
        self._step = jax.jit(jax.vmap(self.env.step))
        self._next = 0
        self._state = None

    def _deal(self):
        n = len(self.game_files)
        idx = [(self._next + i) % n for i in range(self.batch_size)]
        self._next = (self._next + self.batch_size) % n
        return np.asarray(idx)

    def _view(self):
        st = self._state
        obs = self.games.vocab.decode_batch(st.obs.text, st.obs.text_len)
        mask = np.asarray(st.obs.admissible)
        loc = np.asarray(st.pipeline_state.game.loc)
        held = np.asarray(st.pipeline_state.game.held)
        self._adm = [admissible_commands(self.games.infos[g], self.env.layout, mask[i], loc[i], held[i])
                     for i, g in enumerate(self._slots)]
        won = [bool(w) for w in np.asarray(st.pipeline_state.game.won)]
        files = [self.game_files[g] for g in self._slots]
        infos = {"admissible_commands": [sorted(a) for a in self._adm], "won": won, "gamefile": files,
                 "extra.gamefile": files}
        return obs, infos

    def reset(self):
        """Starts `batch_size` games. Returns (obs: list[str], infos: dict of lists)."""
        self._slots = self._deal()
        scenes = jax.tree.map(lambda x: x[jnp.asarray(self._slots)], self.games.scenes)
        self._state = self._reset(scenes)
        self._steps = np.zeros(self.batch_size, np.int64)
        self._done = np.zeros(self.batch_size, bool)
        obs, infos = self._view()
        self._last_obs = list(obs)
        return obs, infos

    def step(self, commands):
        """One command per slot. Returns (obs, scores, dones, infos); scores are 1.0 once won."""
        if self._state is None:
            raise RuntimeError("AlfworldTextEnv.step called before reset().")
        if len(commands) != self.batch_size:
            raise ValueError(f"step got {len(commands)} commands for batch_size={self.batch_size}.")
        noop = self.env.layout.id("noop")
        acts = np.asarray([noop if self._done[i] else self._adm[i].get(str(c).strip(), noop)
                           for i, c in enumerate(commands)], np.int32)
        prev_state = self._state
        self._state = self._step(self._state, jnp.asarray(acts))
        if bool(np.any(np.asarray(self._state.info["text_overflow"]))):
            raise RuntimeError("an observation is longer than Limits.max_text tokens; pass a larger "
                               "Limits(max_text=...) to AlfworldTextEnv.")
        if self._done.any():  # finished slots keep their final state
            keep = jnp.asarray(self._done)
            self._state = jax.tree.map(
                lambda a, b: jnp.where(keep.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), prev_state, self._state)
        obs, infos = self._view()
        obs = [self._last_obs[i] if self._done[i] else o for i, o in enumerate(obs)]
        self._steps += ~self._done
        won = np.asarray(infos["won"])
        dones = won | self._done
        if self.max_episode_steps is not None:
            dones |= self._steps >= self.max_episode_steps
        self._done = dones
        self._last_obs = obs
        return obs, [float(w) for w in won], [bool(d) for d in dones], infos

    def close(self):
        self._state = None
