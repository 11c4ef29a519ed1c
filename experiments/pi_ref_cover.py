"""Where the BC start fails: pi_ref's first command by whether the task's block is covered.

    python experiments/pi_ref_cover.py --workdir runs/rt1_tamp --scenes 128

pi_ref (the run's stage C, or the shipped base model) plays `--scenes` fresh TAMP scenes greedily for an episode
each. At each episode's first step the privileged scripted expert (the oracle) says "pick X" when the block the
task names (X; for p2 the block to stack) is clear, and "pick <the block on top>" when it is covered (for p2 also
when the target block is covered). Printed per family and case: the scenes, how often pi_ref's first command is the
oracle's, how often it is "pick X" whatever covers X, and the episodes won; then the whole episodes' step agreement.
"""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402


def main(config, workdir, resume: bool = False, *, scenes: int = 128, seed: int = 5) -> dict:
    from emac_jax.envs.tabletop import skills
    from emac_jax.experiments import harness, pipeline
    from emac_jax.train import rollout as ro

    del resume
    pipeline.jax_setup()  # the compilation cache; full float32 on an accelerator, as the experiments
    envs, models, _, pi_ref = harness.build_pipeline(config, workdir)
    senv, steps = envs.train, config.env.max_skill_steps
    traj = ro.rollout(senv, models.vlm, envs.spec, pi_ref, jax.random.key(seed), jnp.int32(ro.MODES["policy"]),
                      num_envs=scenes, num_steps=steps)
    table, tasks = np.asarray(senv.dictionary.table), senv.tasks
    oracle, said = np.asarray(traj.expert_action)[:, 0], np.asarray(traj.action)[:, 0]
    won, live = np.asarray(traj.won), np.asarray(traj.live)
    task_tokens = np.asarray(traj.obs.task)[:, 0]
    width = task_tokens.shape[1]
    task = np.array([int(np.flatnonzero((np.asarray(tasks.tokens)[:, :width] == t).all(1))[0]) for t in task_tokens])
    family, x = np.asarray(tasks.rows)[task, 0], np.asarray(tasks.rows)[task, 1]

    def picks_x(cmd):
        return np.array([c >= 0 and table[c][0] == skills.K["pick"] and table[c][1] == b for c, b in zip(cmd, x)])

    clear = picks_x(oracle)  # the oracle's first command is "pick X": nothing to clear first
    said_x = picks_x(said)
    out = {}
    for f in (0, 1):
        for case, mask in (("clear", clear), ("covered", ~clear)):
            m = (family == f) & mask
            if not m.any():
                continue
            row = {"scenes": int(m.sum()), "first = oracle's": float(100 * np.mean(said[m] == oracle[m])),
                   "first = 'pick X'": float(100 * np.mean(said_x[m])), "won": float(100 * np.mean(won[m]))}
            out[f"p{f + 1} {case}"] = row
            print(f"p{f + 1}, X {case}: " + ", ".join(f"{k} {v:.3g}" for k, v in row.items()), flush=True)
    ea, a = np.asarray(traj.expert_action)[live], np.asarray(traj.action)[live]
    out["all steps = oracle's"] = agree = float(100 * np.mean(ea == a))
    print(f"all live steps: pi_ref's command = the oracle's on {agree:.1f}% of {int(live.sum())}", flush=True)
    return out


def cli(argv=None) -> dict:
    from emac_jax.experiments.cli import run_cli
    from emac_jax.experiments.configs.rt1_tamp import get_config

    return run_cli("pi_ref_cover", get_config, main, argv, workdir="runs/rt1_tamp",
                   extra={"scenes": (128, "scenes pi_ref plays"), "seed": (5, "the scenes' key")}, runs=False)


if __name__ == "__main__":
    cli()
