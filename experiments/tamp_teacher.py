"""The main job's teacher alone: rt1_tamp's stage-A expert M_l acting closed loop in the TAMP text world (no pixels,
no memory, greedy), success per planning family in and out of distribution.

    python experiments/tamp_teacher.py runs/rt1_tamp                       # the default run's stage A
    python experiments/tamp_teacher.py runs/big --episodes 64 --config.stage_a.steps=600 --config.stage_a.num_envs=96

Pass the same `--config.*` overrides as the run whose stage A you read (its cache key is its stage-A config; a
missing stage A is built). EMAC+ prefers this expert's skills over the VLM's (DPO), so where it plans worse than
the VLM's BC start, EMAC+ can only lose (experiments/results/rt1_tamp.md). `expert_table.py --tamp-workdir` adds
a round of retrospection and LoRA to the same measurement (default config only).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import numpy as np  # noqa: E402


def main(argv=None) -> dict:
    from emac_jax.agents import expert as ex
    from emac_jax.agents.memory import gather
    from emac_jax.experiments import _tabletop as tt
    from emac_jax.experiments.configs.rt1_tamp import get_config

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("workdir", help="an rt1_tamp run directory (its stages/ holds the stage-A LM)")
    ap.add_argument("--episodes", type=int, default=64, help="episodes per distribution (default 64)")
    ap.add_argument("--seed", type=int, default=7, help="the scenes' key")
    args, rest = ap.parse_known_args(argv)
    c = get_config("cpu")
    for a in rest:
        if not a.startswith("--config.") or "=" not in a:
            ap.error(f"unknown argument {a!r}: overrides are --config.<key>=<value>")
        key, value = a.removeprefix("--config.").split("=", 1)
        *path, last = key.split(".")
        node = c
        for p in path:
            node = node[p]
        if last not in node:
            ap.error(f"--config.{key}: {last!r} is not a key of config.{'.'.join(path) or '(top)'}")
        node[last] = type(node[last])(value)
    tt.compilation_cache()
    envs = tt.make_envs(c)
    models = tt.build_models(c, envs)
    lm, _ = tt.build_stage_a(c, envs, models, args.workdir)
    steps = c.env.max_skill_steps
    out = {}
    for split, objects in (("id", c.env.id_objects), ("ood", c.env.ood_objects)):
        senv = tt._env(c, tuple(objects), render=False)
        memory = envs.espec.memory(len(senv.tasks.texts))

        def episode(k, senv=senv, memory=memory):
            s0 = senv.reset(k)
            entry = jax.tree.map(lambda x: x[0], gather(memory, s0.info["task"][None]))
            traj = ex.run_expert(models.lm, lm, None, envs.espec, envs.world, senv.step, s0, entry, k, steps)
            return traj.success, s0.info["task"]

        t = time.perf_counter()
        won, task = jax.jit(jax.vmap(episode))(jax.random.split(jax.random.key(args.seed), args.episodes))
        fam, won = np.asarray(senv.tasks.rows)[np.asarray(task), 0], np.asarray(won)
        for f in range(2):
            m = fam == f
            out[f"{split}/p{f + 1}"] = (float(100 * won[m].mean()) if m.any() else float("nan"), int(m.sum()))
        print(f"{split}: " + ", ".join(f"p{f + 1} {out[f'{split}/p{f + 1}'][0]:.1f}% of {out[f'{split}/p{f + 1}'][1]}"
                                       for f in range(2)) + f" ({time.perf_counter() - t:.0f} s)", flush=True)
    return out


if __name__ == "__main__":
    main()
