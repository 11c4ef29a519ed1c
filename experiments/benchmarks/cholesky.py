"""The CPU lowering of MJX's batched Cholesky (`emac_jax.compat`): the TAMP skill env's step and the main job's
evaluation of its BC start, with jaxlib's batched LAPACK lowering and with one LAPACK call per matrix.

    python experiments/benchmarks/cholesky.py            # both lowerings, each in its own process
    python experiments/benchmarks/cholesky.py --quick    # the env step only

Prints, per lowering, the seconds of one skill step of 8, 16 and 48 vmapped environments (best of 3, compiled first)
and, without --quick, of pi_ref's 128 in-distribution evaluation episodes (the second of two calls), with its
success: the two lowerings must give the same outcomes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def measure(quick: bool) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from emac_jax.experiments import evaluation as ev
    from emac_jax.experiments import harness
    from emac_jax.experiments.configs.rt1_tamp import get_config
    from emac_jax.train import rollout as ro

    c = get_config("cpu")
    envs, models, _, pi_ref = harness.build_pipeline(c, os.environ.get("CHOLESKY_WORKDIR", "/tmp/cholesky_bench"))
    env, out = envs.train, {}
    for b in (8, 16, 48):
        s = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), b))
        step = jax.jit(lambda s: jax.vmap(env.step)(s, jnp.zeros((s.done.shape[0],), jnp.int32)))
        jax.block_until_ready(step(s))
        ts = []
        for _ in range(3):
            t = time.perf_counter()
            jax.block_until_ready(step(s))
            ts.append(time.perf_counter() - t)
        out[f"step_{b}_s"] = min(ts)
    if not quick:
        keys = [jax.random.key(c.seed + 41 + r) for r in range(c.eval.rounds)]
        pool = ro.reset_pool(env, keys, [ev.eval_families(c, r) for r in range(c.eval.rounds)],
                             num_envs=c.eval.num_envs)
        for _ in range(2):
            t = time.perf_counter()
            eps = ro.run_episodes(env, models.vlm, envs.spec, pi_ref, pool, jax.random.key(c.seed + 41),
                                  ro.MODES["policy"], slots=c.eval.num_envs, num_steps=c.env.max_skill_steps)
            won = np.asarray(eps.won)
            out["eval_id_s"] = time.perf_counter() - t
        out["eval_id_success"] = float(won.mean())
        out["eval_id_won"] = won.astype(int).tolist()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="the env step only")
    ap.add_argument("--json", default="", help="also write the figures here")
    ap.add_argument("--child", default="", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(measure(args.quick)), flush=True)
        return
    results = {}
    for name, batched in (("batched (jaxlib)", "1"), ("per matrix (emac_jax.compat)", "")):
        env = dict(os.environ, EMAC_JAX_BATCHED_CHOLESKY=batched, JAX_PLATFORMS="cpu")
        cmd = [sys.executable, __file__, "--child", name] + (["--quick"] if args.quick else [])
        done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
        results[name] = json.loads(done.stdout.strip().splitlines()[-1])
        r = results[name]
        line = ", ".join(f"step x{b} {r[f'step_{b}_s'] * 1e3:.0f} ms" for b in (8, 16, 48))
        if "eval_id_s" in r:
            line += f"; pi_ref's 128 id episodes {r['eval_id_s']:.1f} s (success {100 * r['eval_id_success']:.1f}%)"
        print(f"{name}: {line}", flush=True)
    a, b = results.values()
    if "eval_id_won" in a:
        print("outcomes equal:", a["eval_id_won"] == b["eval_id_won"])
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
