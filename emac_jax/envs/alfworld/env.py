"""`AlfworldEnv`: the twin behind the project's environment protocol (Brax `State`, `Observation`).

    env = AlfworldEnv(load_games(paths))
    state = env.reset(rng)              # a random game of the set
    state = env.reset_to(env.scene(i))  # game i
    state = env.step(state, action)     # action: int32[] command id (see commands.py)

Everything is for one environment; `jax.vmap` (or Brax's `VmapWrapper`) batches. `state.pipeline_state` is an
`AlfState` carrying the game's `Scene` with its `GameState`, so one compiled step serves a batch that mixes games.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import struct

from ..core import Observation, State
from ..protocol import Env
from .commands import Layout, command_templates, command_tokens
from .engine import GameState, game_step, init_game, intro_text
from .render import render_image
from .scene import GameSet, Scene

__all__ = ["AlfState", "AlfworldEnv", "jit_reset_to", "jit_reset_batch", "jit_step"]


@struct.dataclass
class AlfState:
    """`State.pipeline_state` of the twin: the game's arrays and its dynamic state."""

    scene: Scene
    game: GameState
    steps: jax.Array  # int32[]


class AlfworldEnv(Env):
    """The ALFWorld twin over a `GameSet` (from `load_games`), an `envs.protocol.Env`.

    Attributes:
      num_actions: A, size of the command-id space (`Limits.num_actions`).
      layout: the `Layout` of command ids; vocab: the `Vocab` of text tokens.
    Args:
      render: draw the egocentric image inside the step (else `obs.image` is a zero uint8[S, S, 3]).
      horizon: the commands an episode is given by default.
      command_width: K, the token width of `command_table` (longer command texts get length 0).
    """

    def __init__(self, games: GameSet, *, render: bool = True, horizon: int = 30, command_width: int = 16):
        self.games = games
        self.limits = games.limits
        self.layout = Layout(games.limits)
        self.vocab = games.vocab
        self.text_spec = games.text
        self.render = render
        self._horizon = int(horizon)
        self._width = int(command_width)
        self.templates = command_templates(games)

    # Two envs over the same GameSet object with the same settings are interchangeable: equal, one hash, so a jit
    # with the env static compiles once for both (e.g. a text-only env built per call over a run's games).
    def _key(self):
        return (id(self.games), self.render, self._horizon, self._width)

    def __eq__(self, other):
        return type(other) is type(self) and other.games is self.games and other._key() == self._key()

    def __hash__(self):
        return hash((type(self), *self._key()))

    @property
    def num_actions(self) -> int:
        return self.layout.num_actions

    @property
    def num_tasks(self) -> int:
        """The games of the set (`task_id` is the game's index)."""
        return len(self.games)

    @property
    def horizon(self) -> int:
        return self._horizon

    @property
    def command_width(self) -> int:
        return self._width

    def task_id(self, state: State) -> jax.Array:
        return jnp.maximum(state.info["game"], 0).astype(jnp.int32)

    def won(self, state: State) -> jax.Array:
        return state.pipeline_state.game.won

    def expert_action(self, state: State) -> jax.Array:
        """The privileged expert (`expert.privileged_policy`: it knows every object's receptacle)."""
        from .expert import privileged_policy

        return privileged_policy(state.pipeline_state.scene, state.pipeline_state.game, self.layout)

    def command_table(self, state: State | None = None) -> tuple[jax.Array, jax.Array]:
        """The commands of `state` (receptacle and object names, the held object, the receptacles at the agent's
        location; `commands.command_tokens`), jittable; ids that name nothing have length 0."""
        if state is None:
            raise ValueError("AlfworldEnv.command_table: the twin's commands depend on the state; pass `state`.")
        ps = state.pipeline_state
        return command_tokens(self.templates, self._width, ps.scene, ps.game, self.layout)

    def fingerprint(self) -> dict:
        """The games' canonical paths (the same games under another spelling of $ALFWORLD_DATA -- relative, a
        symlink -- fingerprint alike), the limits, rendering and the command layout's version."""
        import os

        from .commands import LAYOUT_VERSION
        return {"alfworld": [os.path.realpath(str(i.path)) for i in self.games.infos], "limits": repr(self.limits),
                "render": self.render, "command_layout": LAYOUT_VERSION}

    def scene(self, i) -> Scene:
        """The Scene of game i (int or int32[])."""
        return jax.tree.map(lambda x: x[i], self.games.scenes)

    def _image(self, scene, gs):
        s = self.limits.image_size
        if not self.render:
            return jnp.zeros((s, s, 3), jnp.uint8)
        return render_image(scene, gs, size=s)

    def reset(self, rng: jax.Array) -> State:
        """A random game of the set, at its start; `info["game"]` is its index in the set."""
        i = jax.random.randint(rng, (), 0, len(self.games))
        state = self.reset_to(self.scene(i))
        return state.replace(info={**state.info, "game": i.astype(jnp.int32)})

    def reset_to(self, scene: Scene) -> State:
        """The given game at its start (`info["game"]` is -1: the scene's index in the set is unknown here)."""
        from .commands import admissible_mask
        gs = init_game(scene)
        text, n = intro_text(scene, gs, self.text_spec, self.layout)
        obs = Observation(image=self._image(scene, gs), text=text, text_len=jnp.minimum(n, self.limits.max_text),
                          task=scene.task, task_len=scene.task_len,
                          admissible=admissible_mask(scene, gs, self.layout))
        zero = jnp.float32(0.0)
        return State(pipeline_state=AlfState(scene=scene, game=gs, steps=jnp.int32(0)), obs=obs, reward=zero,
                     done=zero, metrics={"won": zero},
                     info={"valid": jnp.bool_(True), "text_overflow": n > self.limits.max_text,
                           "game": jnp.int32(-1)})

    def step(self, state: State, action: jax.Array) -> State:
        """One command id. reward 1 on the step that wins; done once won (stays 1)."""
        ps = state.pipeline_state
        gs, text, n, adm, ok = game_step(ps.scene, ps.game, jnp.asarray(action, jnp.int32), self.text_spec,
                                         self.layout, adm=state.obs.admissible)
        obs = Observation(image=self._image(ps.scene, gs), text=text, text_len=jnp.minimum(n, self.limits.max_text),
                          task=ps.scene.task, task_len=ps.scene.task_len, admissible=adm)
        won = gs.won.astype(jnp.float32)
        reward = won - ps.game.won.astype(jnp.float32)
        # keep every info/metrics key (Brax wrappers store theirs there), update ours
        return state.replace(pipeline_state=AlfState(scene=ps.scene, game=gs, steps=ps.steps + 1), obs=obs,
                             reward=reward, done=won, metrics={**state.metrics, "won": won},
                             info={**state.info, "valid": ok, "text_overflow": n > self.limits.max_text})


# Host loops that step one game at a time (the conformance check, the expert's walkthrough) share these: one compiled
# program per env (a static argument: equal envs, those over one GameSet, share it) and shape, instead of a new jit
# (or eager op-by-op dispatch, ~2 s a reset) per caller.
@functools.partial(jax.jit, static_argnums=0)
def jit_reset_to(env: AlfworldEnv, scene: Scene) -> State:
    """`env.reset_to(scene)`, compiled."""
    return env.reset_to(scene)


@functools.partial(jax.jit, static_argnums=0)
def jit_reset_batch(env: AlfworldEnv, scenes: Scene) -> State:
    """`jax.vmap(env.reset_to)(scenes)` (scenes with a leading batch axis), compiled once per env and batch size:
    the start states of any games of its set."""
    return jax.vmap(env.reset_to)(scenes)


@functools.partial(jax.jit, static_argnums=0)
def jit_step(env: AlfworldEnv, state: State, action) -> State:
    """`env.step(state, action)`, compiled."""
    return env.step(state, action)

