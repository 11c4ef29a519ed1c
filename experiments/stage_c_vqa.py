"""Does stage C (behaviour cloning on the projection) keep what the VLM sees? pi_ref built from a trained VLM with
and without VQA answers replayed beside the demonstrations, scored on held-out questions and scenes.

    python experiments/stage_c_vqa.py --workdir runs/stage_c_vqa --config.model.vision=small \\
        --config.env.image_size=64 --config.stage_b.init_from=<a vqa_probe --save folder>

For each `--replays` value (answers per stage-C minibatch, `config.stage_c.vqa_replay`) the run builds stage C from
the VLM that `config.stage_b.init_from` names (or stage B, if empty) and evaluates that VLM and each pi_ref the way
the main job does (`evaluation.evaluate`: VQA q1-q4 on `eval.vqa_scenes` held-out scenes, planning success on
`eval.rounds x eval.num_envs` fresh scenes, in distribution and out of it). Prints one table.
"""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")


def main(config, workdir, resume: bool = False, *, replays: int = 16) -> dict:
    import copy

    from emac_jax.experiments import evaluation, harness, pipeline
    from emac_jax.hub import load_params
    from emac_jax.nn import init_vlm
    import jax

    del resume
    pipeline.jax_setup()  # the compilation cache; full float32 on an accelerator, as the experiments
    envs = pipeline.make_envs(config)
    models = pipeline.build_models(config, envs)
    _, vlm_lm, _ = pipeline.build_lms(config, envs, models, workdir)
    agents, labels = [], []
    if config.stage_b.init_from:
        _, tmpl = init_vlm(models.vlm_config, jax.random.key(0))
        agents.append(load_params(config.stage_b.init_from, tmpl))
        labels.append("the loaded VLM (before stage C)")
    for n in sorted({0, replays}):
        c = copy.deepcopy(config)
        c.stage_c.vqa_replay = n
        params, m = pipeline.build_vision(c, envs, models, vlm_lm, workdir)
        agents.append(params)
        labels.append(f"pi_ref, stage C with {n} VQA answers per minibatch (demo log-lik {m['demo_logprob']:.3f})")
    rows = evaluation.evaluate(config, envs, models, agents)
    harness.close_ahead(models)
    cols = [k for k in rows[0] if not k.endswith("/won")]
    lines = ["| agent | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]
    lines += [f"| {lab} | " + " | ".join(f"{r[k]:.1f}" for k in cols) + " |" for lab, r in zip(labels, rows)]
    print("\n".join(lines), flush=True)
    return {"labels": labels, "rows": rows}


def cli(argv=None):
    from emac_jax.experiments.cli import run_cli
    from emac_jax.experiments.configs.rt1_tamp import get_config

    return run_cli("stage_c_vqa", get_config, main, argv, workdir="runs/stage_c_vqa",
                   extra={"replays": (16, "VQA answers per stage-C minibatch to compare with none")}, runs=False)


if __name__ == "__main__":
    cli()
