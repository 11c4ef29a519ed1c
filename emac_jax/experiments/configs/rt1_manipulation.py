"""Config of `python -m emac_jax.experiments.rt1_manipulation` (the paper's Table 4, RT-1 mobile manipulation).

    python -m emac_jax.experiments.rt1_manipulation                          # preset "cpu": this 2-core CPU
    python -m emac_jax.experiments.rt1_manipulation --config.preset=gpu      # one GPU
    python -m emac_jax.experiments.rt1_manipulation --config.seeds=3

The same keys as `rt1_tamp` (models, stages A-C, EMAC+, evaluation) over the manipulation scene: 3 blocks and 2
cans, a bowl and a drawer; a task is one of the paper's seven RT-1 skills (pick, place into the bowl or the drawer,
open / close the drawer, place upright, knock over). There is one scene distribution (`env.ood_objects` is None).
"""

from __future__ import annotations

from emac_jax.experiments import base_models
from emac_jax.experiments.configs import rt1_tamp
from emac_jax.experiments.configs import PRESETS, from_rt1_tamp  # noqa: F401 (PRESETS: the presets, re-exported)


def get_config(preset: str = "cpu"):
    c, big = from_rt1_tamp("rt1_manipulation", preset)
    with c.unlocked():
        c.env.domain = "manipulation"
        # its own base models where the package ships them (`experiments.base_models`), else stages A-C
        base_models.set_default_base(c, "manipulation", preset, rt1_tamp.preset_arch(preset))
        c.env.num_objects = 5
        c.env.id_objects = (5, 5)
        c.env.ood_objects = None
        c.env.stack_prob = 0.15
        # one skill per task: the attempt and up to two retries
        c.env.max_skill_steps = 3
        for stage in (c.stage_a, c.stage_b, c.stage_c):
            stage.num_steps = 3
        c.stage_a.steps = 2000 if big else 150
        # Table 4's comparison: the full loop and the frozen LLM (pi_ref, the no-task-fine-tuning row, is always
        # evaluated); add "abla" for the no-LM-pretraining row
        c.rows = ("emac", "frozen_llm")
    return c
