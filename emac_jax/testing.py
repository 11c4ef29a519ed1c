"""Small EMAC+ setups that exercise every part of the step in seconds: for tests, benchmarks and smoke tests.

    from emac_jax.testing import tiny_emac
    config, env, kw = tiny_emac()                  # 2 blocks at 16 px, the tiny VLM, a tiny expert LM
    init, step = make_emac(config, env, **kw)
    config, env, kw = tiny_emac(domain="alfworld")  # real valid_seen games of the ALFWorld twin (ALFWORLD_DATA)

Models are randomly initialised (nothing is trained or downloaded): these setups measure speed and check
semantics, not learning.
"""

from __future__ import annotations

import jax

__all__ = ["ALFWORLD_IMAGE_SIZE", "DISCRETE_METRICS", "SETTINGS", "tiny_emac"]

# the metrics two drivers of one EMAC+ iteration (fused, host loop, sharded, vmapped members) must agree on exactly
DISCRETE_METRICS = ("success", "steps", "invalid", "buffer/size", "replans/failed", "replans/verified")

SETTINGS = {
    # the smallest: the tiny VLM, 2 blocks at 16 px, 2 environments x 2 skills (the tests)
    "tiny": dict(vision="tiny", blocks=2, image_size=16, num_envs=2, horizon=2, batch_size=4, num_batches=2,
                 skill=dict(settle=1), max_skill_steps=2),
    # quick: as tiny with 16 environments x 3 skills (experiments/benchmarks/emac_step.py --quick)
    "quick": dict(vision="tiny", blocks=2, image_size=16, num_envs=16, horizon=3, batch_size=16, num_batches=2,
                  skill=dict(settle=1), max_skill_steps=3),
    # small: the small VLM, 3 blocks at 64 px, 16 environments x 4 skills
    "small": dict(vision="small", blocks=3, image_size=64, num_envs=16, horizon=4, batch_size=16, num_batches=4,
                  skill=dict(settle=2), max_skill_steps=4),
}


ALFWORLD_IMAGE_SIZE = 64  # the twin's smallest rendered frame


def tiny_emac(setting: str = "tiny", *, domain: str = "tamp", seed: int = 0, alfworld_games: int = 6,
              **config_overrides):
    """`(config, env, make_emac_kwargs)` of a named setting (see `SETTINGS`) in a tabletop `domain` (tamp, push,
    manipulation) or in the ALFWorld twin (`domain="alfworld"`).

    The ALFWorld setup plays the first `alfworld_games` games of `valid_seen` (task types taking turns) from
    `$ALFWORLD_DATA`, rendered at 64 px (the twin's smallest frame); the setting's blocks, image size and skill
    lengths are the tabletop's and do not apply to it. `config_overrides` go to `emac_config` over the setting's
    defaults (e.g. `iterations=8`).
    """
    from emac_jax.agents import expert as ex
    from emac_jax.agents.textworld import TextWorld
    from emac_jax.nn import DecoderLM, get_preset, init_vlm
    from emac_jax.train.emac import emac_config

    if setting not in SETTINGS:
        raise ValueError(f"tiny_emac: unknown setting {setting!r}; choose one of {sorted(SETTINGS)}")
    s = SETTINGS[setting]
    if domain == "alfworld":
        from emac_jax.envs.alfworld import AlfworldEnv, Limits, filtered_games, load_games
        from emac_jax.envs.alfworld.data import balanced_games

        if alfworld_games < 1:
            raise ValueError(f"tiny_emac: alfworld_games must be at least 1; got {alfworld_games}")
        image_size, plan_len = ALFWORLD_IMAGE_SIZE, 32
        games = load_games(balanced_games(filtered_games(None, "valid_seen"), alfworld_games),
                           Limits(image_size=image_size))
        env = AlfworldEnv(games)
        world = TextWorld.for_alfworld(games)
    else:
        from emac_jax.envs.tabletop import make_skill_env

        image_size, plan_len = s["image_size"], 16
        env = make_skill_env(domain, num_objects=s["blocks"], min_objects=s["blocks"], max_objects=s["blocks"],
                             stack_prob=0.0, image_size=image_size, max_skill_steps=s["max_skill_steps"],
                             skill=s["skill"])
        world = TextWorld.for_tabletop(env)
    espec = ex.ExpertSpec(world.space, prompt_len=96, plan_len=plan_len, memory_len=16, feedback_len=8,
                          memory_plan_len=16, max_candidates=8, replan_steps=2)
    vcfg = get_preset(s["vision"], lm={"vocab_size": world.space.vocab_size, "max_len": 160},
                      vit={"image_size": image_size})
    model, params = init_vlm(vcfg, jax.random.key(seed))
    lm = DecoderLM(vcfg.lm)
    cfg = dict(num_envs=s["num_envs"], horizon=s["horizon"], iterations=4, epochs=1, batch_size=s["batch_size"],
               num_batches=s["num_batches"], buffer_capacity=32, learning_rate=1e-2, warmup_steps=0, history_len=1,
               lora_steps=1)
    cfg.update(config_overrides)
    kw = dict(vlm=(model, params), expert=(lm, params["lm"]), world=world, expert_spec=espec)
    return emac_config(**cfg), env, kw
