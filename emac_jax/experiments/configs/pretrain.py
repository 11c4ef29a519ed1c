"""Config of `python -m emac_jax.experiments.pretrain` (the base models: stages A-C at scale, measured and written).

    python -m emac_jax.experiments.pretrain --config.world=tamp --config.preset=gpu --workdir runs/pretrain_tamp
    python -m emac_jax.experiments.pretrain --config.world=tamp --config.out=emac_jax/pretrained/tamp ...  # ship

The keys are the world's experiment config (`rt1_tamp`, `rt1_planning`, `rt1_manipulation`) at the preset, trained
from nothing (`base="scratch"`), with the pretraining scale of the "gpu" preset: a larger stage-A corpus and more
steps, 20,000 fresh-scene VQA steps, stage C on 1,536 demonstration steps with VQA answers replayed beside them
(results/vqa.md: without them stage C's cloning on the projection undoes the answers). `measure`: how many episodes
and questions score the written models.
"""

from __future__ import annotations

import ml_collections

from emac_jax.experiments.configs import PRESETS  # noqa: F401 (re-exported)

WORLDS = ("tamp", "push", "manipulation")


def world_config(world: str, preset: str):
    """The experiment config of `world`'s base models at `preset` (a ValueError names the valid worlds)."""
    from emac_jax.experiments.configs import rt1_manipulation, rt1_planning, rt1_tamp

    if world not in WORLDS:
        raise ValueError(f"pretrain: config.world={world!r}; valid: {', '.join(WORLDS)} (ALFWorld's base models are "
                         "not built by this command yet: its stages A-C run inside `emac_jax.experiments.alfworld`).")
    return {"tamp": rt1_tamp, "push": rt1_planning, "manipulation": rt1_manipulation}[world].get_config(preset)


def get_config(preset: str = "cpu", world: str = "tamp") -> ml_collections.ConfigDict:
    c = world_config(world, preset)
    big = preset != "cpu"
    with c.unlocked():
        c.world = world
        c.base = "scratch"  # what this command trains
        # where the base models go ("": <workdir>/base); emac_jax/pretrained/<world> ships them
        c.out = ""
        if big:
            # the expert's LM at the CPU default's size ("expert"): the main job runs EMAC+ with it on a 2-core CPU
            # within minutes
            c.model.lm = "expert"
            # stage A: 12,288 scripted-expert episode steps (the CPU default: 192), 8,000 steps of 128 rows for the
            # expert; the VLM's frozen LM a second run of 200 steps on the same corpus (over the 8,000-step LM the
            # vision side learnt q2/q3 far slower: results/pretrain.md)
            c.stage_a.update(dict(num_envs=2048, steps=8000, batch_size=128, warmup_steps=200, vlm_steps=200))
            # stage B: captions, then 30,000 steps of 256 fresh VQA answers (results/vqa.md: q2/q3 still rising at
            # 20,000; results/pretrain.md)
            c.stage_b.update(dict(steps=1000, vqa_fresh=True, vqa_batch_size=256, vqa_steps=30000))
            # stage C: 256 demonstration episodes of 6 skills, 64 VQA answers replayed in every minibatch
            c.stage_c.update(dict(num_envs=256, steps=2000, batch_size=64, vqa_replay=64))
        # the written models' scores: the expert alone in the text world (episodes per family and distribution),
        # pi_ref (the evaluation's scenes and questions: eval.*)
        # (tasks_after_b: the VLM between stages B and C scored on the tasks too, not only on VQA)
        c.measure = ml_collections.ConfigDict(dict(expert_episodes=256 if big else 16, chunk=256 if big else 16,
                                                   tasks_after_b=False))
        c.rows = ("emac",)  # (unused: no EMAC+ runs here; checked as every experiment's)
    return c
