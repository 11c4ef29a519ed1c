"""Small EMAC+ setups that exercise every part of the step in seconds: for tests, benchmarks and smoke tests.

    from emac_jax.testing import tiny_emac
    config, env, kw = tiny_emac()                  # 2 blocks at 16 px, the tiny VLM, a tiny expert LM
    init, step = make_emac(config, env, **kw)

Models are randomly initialised (nothing is trained or downloaded): these setups measure speed and check
semantics, not learning.
"""

from __future__ import annotations

import jax

__all__ = ["SETTINGS", "tiny_emac"]

SETTINGS = {
    # the smallest: the tiny VLM, 2 blocks at 16 px, 2 environments x 2 skills (the tests)
    "tiny": dict(vision="tiny", blocks=2, image_size=16, num_envs=2, horizon=2, batch_size=4, num_batches=2,
                 skill=dict(travel=4, descend=2, grip=1, lift=2, settle=1), max_skill_steps=2),
    # quick: as tiny with 16 environments x 3 skills (experiments/benchmarks/emac_step.py --quick)
    "quick": dict(vision="tiny", blocks=2, image_size=16, num_envs=16, horizon=3, batch_size=16, num_batches=2,
                  skill=dict(travel=4, descend=2, grip=1, lift=2, settle=1), max_skill_steps=3),
    # small: the small VLM, 3 blocks at 64 px, 16 environments x 4 skills
    "small": dict(vision="small", blocks=3, image_size=64, num_envs=16, horizon=4, batch_size=16, num_batches=4,
                  skill=dict(travel=6, descend=3, grip=2, lift=3, settle=2), max_skill_steps=4),
}


def tiny_emac(setting: str = "tiny", *, domain: str = "tamp", seed: int = 0, **config_overrides):
    """`(config, env, make_emac_kwargs)` of a named setting (see `SETTINGS`) in a tabletop `domain`
    (tamp, push, manipulation).

    `config_overrides` go to `emac_config` over the setting's defaults (e.g. `iterations=8`).
    """
    from emac_jax.agents import expert as ex
    from emac_jax.agents.textworld import TextWorld
    from emac_jax.envs.tabletop import make_skill_env
    from emac_jax.nn import DecoderLM, get_preset, init_vlm
    from emac_jax.train.emac import emac_config

    if setting not in SETTINGS:
        raise ValueError(f"tiny_emac: unknown setting {setting!r}; choose one of {sorted(SETTINGS)}")
    s = SETTINGS[setting]
    env = make_skill_env(domain, num_objects=s["blocks"], min_objects=s["blocks"], max_objects=s["blocks"],
                         stack_prob=0.0, image_size=s["image_size"], max_skill_steps=s["max_skill_steps"],
                         skill=s["skill"])
    world = TextWorld.for_tabletop(env)
    espec = ex.ExpertSpec(world.space, prompt_len=96, plan_len=16, memory_len=16, feedback_len=8,
                          memory_plan_len=16, max_candidates=8, replan_steps=2)
    vcfg = get_preset(s["vision"], lm={"vocab_size": world.space.vocab_size, "max_len": 160},
                      vit={"image_size": s["image_size"]})
    model, params = init_vlm(vcfg, jax.random.key(seed))
    lm = DecoderLM(vcfg.lm)
    cfg = dict(num_envs=s["num_envs"], horizon=s["horizon"], iterations=4, epochs=1, batch_size=s["batch_size"],
               num_batches=s["num_batches"], buffer_capacity=32, learning_rate=1e-2, warmup_steps=0, history_len=1,
               lora_steps=1)
    cfg.update(config_overrides)
    kw = dict(vlm=(model, params), expert=(lm, params["lm"]), world=world, expert_spec=espec)
    return emac_config(**cfg), env, kw
