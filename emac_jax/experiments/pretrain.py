"""The base models: stages A (the expert LM), B (vision-language alignment + fresh-scene VQA) and C (behaviour
cloning, pi_ref) trained from nothing at the preset's scale, scored, and written as bfloat16 safetensors with a model
card (`experiments.base_models`), ready to ship in `emac_jax/pretrained/<world>/`.

    python -m emac_jax.experiments.pretrain --config.world=tamp --config.preset=gpu --workdir runs/pretrain_tamp
    python -m emac_jax.experiments.pretrain ... --config.out=emac_jax/pretrained/tamp   # write the shipped ones

Every stage checkpoints into `--workdir` as it goes and a stopped run continues where it stopped (run the same
command again, or with `--resume`), so the training can go in pieces of a few minutes. The written models are
scored as shipped (rounded to bfloat16): the expert alone in the text world (`measure.expert_episodes` episodes per
task family, in and out of distribution, closed loop, greedy), pi_ref (the experiments' evaluation: task success
and embodied-VQA accuracy on held-out scenes) and the VLM's VQA between stages B and C (what stage C keeps of it).
The card (`card.json`) holds the command, the commit, the config, the data sizes, the steps, these metrics and the
sha256 of every file.
"""

from __future__ import annotations

import datetime
import json
import logging
import pathlib
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

log = logging.getLogger("emac_jax.experiments")


def expert_success(config, envs, models, params, *, episodes: int, chunk: int, seed: int = 71) -> dict:
    """The expert alone in the text world: `{"<split>/<family>": success %, "<split>/<family>/won": [0/1 ...]}` over
    `episodes` episodes per task family (the families in turn, as the evaluation's), in distribution ("id") and,
    when the config has them, out of it ("ood"); closed loop (a replan every step), greedy, empty memory."""
    from emac_jax.agents import expert as ex
    from emac_jax.agents.memory import gather
    from emac_jax.experiments import pipeline

    names = pipeline.FAMILY_NAMES[pipeline.domain_of(config)]
    T = config.env.max_skill_steps
    splits = [("id", tuple(config.env.id_objects))]
    if config.env.get("ood_objects"):
        splits.append(("ood", tuple(config.env.ood_objects)))
    memory = envs.espec.memory(len(envs.train.tasks.texts))
    total = episodes * len(names)
    out = {}
    for split, objects in splits:
        tenv = pipeline.make_env(config, objects, render=False)

        @jax.jit
        def run(p, keys, families):
            s0 = jax.vmap(tenv.reset)(keys, families)
            entries = gather(memory, s0.info["task"])
            tr = jax.vmap(lambda s, e, k: ex.run_expert(models.lm, p, None, envs.espec, envs.world, tenv.step, s, e,
                                                        k, T))(s0, entries, keys)
            return tr.success

        keys = jax.random.split(jax.random.key(config.seed + seed + (split == "ood")), total)
        fams = np.arange(total) % len(names) if len(names) > 1 else np.full(total, -1)
        won = np.concatenate([np.asarray(run(params, keys[i:i + chunk], jnp.asarray(fams[i:i + chunk], jnp.int32)))
                              for i in range(0, total, chunk)])
        for f, name in enumerate(names):
            m = fams == (f if len(names) > 1 else -1)
            out[f"{split}/{name}"] = float(100 * won[m].mean())
            out[f"{split}/{name}/won"] = won[m].astype(int).tolist()
    return out


def code_answers(config, envs, models, params, *, scenes: int = 256, seed: int = 73) -> dict:
    """`{"<split>/<family>": %}`: the LM's answers to q1-q4 read from the true scene code of `scenes` new scenes per
    distribution (`scene_code.code_vqa_accuracy`): what pi_ref answers if its vision writes the code exactly."""
    from emac_jax.experiments import pipeline
    from emac_jax.experiments.scene_code import code_vqa_accuracy

    out = {}
    for split, objects in (("id", config.env.id_objects), ("ood", config.env.get("ood_objects"))):
        if objects:
            senv = pipeline.make_env(config, tuple(objects), render=False)
            acc = code_vqa_accuracy(models.lm, params, senv, envs.world.space, envs.espec.row_len,
                                    jax.random.key(config.seed + seed + (split == "ood")), scenes=scenes)
            out.update({f"{split}/{f}": v for f, v in acc.items()})
    return out


def _commit() -> str:
    try:
        root = pathlib.Path(__file__).resolve().parents[2]
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, check=True).stdout.strip()
        return sha.stdout.strip() + ("+changes" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _table(metrics: dict, names, fams) -> str:
    lines = ["| model | split | " + " | ".join(list(names) + list(fams)) + " |",
             "|---|---|" + "---|" * (len(names) + len(fams))]
    rows = (("expert M_l alone (text world)", metrics["expert"]), ("pi_ref (VLM, pixels)", metrics["vlm"]),
            ("the VLM after stage B (before C)", metrics.get("vlm_after_b", {})))
    for who, m in rows:
        for split in ("id", "ood"):
            cells = [m.get(f"{split}/{c}") for c in list(names) + list(fams)]
            if all(v is None for v in cells):
                continue
            lines.append(f"| {who} | {split} | " + " | ".join("-" if v is None else f"{v:.1f}" for v in cells) + " |")
    return "\n".join(lines)


def lineage(config, world: str, a_metrics: dict) -> dict:
    """The card's `data` (rows, answers, scenes each stage trained on) and `steps`. A stage read from another base
    (`stage_a.init_from`: the expert LM; `stage_b.init_from`: a base folder's `vlm/`, its captions and VQA) did not
    train here: its figures are that base's card's (None where the folder has no card)."""
    from emac_jax.experiments import base_models, pipeline

    a, b, c = config.stage_a, config.stage_b, config.stage_c
    fams = pipeline.vqa_families(config)
    data = {"stage_a_corpus_rows": a_metrics.get("corpus_rows"), "stage_a_episode_steps": a.num_envs * a.num_steps,
            "stage_b_caption_rows": b.steps * b.batch_size,
            "stage_b_vqa_answers": (b.vqa_steps * b.vqa_batch_size) if fams else 0,
            "stage_b_align_scenes": b.get("align_steps", 0) * b.get("align_batch", 0),
            "stage_c_demo_steps": c.num_envs * c.num_steps,
            "stage_c_vqa_answers": c.steps * c.get("vqa_replay", 0) if fams else 0}
    steps = {"stage_a": a.steps, "stage_a_code_vqa": a.get("code_vqa_steps", 0), "stage_b_captions": b.steps,
             "stage_b_vqa": b.vqa_steps if fams else 0, "stage_b_align": b.get("align_steps", 0), "stage_c": c.steps}
    out = {"data": data, "steps": steps}
    if a.get("init_from", ""):
        src = base_models.read_card(world, pathlib.Path(a.init_from)) or {}
        data.update({k: v for k, v in src.get("data", {}).items() if k.startswith("stage_a")})
        steps["stage_a"] = src.get("steps", {}).get("stage_a")
    if b.get("init_from", ""):
        src = pathlib.Path(b.init_from).parent
        src = (base_models.read_card(world, src.parent) if src.name == world else None) or {}
        for part, keys in (("data", ("stage_b_caption_rows", "stage_b_vqa_answers")),
                           ("steps", ("stage_b_captions", "stage_b_vqa"))):
            out[part].update({k: src.get(part, {}).get(k) for k in keys})
    return out


def main(config, workdir: pathlib.Path, resume: bool) -> dict:
    from emac_jax.experiments import base_models, evaluation, harness, pipeline
    from emac_jax.experiments.configs.pretrain import world_config

    world = config.world
    world_config(world, config.preset)  # (the world's name checked)
    if base_models.base_of(config) != "scratch":
        raise ValueError("pretrain: config.base must be 'scratch' (this command trains the base models).")
    cfg_dict = harness.start_run("pretrain", config, workdir, resume)
    t0 = time.perf_counter()
    envs = pipeline.make_envs(config)
    models = pipeline.build_models(config, envs)
    harness.compile_ahead(config, envs, models, emac=False)  # (no EMAC+ step runs here)
    expert, vlm_lm, a_metrics = pipeline.build_lms(config, envs, models, workdir)
    log.info("stage A done: %s", a_metrics)
    after_b = {}  # the VLM's VQA between stages B and C, as shipped (bfloat16): what stage C keeps of it

    def score_b(params):
        p = base_models.bf16_round(params)
        if config.measure.get("tasks_after_b", False):  # its task success too (the evaluation's scenes)
            after_b.update({k: v for k, v in evaluation.evaluate(config, envs, models, [p])[0].items()
                            if not k.endswith("/won")})
        else:
            after_b.update(evaluation.vqa_accuracy(config, envs, models, p))
        log.info("stage B done; its VLM's VQA (%%): %s", {k: round(v, 1) for k, v in after_b.items()})

    pi_ref, v_metrics = pipeline.build_vision(config, envs, models, vlm_lm, workdir, after_b=score_b)
    log.info("stages B, C done: %s", v_metrics)
    harness.close_ahead(models)
    t_train = time.perf_counter() - t0
    # scored as shipped: rounded to bfloat16
    expert, pi_ref = base_models.bf16_round(expert), base_models.bf16_round(pi_ref)
    m = config.measure
    names = pipeline.FAMILY_NAMES[pipeline.domain_of(config)]
    fams = pipeline.vqa_families(config)
    card = {
        "world": world, "command": " ".join(["python -m emac_jax.experiments.pretrain"] + sys.argv[1:]),
        "commit": _commit(), "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "device": str(jax.devices()[0].device_kind), "matmul_precision": pipeline.matmul_precision(),
        "dtype": "bfloat16", "config": cfg_dict,
        **lineage(config, world, a_metrics),
        "params": {"expert": base_models.count_params(expert), "vlm": base_models.count_params(pi_ref)},
        # (a resumed run's last call: the stages it loaded from their checkpoints count only their loading)
        "train_s_last_call": round(t_train, 1), "resumed": bool(resume), "train_metrics": {**a_metrics, **v_metrics},
        "metrics": None,
        "measure": {"expert_episodes_per_family": m.expert_episodes,
                    "pi_ref_episodes_per_family": config.eval.num_envs * config.eval.rounds // max(1, len(names)),
                    "vqa_questions": config.eval.vqa_scenes * config.eval.vqa_per_scene},
    }
    out = pathlib.Path(config.out) if config.out else pathlib.Path(workdir) / "base"
    # written before the scoring (its card's metrics null), so that a call stopped while scoring keeps the weights
    base_models.write_base(out, config, envs, models, expert, pi_ref, card=card)
    log.info("wrote %s (not scored yet); scoring the expert alone: %d episodes per family and distribution", out,
             m.expert_episodes)
    metrics = {"expert": expert_success(config, envs, models, expert, episodes=m.expert_episodes, chunk=m.chunk),
               "vlm": evaluation.evaluate(config, envs, models, [pi_ref])[0], "vlm_after_b": after_b}
    if pipeline.scene_prefix(config) and fams:  # the expert's LM answering from the true scene code: the ceiling
        metrics["expert"].update(code_answers(config, envs, models, expert))
    card["metrics"] = {who: {k: v for k, v in d.items() if not k.endswith("/won")} for who, d in metrics.items()}
    card = base_models.write_base(out, config, envs, models, expert, pi_ref, card=card)
    took = "this call" if resume else "trained"
    text = (f"**Base models of {world}** (preset {config.preset}; {took} {t_train / 60:.1f} min, "
            f"{card['bytes'] / 1e6:.1f} MB in bfloat16)\n\n" + _table(metrics, names, fams))
    (pathlib.Path(workdir) / "base_metrics.json").write_text(json.dumps(metrics) + "\n")
    print("\n" + text + f"\n\nwrote {out}/ ({', '.join(card['files'])}, card.json)", flush=True)
    return card


def cli(argv=None) -> None:
    from emac_jax.experiments.cli import run_cli, value_from_argv
    from emac_jax.experiments.configs import pretrain as configs

    argv = list(sys.argv if argv is None else argv)
    world = value_from_argv(argv[1:], "world", "tamp")

    def get_config(preset):
        return configs.get_config(preset, world)

    def check(config):
        from emac_jax.experiments import harness

        configs.world_config(config.world, config.preset)
        harness.check_config(config)

    try:
        configs.world_config(world, "cpu")
    except ValueError as e:
        raise SystemExit(str(e)) from None
    run_cli("pretrain", get_config, main, argv, workdir=f"runs/pretrain_{world}", runs=False, check=check)


if __name__ == "__main__":
    cli()
