"""Step-by-step comparison of the twin with the real engine (textworld PddlEnv + AlfredDemangler(shuffle=False)).

Needs the optional extra `conformance` (`alfworld==0.4.2`, `textworld[pddl]==1.7.0`). Used by
`tests/test_alfworld_conformance.py` (a fixed sample) and `experiments/validate_alfworld.py` (every game).
Each game is played twice in both engines: with a walkthrough (a command list, e.g. the twin's expert's) and with
random admissible and invalid commands; after every command the observation, the admissible set, `won` and `done`
must agree.
"""

from __future__ import annotations

import dataclasses
import random

import jax.numpy as jnp

from .commands import admissible_commands
from .env import jit_reset_to, jit_step
from .scene import GameSet

__all__ = ["RealEngine", "Divergence", "compare_game", "divergence_summary", "real_engine_available",
           "INVALID_COMMANDS"]

INVALID_COMMANDS = ("jump", "take all", "go to", "put", "heat", "inventory please", "", "open the sky",
                    "close everything", "look around", "examine", "go to drawer 99", "use", "clean", "take")


def real_engine_available() -> bool:
    try:
        import alfworld.agents.environment.alfred_tw_env  # noqa: F401
        import textworld  # noqa: F401
    except Exception:  # noqa: BLE001 - any import failure means "not available"
        return False
    return True


class RealEngine:
    """One real game: `reset() -> (obs, sorted admissible, won)`, `step(cmd) -> (obs, admissible, won, done)`."""

    def __init__(self, path: str):
        import textworld
        from alfworld.agents.environment.alfred_tw_env import AlfredDemangler
        infos = textworld.EnvInfos(admissible_commands=True, won=True)
        self.env = textworld.start(path, request_infos=infos, wrappers=[AlfredDemangler(shuffle=False)])

    def reset(self):
        gs = self.env.reset()
        return gs.feedback, sorted(gs["admissible_commands"]), bool(gs["won"])

    def step(self, cmd: str):
        gs, _, done = self.env.step(cmd)
        return gs.feedback, sorted(gs["admissible_commands"]), bool(gs["won"]), bool(done)

    def close(self):
        self.env.close()


@dataclasses.dataclass
class Divergence:
    game: str
    mode: str
    step: int
    command: str
    field: str
    twin: object
    real: object


class _Twin:
    def __init__(self, env, games: GameSet, i: int, step_fn):
        self.env, self.games, self.i, self.step_fn = env, games, i, step_fn
        self.state = jit_reset_to(env, env.scene(i))

    def view(self):
        st = self.state
        gs = st.pipeline_state.game
        obs = self.games.vocab.decode(st.obs.text, st.obs.text_len)
        self.adm = admissible_commands(self.games.infos[self.i], self.env.layout, st.obs.admissible, int(gs.loc),
                                       int(gs.held))
        return obs, sorted(self.adm), bool(gs.won), bool(st.done)

    def step(self, cmd):
        a = self.adm.get(cmd, self.env.layout.id("noop"))
        self.state = self.step_fn(self.state, jnp.int32(a))
        if bool(self.state.info["text_overflow"]):
            raise RuntimeError("text_overflow: raise Limits.max_text")
        return self.view()


def compare_game(env, games: GameSet, i: int, *, walkthrough=(), seed: int = 0, n_random: int = 40,
                 invalid_rate: float = 0.1, interact_rate: float = 0.5, step_fn=None):
    """Plays game i in both engines (walkthrough, then random) and returns (list of Divergence, steps compared).

    Random commands: w.p. `invalid_rate` an invalid string, else an admissible command, drawn w.p.
    `interact_rate` among those that are not `go to` (to exercise take/put/open/heat/...)."""
    step_fn = step_fn or (lambda s, a: jit_step(env, s, a))
    path = games.infos[i].path
    out, n = [], 0
    real = RealEngine(path)  # loaded once (slow), reset per mode
    for mode in ("walkthrough", "random"):
        if mode == "walkthrough" and not walkthrough:
            continue
        twin = _Twin(env, games, i, step_fn)
        r_obs, r_adm, r_won = real.reset()
        t_obs, t_adm, t_won, _ = twin.view()
        fields = [("obs", t_obs, r_obs), ("admissible", t_adm, r_adm), ("won", t_won, r_won)]
        bad = [Divergence(path, mode, -1, "<reset>", f, a, b) for f, a, b in fields if a != b]
        rng = random.Random(seed)
        cmds = list(walkthrough) if mode == "walkthrough" else None
        k = 0
        while not bad:
            if mode == "walkthrough":
                if k >= len(cmds):
                    break
                cmd = cmds[k]
            else:
                if k >= n_random:
                    break
                other = [c for c in r_adm if not c.startswith("go to ")]
                if rng.random() < invalid_rate:
                    cmd = rng.choice(INVALID_COMMANDS)
                elif other and rng.random() < interact_rate:
                    cmd = rng.choice(other)
                else:
                    cmd = rng.choice(r_adm)
            r_obs, r_adm, r_won, r_done = real.step(cmd)
            t_obs, t_adm, t_won, t_done = twin.step(cmd)
            n += 1
            fields = [("obs", t_obs, r_obs), ("admissible", t_adm, r_adm), ("won", t_won, r_won),
                      ("done", t_done, r_done)]
            bad = [Divergence(path, mode, k, cmd, f, a, b) for f, a, b in fields if a != b]
            k += 1
            if r_done:
                break
        out += bad
    real.close()
    return out, n


def divergence_summary(divs) -> str:
    lines = [f"{len(divs)} divergences"]
    for d in divs[:10]:
        lines.append(f"  {d.game} [{d.mode} step {d.step}: {d.command!r}] {d.field}: twin={d.twin!r} "
                     f"real={d.real!r}")
    return "\n".join(lines)

