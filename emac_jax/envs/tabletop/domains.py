"""The three domains' object sets and default configurations (one locked `ml_collections.ConfigDict` each).

  tamp          8 cubes of varied sizes and distinct colours; 3-5 of them in an episode (6-8 out of
                distribution), some stacked (Table 2 of the paper).
  push          8 objects, two of each of four colours, in four shapes, never stacked; the end effector pushes
                (Table 3, Language-Table style).
  manipulation  3 blocks and 2 cans (elongated: standing or lying), a bowl and a drawer (Table 4).
"""

from __future__ import annotations

import ml_collections

from emac_jax.envs.tabletop.scene import ObjectSpec, SceneSpec

__all__ = ["DOMAINS", "default_config", "scene_spec"]

DOMAINS = ("tamp", "push", "manipulation")

_TAMP = (
    ObjectSpec("red", "block", (0.022, 0.022, 0.022)),
    ObjectSpec("green", "block", (0.018, 0.018, 0.018)),
    ObjectSpec("blue", "block", (0.025, 0.025, 0.02)),
    ObjectSpec("yellow", "block", (0.02, 0.02, 0.02)),
    ObjectSpec("purple", "block", (0.024, 0.024, 0.018)),
    ObjectSpec("orange", "block", (0.019, 0.019, 0.022)),
    ObjectSpec("cyan", "block", (0.023, 0.023, 0.02)),
    ObjectSpec("white", "block", (0.021, 0.021, 0.021)),
)
_PUSH = (
    ObjectSpec("red", "cube", (0.02, 0.02, 0.02)),
    ObjectSpec("red", "bar", (0.03, 0.014, 0.016)),
    ObjectSpec("blue", "cube", (0.02, 0.02, 0.02)),
    ObjectSpec("blue", "can", (0.018, 0.018, 0.02)),
    ObjectSpec("green", "bar", (0.03, 0.014, 0.016)),
    ObjectSpec("green", "block", (0.025, 0.017, 0.018)),
    ObjectSpec("yellow", "can", (0.018, 0.018, 0.02)),
    ObjectSpec("yellow", "block", (0.025, 0.017, 0.018)),
)
_MANIP = (
    ObjectSpec("red", "block", (0.02, 0.02, 0.02)),
    ObjectSpec("blue", "block", (0.022, 0.022, 0.018)),
    ObjectSpec("green", "cube", (0.018, 0.018, 0.018)),
    ObjectSpec("yellow", "can", (0.017, 0.017, 0.05)),
    ObjectSpec("white", "can", (0.016, 0.016, 0.045)),
)


def scene_spec(domain: str, num_objects: int | None = None) -> SceneSpec:
    """The `SceneSpec` of `domain`; `num_objects` keeps the first objects only (smaller, faster scenes)."""
    if domain not in DOMAINS:
        raise ValueError(f"unknown tabletop domain {domain!r}; use one of {DOMAINS}")
    objs = {"tamp": _TAMP, "push": _PUSH, "manipulation": _MANIP}[domain]
    if num_objects is not None:
        if not 1 <= num_objects <= len(objs):
            raise ValueError(f"num_objects={num_objects} for {domain!r} must lie in [1, {len(objs)}]")
        objs = objs[:num_objects]
    manip = domain == "manipulation"
    # tamp / push: collide only the len(objs) nearest object pairs per step (stacks of <= 3 and pushed clusters
    # touch far fewer at once); 2.4x the physics steps/s of testing all 28 box pairs at 8 blocks on a CPU.
    # manipulation keeps every pair (objects rest against the bowl's and drawer's walls).
    return SceneSpec(objects=objs, num_bowls=1 if manip else 0, drawer=manip,
                     max_geom_pairs=None if manip else len(objs))


def default_config(domain: str) -> ml_collections.ConfigDict:
    """Default configuration of `domain` (locked: unknown keys raise).

    Keys:
      num_objects: objects in the model (None: the domain's full set); fixes array shapes.
      min_objects, max_objects: how many of them an episode places on the table (uniform).
      stack_prob: probability that a placed block goes on top of a clear block instead of the table.
      max_stack: most blocks in one stack.
      upright_prob: probability that a can starts standing (else lying).
      in_bowl_prob, drawer_open_prob: manipulation only.
      n_substeps: physics steps per control step; action_scale: metres of tip motion per unit action.
      impl: MJX's implementation: "jax" (the default) or "warp" (MuJoCo Warp through MJX, NVIDIA GPUs; needs the
        `warp-lang` package: pip install "emac_jax[warp]"). Warp has its own collision pipeline: it collides every
        object pair whose bounding volumes meet, so `max_geom_pairs` does not apply.
      naconmax: warp only, required: the contact capacity of the whole vmapped batch (Warp's contact buffer is
        shared by all scenes; MJX's `make_data(naconmax=...)`); 96 x the number of scenes is ample for these scenes.
      njmax: warp only: constraint rows per scene (None: 4 per contact slot of a scene plus 6 per weld).
      reward: weights of the low-level reward terms (reach: -|tip - target top|; push: -|target - goal| in
        the plane; lift: target height above its start, clipped at 0.1 m; success: bonus when the target is
        within `goal_tol` of the goal).
      skill: the skill controller (see `skills.py`): segment lengths in control steps and noise.
    """
    tamp, push = domain == "tamp", domain == "push"
    cfg = ml_collections.ConfigDict()
    cfg.domain = domain
    cfg.num_objects = ml_collections.FieldReference(None, field_type=int)
    cfg.min_objects = 3 if tamp else (8 if push else 5)
    cfg.max_objects = 5 if tamp else (8 if push else 5)
    cfg.stack_prob = 0.4 if tamp else (0.0 if push else 0.15)
    cfg.max_stack = 3
    cfg.upright_prob = 0.5
    cfg.in_bowl_prob = 0.0 if (tamp or push) else 0.3
    cfg.drawer_open_prob = 0.0 if (tamp or push) else 0.5
    cfg.n_substeps = 2
    cfg.impl = "jax"
    cfg.naconmax = ml_collections.FieldReference(None, field_type=int)
    cfg.njmax = ml_collections.FieldReference(None, field_type=int)
    cfg.action_scale = 0.02
    cfg.goal_tol = 0.03
    cfg.reward = ml_collections.ConfigDict(
        dict(reach=1.0, push=1.0 if push else 0.0, lift=0.0 if push else 1.0, success=1.0)
    )
    # (the segments of each skill kind, in control steps, are fixed in `skills`: SKILL_STEPS = 96 in all; shorter
    # ones broke the scripted expert's stacking, results/rt1_tamp.md, Run 30)
    cfg.skill = ml_collections.ConfigDict(
        dict(
            hover=0.08,  # travel height above the table, m
            noise=0.004,  # std of the target noise of each waypoint, m (makes skills fail now and then)
            settle=10,  # control steps of rest after the skill, before success is judged
        )
    )
    cfg.image_size = 64
    cfg.render = True
    cfg.max_skill_steps = 12 if not push else 16
    cfg.lock()
    return cfg
