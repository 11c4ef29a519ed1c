"""AlfworldTextEnv (textworld.gym's batch interface) replays recorded real-engine transcripts string for string."""

from __future__ import annotations

import gzip
import json
import os

import pytest

DATA = os.environ.get("ALFWORLD_DATA")
pytestmark = pytest.mark.skipif(not DATA, reason="ALFWORLD_DATA is not set")


def _transcripts(n):
    with gzip.open(os.path.join(DATA, "transcripts", "valid_seen.jsonl.gz"), "rt") as f:
        rows = [json.loads(line) for line in f]
    return rows[:n]


def test_batch_interface_matches_real_engine_transcripts():
    from emac_jax.envs.alfworld import AlfworldTextEnv

    rows = _transcripts(6)  # 3 games x (expert, random)
    files = [os.path.join(DATA, "json_2.1.1", r["game"]) for r in rows]
    env = AlfworldTextEnv(files, batch_size=len(files))
    obs, infos = env.reset()
    assert set(infos) >= {"admissible_commands", "won", "gamefile", "extra.gamefile"}
    assert obs == [r["reset"]["obs"] for r in rows]
    assert infos["admissible_commands"] == [r["reset"]["admissible"] for r in rows]
    assert infos["gamefile"] == files
    for k in range(max(len(r["steps"]) for r in rows)):
        cmds = [r["steps"][k]["cmd"] if k < len(r["steps"]) else "look" for r in rows]
        obs, scores, dones, infos = env.step(cmds)
        for i, r in enumerate(rows):
            if k < len(r["steps"]):
                s = r["steps"][k]
                assert obs[i] == s["obs"], (i, k)
                assert infos["admissible_commands"][i] == s["admissible"], (i, k)
                assert (infos["won"][i], dones[i], scores[i]) == (s["won"], s["done"], float(s["won"]))
            else:  # finished slots stay finished and repeat their last observation
                assert dones[i] == r["steps"][-1]["done"]


def test_slots_cycle_through_games_when_batch_is_smaller():
    from emac_jax.envs.alfworld import AlfworldTextEnv

    rows = _transcripts(6)[::2]
    files = [os.path.join(DATA, "json_2.1.1", r["game"]) for r in rows]
    env = AlfworldTextEnv(files, batch_size=2, max_episode_steps=2)
    _, infos = env.reset()
    assert infos["gamefile"] == files[:2]
    _, _, dones, _ = env.step(["look", "look"])
    assert dones == [False, False]
    _, _, dones, _ = env.step(["look", "inventory"])
    assert dones == [True, True]
    obs, infos = env.reset()
    assert infos["gamefile"] == [files[2], files[0]]
    assert obs[0] == rows[2]["reset"]["obs"]
