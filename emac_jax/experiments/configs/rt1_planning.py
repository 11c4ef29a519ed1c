"""Config of `python -m emac_jax.experiments.rt1_planning` (the paper's Table 3, RT-1 long-horizon pushing).

    python -m emac_jax.experiments.rt1_planning                          # preset "cpu": this 2-core CPU
    python -m emac_jax.experiments.rt1_planning --config.preset=gpu      # one GPU
    python -m emac_jax.experiments.rt1_planning --config.seeds=3

The same keys as `rt1_tamp` (models, stages A-C, EMAC+, evaluation) over the pushing scene (Language-Table style:
blocks of four colours, two of each, that the end effector pushes), whose three tasks are the paper's: task 1, push
the block closest to a corner to the other block of its colour; task 2, sort the blocks by colour into corners;
task 3, push the blocks of one side together without bringing over any from the other side. Few-shot, as the paper:
stage C clones `stage_c.num_envs` expert demonstrations, the three tasks drawn equally often (30: about 10 per task).
Pushing has no embodied-VQA questions (the paper reports task success only), so stage B is captions alone. The "cpu"
preset places 4 blocks (red and blue pairs) with episodes of 8 skills; "gpu" and "paper" all 8 blocks, 16 skills.
There is one scene distribution (`env.ood_objects` is None).
"""

from __future__ import annotations

from emac_jax.experiments import base_models
from emac_jax.experiments.configs import rt1_tamp
from emac_jax.experiments.configs import PRESETS, from_rt1_tamp  # noqa: F401 (PRESETS: the presets, re-exported)


def get_config(preset: str = "cpu"):
    c, big = from_rt1_tamp("rt1_planning", preset)
    blocks = 8 if big else 4
    skills = 16 if big else 8
    with c.unlocked():
        c.env.domain = "push"
        # its own base models where the package ships them (`experiments.base_models`), else stages A-C
        base_models.set_default_base(c, "push", preset, rt1_tamp.preset_arch(preset))
        c.env.num_objects = blocks
        c.env.id_objects = (blocks, blocks)
        c.env.ood_objects = None
        c.env.stack_prob = 0.0
        c.env.max_skill_steps = skills
        # few-shot: stage C's demonstrations; stages B, C and the evaluation share one compiled rollout (same
        # num_envs and num_steps)
        demos = 30
        for stage in (c.stage_b, c.stage_c, c.eval):
            stage.num_envs = demos
        for stage in (c.stage_a, c.stage_b, c.stage_c):
            stage.num_steps = skills
        c.stage_a.steps = 2000 if big else 150
        c.eval.rounds = 2 if big else 1
        # Table 3's comparison: the full loop and the frozen LLM (pi_ref, the pre-trained agent without task
        # fine-tuning, abla-1's setting, is always evaluated); add "abla" for the no-LM-pretraining row
        c.rows = ("emac", "frozen_llm")
    return c
