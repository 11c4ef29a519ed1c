"""MJX tabletop environments for the paper's three RT-1 domains (TAMP, pushing, manipulation).

    env = make("tamp")                 # brax.envs.Env, continuous end-effector actions float32[4]
    senv = make_skill_env("tamp")      # skill level: int32 action-dictionary ids -> core.Observation

Modules: `scene` (MJCF in code), `layout` (random scenes), `physics` (gripper, relations), `env` (the Brax env),
`camera` (ray-cast RGB/depth/segmentation in jit), `skills` (action dictionary and controllers), `text`
(vocabulary, `describe`), `tasks` (tasks, VQA/affordance labels), `skill_env`, `experts` (scripted planners).
"""

from emac_jax import compat
from emac_jax.envs.tabletop.domains import DOMAINS, default_config
from emac_jax.envs.tabletop.env import TabletopEnv, make_env
from emac_jax.envs.tabletop.skill_env import SkillEnv

__all__ = ["DOMAINS", "default_config", "make", "make_skill_env", "TabletopEnv", "SkillEnv"]

compat.install()  # Brax's trainers on the jax pip resolves (`emac_jax.compat`)


def make(name: str, **config) -> TabletopEnv:
    """The low-level `brax.envs.Env` of domain `name` (`tamp`, `push`, `manipulation`); `config` overrides
    keys of `default_config(name)`."""
    return make_env(name, **config)


def make_skill_env(name: str, **config) -> SkillEnv:
    """The skill-level environment of domain `name` (see `skill_env.SkillEnv`)."""
    return SkillEnv(make_env(name, **config))
