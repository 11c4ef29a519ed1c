"""Replays every real-engine transcript (`$ALFWORLD_DATA/transcripts`) through the twin and the Python reference.

For each of the 340 filtered games of valid_seen and valid_train, two recorded trajectories (ALFWorld's expert,
and random admissible + invalid commands): the observation string, the admissible set, `won` and `done` after
every command must equal the real engine's. Skipped when ALFWORLD_DATA is unset.
"""

from __future__ import annotations

import collections
import gzip
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

DATA = os.environ.get("ALFWORLD_DATA")
pytestmark = pytest.mark.skipif(not DATA, reason="ALFWORLD_DATA is not set")


def _transcripts():
    out = []
    for split in ("valid_seen", "valid_train"):
        with gzip.open(os.path.join(DATA, "transcripts", f"{split}.jsonl.gz"), "rt") as f:
            out += [json.loads(line) for line in f]
    return out


class _Diffs:
    def __init__(self):
        self.count = collections.Counter()
        self.first = []

    def check(self, kind, game, ctx, twin, real):
        if twin != real:
            self.count[kind] += 1
            if len(self.first) < 5:
                self.first.append((kind, game, ctx, twin, real))
            return False
        return True


def test_twin_replays_every_transcript():
    from emac_jax.envs.alfworld import AlfworldEnv, admissible_commands, load_games

    trs = _transcripts()
    assert len(trs) == 680
    games = load_games([os.path.join(DATA, "json_2.1.1", t["game"]) for t in trs])
    env = AlfworldEnv(games, render=False)
    reset, step = jax.jit(jax.vmap(env.reset_to)), jax.jit(jax.vmap(env.step))
    noop = env.layout.id("noop")
    state = reset(games.scenes)
    diffs, alive, n_steps = _Diffs(), np.ones(len(trs), bool), 0

    def host(state):
        obs = games.vocab.decode_batch(state.obs.text, state.obs.text_len)
        mask = np.asarray(state.obs.admissible)
        loc, held = np.asarray(state.pipeline_state.game.loc), np.asarray(state.pipeline_state.game.held)
        adm = [admissible_commands(games.infos[i], env.layout, mask[i], loc[i], held[i]) for i in range(len(trs))]
        return obs, adm, np.asarray(state.pipeline_state.game.won), np.asarray(state.done)

    obs, adm, won, done = host(state)
    for i, t in enumerate(trs):
        alive[i] = (diffs.check("obs", t["game"], "reset", obs[i], t["reset"]["obs"])
                    & diffs.check("admissible", t["game"], "reset", sorted(adm[i]), t["reset"]["admissible"]))
    for k in range(max(len(t["steps"]) for t in trs)):
        acts = [adm[i].get(t["steps"][k]["cmd"], noop) if k < len(t["steps"]) else noop for i, t in enumerate(trs)]
        state = step(state, jnp.asarray(acts, jnp.int32))
        assert not bool(np.any(state.info["text_overflow"]))
        obs, adm, won, done = host(state)
        for i, t in enumerate(trs):
            if k >= len(t["steps"]) or not alive[i]:
                continue
            s, ctx = t["steps"][k], (k, t["steps"][k]["cmd"])
            n_steps += 1
            alive[i] = (diffs.check("obs", t["game"], ctx, obs[i], s["obs"])
                        & diffs.check("admissible", t["game"], ctx, sorted(adm[i]), s["admissible"])
                        & diffs.check("won/done", t["game"], ctx, (bool(won[i]), bool(done[i])),
                                      (s["won"], s["done"])))
    print(f"transcript replay: {n_steps} steps, divergences {dict(diffs.count)}")
    assert n_steps > 27000
    assert not diffs.count, diffs.first


def test_reference_replays_every_transcript():
    from emac_jax.envs.alfworld.info import load_info
    from emac_jax.envs.alfworld.reference import ReferenceGame

    diffs, cache = _Diffs(), {}
    for t in _transcripts():
        if t["game"] not in cache:
            cache[t["game"]] = load_info(os.path.join(DATA, "json_2.1.1", t["game"]))
        ref = ReferenceGame(cache[t["game"]])
        obs, adm, _ = ref.reset()
        ok = diffs.check("obs", t["game"], "reset", obs, t["reset"]["obs"])
        ok &= diffs.check("admissible", t["game"], "reset", adm, t["reset"]["admissible"])
        for k, s in enumerate(t["steps"]):
            if not ok:
                break
            obs, adm, won, done = ref.step(s["cmd"])
            ok = (diffs.check("obs", t["game"], k, obs, s["obs"]) & diffs.check("admissible", t["game"], k, adm,
                                                                                 s["admissible"])
                  & diffs.check("won/done", t["game"], k, (won, done), (s["won"], s["done"])))
    assert not diffs.count, diffs.first
