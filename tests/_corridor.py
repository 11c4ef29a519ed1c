"""A tiny symbolic text world for the expert's tests (the envs.core protocol, compiles in a second).

Rooms 0..N-1 in a row; door i joins rooms i and i+1 and starts open or closed. Task: "go to room g". Commands:
"go to room i" (executes when i is next to the agent's room and the door between is open), "open door i"
(executes when door i is next to the agent). A command that does not execute answers "nothing happens ." and sets
`info["valid"] = False`. Every command but going to the current room is admissible, so a planner can fail.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from emac_jax.agents.textworld import TextWorld
from emac_jax.agents.tokens import TokenSpace
from emac_jax.envs.core import Observation, State

N = 5
WORDS = ("<pad>", ".", "you", "are", "in", "room", "door", "is", "open", "closed", "go", "to", "nothing", "happens",
         *[str(i) for i in range(N)])
IDX = {w: i for i, w in enumerate(WORDS)}
TEXT_LEN = 48


def encode(text: str) -> np.ndarray:
    return np.array([IDX[w] for w in text.split()], np.int32)


COMMANDS = tuple([f"go to room {i}" for i in range(N)] + [f"open door {i}" for i in range(N - 1)])


def world() -> TextWorld:
    toks = [encode(c) for c in COMMANDS]
    k = max(len(t) for t in toks)
    return TextWorld(name="corridor", space=TokenSpace(env_vocab=len(WORDS), max_steps=12),
                     command_tokens=np.stack([np.pad(t, (0, k - len(t))) for t in toks]),
                     command_len=np.array([len(t) for t in toks], np.int32), words=WORDS, joiner=" ",
                     stop_token=IDX["."], success_key="won", ok_key="valid", max_command_len=k,
                     encoder=lambda s: encode(s))


def _w(word):
    return jnp.int32(IDX[word])


def _text(room, doors, fb, fb_n):
    parts = [(fb, fb_n), (jnp.stack([_w("you"), _w("are"), _w("in"), _w("room"), room + IDX["0"], _w(".")]), 6)]
    for i in range(N - 1):
        parts.append((jnp.stack([_w("door"), jnp.int32(IDX[str(i)]), _w("is"),
                                 jnp.where(doors[i], _w("open"), _w("closed")), _w(".")]), 5))
    from emac_jax.agents.tokens import pack
    toks, n, _ = pack(parts, TEXT_LEN)
    return toks, n


class Corridor:
    num_actions = len(COMMANDS)

    def __init__(self, max_steps: int = 8):
        self.max_steps = max_steps
        self.task_tokens = np.stack([np.pad(encode(f"go to room {g}"), (0, 2)) for g in range(N)])

    def _obs(self, ps, fb, fb_n):
        text, n = _text(ps["room"], ps["doors"], fb, fb_n)
        adm = jnp.ones((self.num_actions,), bool).at[ps["room"]].set(False)
        return Observation(image=jnp.zeros((1, 1, 3), jnp.uint8), text=text, text_len=n,
                           task=jnp.asarray(self.task_tokens)[ps["goal"]], task_len=jnp.int32(4), admissible=adm)

    def reset_to(self, room, goal, doors) -> State:
        ps = {"room": jnp.int32(room), "goal": jnp.int32(goal), "doors": jnp.asarray(doors, bool),
              "steps": jnp.int32(0)}
        zero = jnp.float32(0)
        return State(pipeline_state=ps, obs=self._obs(ps, jnp.zeros((4,), jnp.int32), 0), reward=zero, done=zero,
                     metrics={"won": zero}, info={"valid": jnp.bool_(True)})

    def reset(self, key) -> State:
        k1, k2, k3 = jax.random.split(key, 3)
        room = jax.random.randint(k1, (), 0, N)
        goal = (room + jax.random.randint(k2, (), 1, N)) % N
        return self.reset_to(room, goal, jax.random.bernoulli(k3, 0.5, (N - 1,)))

    def step(self, state: State, action) -> State:
        ps = state.pipeline_state
        room, doors = ps["room"], ps["doors"]
        action = jnp.asarray(action, jnp.int32)
        is_go = action < N
        tgt = jnp.where(is_go, action, action - N)
        door = jnp.minimum(room, tgt)
        go_ok = is_go & (jnp.abs(tgt - room) == 1) & doors[jnp.clip(door, 0, N - 2)]
        open_ok = ~is_go & ((tgt == room) | (tgt == room - 1)) & ~doors[jnp.clip(tgt, 0, N - 2)]
        ok = go_ok | open_ok
        room = jnp.where(go_ok, tgt, room)
        doors = jnp.where(open_ok, doors.at[jnp.clip(tgt, 0, N - 2)].set(True), doors)
        ps = {**ps, "room": room, "doors": doors, "steps": ps["steps"] + 1}
        num = jnp.int32(IDX["0"]) + tgt
        fb = jnp.where(ok, jnp.where(is_go, jnp.stack([_w("you"), _w("are"), _w("in"), _w(".")]),
                                     jnp.stack([_w("door"), num, _w("open"), _w(".")])),
                       jnp.stack([_w("nothing"), _w("happens"), _w("."), 0]))
        fb_n = jnp.where(ok, 4, 3)
        won = (room == ps["goal"]).astype(jnp.float32)
        done = jnp.maximum(won, (ps["steps"] >= self.max_steps).astype(jnp.float32))
        return state.replace(pipeline_state=ps, obs=self._obs(ps, fb, fb_n), reward=won, done=done,
                             metrics={**state.metrics, "won": won}, info={**state.info, "valid": ok})


def expert_plan(room: int, goal: int, doors) -> list[int]:
    """The shortest command sequence (host): open each closed door on the way, then go through it."""
    out, r = [], room
    step = 1 if goal > room else -1
    while r != goal:
        d = min(r, r + step)
        if not doors[d]:
            out.append(N + d)
        out.append(r + step)
        r += step
    return out
