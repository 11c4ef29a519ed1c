"""Config of `python -m emac_jax.experiments.sweep`: the RT-1 TAMP pipeline (configs/rt1_tamp.py) plus a grid.

    python -m emac_jax.experiments.sweep --config.grid="emac.beta=0.05,0.1,0.5" --config.seeds=3
    python -m emac_jax.experiments.sweep --config.grid="emac.visual_noise=0,0.25,0.5;row=emac,frozen_llm"
    python -m emac_jax.experiments.sweep --config.grid="emac.beta=0.1,0.5;emac.epochs=1,2"   # 2 groups

`grid`: `key=v1,v2,...` parts joined by `;`. Value keys (one compiled program for all their settings and the
seeds): `emac.beta`, `emac.learning_rate`, `emac.lora_lr`, `emac.visual_noise`, `emac.text_noise` and `row`
(emac, abla, frozen_llm). Any other key of the config is static: each of its settings compiles its own program
(a group); the stages are shared between groups whenever their own config is unchanged (the cache).
"""

from __future__ import annotations

from emac_jax.experiments.configs import rt1_tamp

PRESETS = rt1_tamp.PRESETS


def get_config(preset: str = "cpu"):
    c = rt1_tamp.get_config(preset)
    c.grid = "emac.beta=0.05,0.1,0.5"
    c.seeds = 3  # per setting: the confidence intervals need at least 2
    c.rows = ("emac",)  # the row of settings that do not sweep `row`
    c.plot_metric = "id/p1"  # the metric of the sweep plot (any column of the table, e.g. ood/p2, id/q1)
    return c
