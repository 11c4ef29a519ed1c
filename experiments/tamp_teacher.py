"""The main job's teacher alone: rt1_tamp's stage-A expert M_l acting closed loop in the TAMP text world (no pixels,
no memory, greedy), success per planning family in and out of distribution.

    python experiments/tamp_teacher.py --workdir runs/rt1_tamp             # the default run's stage A
    python experiments/tamp_teacher.py --workdir runs/big --episodes 64 --config.stage_a.steps=600 \
        --config.stage_a.num_envs=96

Pass the same `--config.*` overrides (and `--config.preset`) as the run whose stage A you read: its cache key is its
stage-A config; a missing stage A is built. The command line is the experiments' (`cli.run_cli`). EMAC+ prefers
this expert's skills over the VLM's (DPO), so where it plans worse than the VLM's BC start, EMAC+ can only lose
(experiments/results/rt1_tamp.md). `expert_table.py --tamp-workdir` adds a round of retrospection and LoRA to the
same measurement (default config only).
"""

from __future__ import annotations

import os
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import numpy as np  # noqa: E402


def main(config, workdir, resume: bool = False, *, episodes: int = 64, seed: int = 7) -> dict:
    """Success (%, episodes) per `{split}/p{k}` of the stage-A expert of `config` cached under `workdir`."""
    from emac_jax.agents import expert as ex
    from emac_jax.agents.memory import gather
    from emac_jax.experiments import pipeline

    del resume  # the command line's; nothing here to continue
    pipeline.jax_setup()  # the compilation cache; full float32 on an accelerator, as the experiments
    envs = pipeline.make_envs(config)
    models = pipeline.build_models(config, envs)
    lm, _, _ = pipeline.build_lms(config, envs, models, workdir)  # the expert
    steps = config.env.max_skill_steps
    out = {}
    for split, objects in (("id", config.env.id_objects), ("ood", config.env.ood_objects)):
        senv = pipeline.make_env(config, tuple(objects), render=False)
        memory = envs.espec.memory(len(senv.tasks.texts))

        def episode(k, senv=senv, memory=memory):
            s0 = senv.reset(k)
            entry = jax.tree.map(lambda x: x[0], gather(memory, s0.info["task"][None]))
            traj = ex.run_expert(models.lm, lm, None, envs.espec, envs.world, senv.step, s0, entry, k, steps)
            return traj.success, s0.info["task"]

        t = time.perf_counter()
        won, task = jax.jit(jax.vmap(episode))(jax.random.split(jax.random.key(seed), episodes))
        fam, won = np.asarray(senv.tasks.rows)[np.asarray(task), 0], np.asarray(won)
        for f in range(2):
            m = fam == f
            out[f"{split}/p{f + 1}"] = (float(100 * won[m].mean()) if m.any() else float("nan"), int(m.sum()))
        print(f"{split}: " + ", ".join(f"p{f + 1} {out[f'{split}/p{f + 1}'][0]:.1f}% of {out[f'{split}/p{f + 1}'][1]}"
                                       for f in range(2)) + f" ({time.perf_counter() - t:.0f} s)", flush=True)
    return out


def cli(argv=None) -> dict:
    from emac_jax.experiments.cli import run_cli
    from emac_jax.experiments.configs.rt1_tamp import get_config

    return run_cli("tamp_teacher", get_config, main, argv, workdir="runs/rt1_tamp",
                   extra={"episodes": (64, "episodes per distribution"), "seed": (7, "the scenes' key")}, runs=False)


if __name__ == "__main__":
    cli()
