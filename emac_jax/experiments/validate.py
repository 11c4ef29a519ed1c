"""One validation pass over an experiment's whole config, before anything is written or built.

    check_experiment(config)      # a ValueError naming the key, its value and what is allowed

Every section is checked by what its keys mean (counts, rates, learning rates, object ranges, choices), the run's
sizes are checked against this machine's memory, and the run directory must be a directory or not exist yet. The
EMAC+ section is `train.emac.validate_config`'s (through `members.emac_cfg`).
"""

from __future__ import annotations

import math
import os
import pathlib

__all__ = ["check_experiment", "check_scene_code", "check_workdir", "memory_estimate", "flat_items", "COUNTS", "LIMITS"]

# keys that count something (an int >= 1), wherever they appear
COUNTS = ("steps", "batch_size", "num_envs", "num_steps", "rounds", "max_skill_steps", "max_steps", "num_objects",
          "image_size", "replan_samples", "replan_steps", "seeds", "expert_episodes", "chunk", "align_batch",
          "code_vqa_scenes")
# ints >= 0 (the VQA sizes: 0 where a world has no questions)
NON_NEGATIVE = ("warmup_steps", "seed", "settle", "vqa_scenes", "vqa_per_scene",
                "vqa_steps", "vqa_batch_size", "vqa_replay", "vlm_steps", "vqa_rows", "align_steps", "align_pool",
                "align_skills", "align_fresh", "code_vqa_steps", "code_vqa_replay", "code_vqa_skills")
WEIGHTS = ("align_weight",)  # finite >= 0
RATES = ("stack_prob", "epsilon")  # in [0, 1]
LEARNING_RATES = ("learning_rate", "replan_temperature", "code_vqa_lr")  # finite > 0
# the largest value a key may take (beyond it no preset's run fits one machine, and a typo is likelier)
LIMITS = {"num_envs": 1 << 16, "seeds": 256, "batch_size": 1 << 16, "image_size": 1024, "num_objects": 64,
          "steps": 10_000_000, "num_steps": 4096, "max_skill_steps": 4096, "max_steps": 4096}


def _bad(key: str, value, allowed: str) -> ValueError:
    return ValueError(f"config.{key}={value!r}: {allowed}.")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_value(key: str, name: str, v) -> None:
    if name in COUNTS:
        if not _is_int(v) or v < 1:
            raise _bad(key, v, "must be an int >= 1")
        if v > LIMITS.get(name, math.inf):
            raise _bad(key, v, f"must be at most {LIMITS[name]:,}")
    elif name in NON_NEGATIVE:
        if not _is_int(v) or v < 0:
            raise _bad(key, v, "must be an int >= 0")
    elif name in RATES:
        if not _is_number(v) or not 0.0 <= v <= 1.0:
            raise _bad(key, v, "must be a rate in [0, 1]")
    elif name in WEIGHTS:
        if not _is_number(v) or not math.isfinite(v) or v < 0:
            raise _bad(key, v, "must be a finite number >= 0")
    elif name in LEARNING_RATES:
        if not _is_number(v) or not math.isfinite(v) or v <= 0:
            raise _bad(key, v, "must be a finite number > 0")
    elif _is_number(v) and not math.isfinite(v):
        raise _bad(key, v, "must be finite")


def flat_items(section, prefix: str = ""):
    """(dotted key, value) of every leaf of a nested mapping (a ConfigDict or a dict, e.g. a run's config.json), in
    its order: the one walk that validation, `--help` and `--resume`'s comparison share."""
    for name, v in section.items():
        key = f"{prefix}{name}"
        if hasattr(v, "items"):
            yield from flat_items(v, key + ".")
        else:
            yield key, v


def _check_objects(env) -> None:
    n = env.get("num_objects")
    for k in ("id_objects", "ood_objects"):
        r = env.get(k)
        if r is None or n is None:
            continue
        if (not isinstance(r, (tuple, list)) or len(r) != 2 or not all(_is_int(x) for x in r)
                or not 1 <= r[0] <= r[1] <= n):
            raise _bad(f"env.{k}", r, f"must be (min, max) objects per scene with 1 <= min <= max <= "
                                      f"env.num_objects={n}")


def check_scene_code(config) -> None:
    """The scene-code keys (`pipeline.scene_prefix`) need `stage_a.scene_prefix`, a TAMP world and as many visual
    tokens as the code has tokens (checked where the models are built: `pipeline.scene_alignment`)."""
    a, b, c = (config.get(k, {}) for k in ("stage_a", "stage_b", "stage_c"))
    on = a.get("scene_prefix", False)
    if not isinstance(on, bool):
        raise _bad("stage_a.scene_prefix", on, "must be True or False")
    for key, v in (("stage_a.vqa_rows", a.get("vqa_rows", 0)), ("stage_a.code_vqa_steps", a.get("code_vqa_steps", 0)),
                   ("stage_b.align_steps", b.get("align_steps", 0)),
                   ("stage_c.align_weight", c.get("align_weight", 0.0))):
        if v and not on:
            raise _bad(key, v, "reads the scene code: set --config.stage_a.scene_prefix=True too (or 0)")
    if b.get("align_fresh", 0) and not b.get("align_pool", 0):
        raise _bad("stage_b.align_fresh", b.get("align_fresh"), "adds fresh scenes beside a pool's: set "
                   "--config.stage_b.align_pool too (with align_pool=0 every alignment step's scenes are fresh)")
    if on and not a.get("agent_rows", True):
        raise _bad("stage_a.scene_prefix", on, "puts the scene code in the agent rows: needs stage_a.agent_rows=True")


def check_experiment(config) -> None:
    """Raises a ValueError naming the first bad key of `config` (an experiment config: env, model, stage_a-c,
    expert, emac, eval, rows, seeds), or when the run would not fit this machine's memory (`memory_estimate`)."""
    from emac_jax.experiments import members
    from emac_jax.nn.presets import PRESETS, get_preset
    from emac_jax.train.stages import TRAINABLE

    for key, v in flat_items({k: v for k, v in config.items() if k != "emac"}):
        _check_value(key, key.rsplit(".", 1)[-1], v)
    _check_objects(config.env)
    init_from = config.get("stage_b", {}).get("init_from", "")
    if init_from and not (pathlib.Path(init_from) / "config.json").is_file():
        raise _bad("stage_b.init_from", init_from, "must be a folder that hub.save_params wrote (config.json + "
                                                   "model.safetensors), or \"\" to run stage B")
    a_from = config.get("stage_a", {}).get("init_from", "")
    if a_from and not any(pathlib.Path(a_from).glob("*/card.json")):
        raise _bad("stage_a.init_from", a_from, "must be a folder of <world>/ base-model folders (each with "
                                                "card.json, as pretrain's --config.out writes), or \"\" to run stage A")
    model = config.get("model", {})
    if model.get("vision") not in PRESETS:
        raise _bad("model.vision", model.get("vision"), f"must be one of {', '.join(PRESETS)}")
    if model.get("lm") not in ("tiny", "expert", "small"):
        raise _bad("model.lm", model.get("lm"), "must be one of tiny, expert, small")
    try:  # the ViT's own checks (the image size a multiple of its patch)
        get_preset(model.vision, vit={"image_size": config.env.image_size})
    except ValueError as e:
        raise _bad("env.image_size", config.env.image_size, f"does not fit model.vision={model.vision!r} ({e})")
    check_scene_code(config)
    trainable = config.get("stage_c", {}).get("trainable")
    if trainable is not None and trainable not in TRAINABLE:
        raise _bad("stage_c.trainable", trainable, f"must be one of {', '.join(TRAINABLE)}")
    rows = tuple(config.get("rows", ()))
    unknown = [r for r in rows if r not in members.ROWS]
    if not rows or unknown:
        raise _bad("rows", rows, f"must name rows of {', '.join(members.ROWS)} (at least one)")
    if len(set(rows)) != len(rows):
        raise _bad("rows", rows, "must not repeat a row")
    need, have = memory_estimate(config), _machine_memory()
    if have and need > have:
        raise ValueError(f"the run needs about {need / 2**30:.1f} GiB for its recorded rollouts and buffers "
                         f"(config.emac.num_envs, buffer_capacity, seeds x rows, env.image_size, stage_b/c num_envs x "
                         f"num_steps), more than this machine's {have / 2**30:.1f} GiB; lower them.")


def memory_estimate(config) -> int:
    """Bytes of the largest arrays the run holds at once (a lower bound): the images of stage B's and C's recorded
    rollouts, the evaluation's, and EMAC+'s per member (its rollout record and its buffer D of pairs)."""
    img = 3 * config.env.image_size ** 2
    steps = config.env.get("max_skill_steps", config.env.get("max_steps", 1))
    shots = [s.get("num_envs", 0) * s.get("num_steps", steps) for s in
             (config.get("stage_b", {}), config.get("stage_c", {}), config.get("eval", {}))]
    e = config.emac
    members = config.seeds * len(tuple(config.rows))
    emac = members * (e.num_envs * (e.get("horizon") or steps) + e.buffer_capacity) * img
    return int(max(max(shots) * img, emac))


def _machine_memory() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # not on POSIX: no estimate
        return None


def check_workdir(workdir) -> None:
    """A run directory must be a directory, or not exist yet under a path whose existing part is a directory."""
    path = pathlib.Path(workdir)
    if path.exists() and not path.is_dir():
        raise ValueError(f"--workdir {workdir} is a file, not a directory; pass a directory (it is created if new).")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(f"--workdir {workdir}: {parent} is a file, so no directory can be made under it; "
                                 "pass another path.")
            break
