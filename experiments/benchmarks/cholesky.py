"""The CPU lowering of MJX's batched Cholesky (`emac_jax.compat`): jaxlib's batched LAPACK call against one LAPACK
call per matrix, on the TAMP skill env's step and on the main job's evaluation of its BC start.

    python experiments/benchmarks/cholesky.py    # env steps and evaluations (27 min here at --lanes 8,16,32,48)
    python experiments/benchmarks/cholesky.py --quick               # the env steps only
    python experiments/benchmarks/cholesky.py --slots 8,16 --json out.json

Both lowerings are compiled in one process (the lowering is chosen when a program is compiled, so each program is
compiled once under each) and then timed in interleaved rounds (A, B, A, B, ...), so that a machine whose speed
drifts moves both alike. Prints, per lowering, the seconds of one skill step of each `--lanes` count of vmapped
environments and, without --quick, of pi_ref's in-distribution evaluation (the CPU default's 128 episodes) on each
`--slots` count of work-queue slots, with its success: both lowerings must give the same outcomes. Each figure is
the best of `--rounds` rounds.
"""

from __future__ import annotations

import argparse
import json
import os
import time


def _lowerings():
    """{name: function that registers that CPU lowering of cholesky_p}."""
    from jax._src.interpreters import mlir
    from jax._src.lax import linalg

    from emac_jax import compat

    return {"batched (jaxlib)": lambda: mlir.register_lowering(linalg.cholesky_p, linalg._cholesky_cpu_lowering,
                                                              platform="cpu"),
            "per matrix (emac_jax.compat)": compat.per_matrix_cholesky}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="the env steps only")
    ap.add_argument("--lanes", default="8,16,48", help="vmapped environments of the env-step figures")
    ap.add_argument("--slots", default="8,16", help="work-queue slots of the evaluation figures")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", default="", help="also write the figures here")
    args = ap.parse_args()
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    import jax.numpy as jnp
    import numpy as np

    from emac_jax.experiments import evaluation as ev
    from emac_jax.experiments import harness
    from emac_jax.experiments.configs.rt1_tamp import get_config
    from emac_jax.train import rollout as ro

    c = get_config("cpu")
    envs, models, _, pi_ref = harness.build_pipeline(c, os.environ.get("CHOLESKY_WORKDIR", "/tmp/cholesky_bench"))
    env = envs.train
    step = jax.jit(lambda s: jax.vmap(env.step)(s, jnp.zeros((s.done.shape[0],), jnp.int32)))
    jobs = {}  # (figure name, lowering) -> (compiled program, its arguments)
    for b in [int(x) for x in args.lanes.split(",")]:
        s = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), b))
        texts = []
        for name, install in _lowerings().items():
            install()
            jax.clear_caches()  # (a program lowered under the other rule would be reused)
            low = step.lower(s)
            texts.append(low.as_text())
            jobs[(f"step x{b}", name)] = (low.compile(), (s,))
        assert texts[0] != texts[1], "both lowerings gave one program"
    if not args.quick:
        keys = [jax.random.key(c.seed + 41 + r) for r in range(c.eval.rounds)]
        pool = ro.reset_pool(env, keys, [ev.eval_families(c, r) for r in range(c.eval.rounds)],
                             num_envs=c.eval.num_envs)
        n = int(pool.done.shape[0])
        for slots in [int(x) for x in args.slots.split(",")]:
            kw = dict(slots=min(slots, n), num_steps=c.env.max_skill_steps, greedy=True, fallback="invalid",
                      record=0)
            dyn = (pi_ref, pool, jax.random.key(c.seed + 41), jnp.int32(ro.MODES["policy"]))
            for name, install in _lowerings().items():
                install()
                jax.clear_caches()
                prog = ro._episodes_from.lower(env, models.vlm, envs.spec, *dyn, **kw).compile()
                jobs[(f"pi_ref's {n} id episodes on {slots} slots", name)] = (prog, dyn)
    _lowerings()["per matrix (emac_jax.compat)"]()  # as emac_jax leaves it
    times, won = {}, {}
    for _ in range(args.rounds):
        for job, (prog, a) in jobs.items():
            t = time.perf_counter()
            out = jax.block_until_ready(prog(*a))
            times.setdefault(job, []).append(time.perf_counter() - t)
            if hasattr(out, "won"):
                won[job] = np.asarray(out.won).astype(int).tolist()
    figures = {}
    for (fig, name), ts in times.items():
        figures.setdefault(fig, {})[name] = {"best_s": min(ts), "all_s": ts}
        if (fig, name) in won:
            figures[fig][name]["success"] = float(np.mean(won[(fig, name)]))
            figures[fig][name]["won"] = won[(fig, name)]
    for fig, by in figures.items():
        (na, a), (nb, b) = by.items()
        same = "" if "won" not in a else f"; outcomes equal: {a['won'] == b['won']} (success {100 * a['success']:.1f}%)"
        print(f"{fig}: {na} {a['best_s']:.3f} s, {nb} {b['best_s']:.3f} s ({b['best_s'] / a['best_s']:.2f}x){same}",
              flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(figures, f, indent=1)


if __name__ == "__main__":
    main()
