"""EMAC+'s iteration fused into one jit (`train.emac.make_emac`) against the same pieces driven from the host.

    python experiments/benchmarks/emac_step.py --quick      # this CPU, under 10 minutes
    python experiments/benchmarks/emac_step.py              # the `small` VLM preset and a larger scene
    python experiments/benchmarks/emac_step.py --json out.json
    python experiments/benchmarks/emac_step.py --quick --domain alfworld   # the ALFWorld twin (ALFWORLD_DATA)
    python experiments/benchmarks/emac_step.py --quick --pieces 2          # also: where the host loop's time goes

The host-driven loop (`host_loop.make_emac_host_loop`, beside this script) calls the very functions the fused step
is built from, each jitted on its own, one environment and one skill at a time, the way agent loops that talk to
their environments one by one run (EMMA's public code drives its ALFWorld environments from an HTTP server). Both
start from the same state with the same key, and the script checks that they reach the same run (success, buffer
size, replans, the projection) before timing them.

Prints compile times, seconds per iteration (median of `--iters` after one warm-up iteration), iterations/s,
skills/s (environment steps of the skill-level world) and physics steps/s, for both (`--domain alfworld`: the
twin's commands/s, and no physics: it plays the first valid_seen game of each task type at 64 px, which needs
`ALFWORLD_DATA`); the last line is `fused_vs_host_loop: <host seconds per iteration / fused seconds per iteration>`.
`--pieces N` then runs N more host iterations that wait on every call and prints the host loop's milliseconds per
iteration by part (rollout, retrospection, lora, dpo, finish: `host_loop.HOST_LOOP_PARTS`; and the host's own work
between the calls) and the bound they set: the LoRA and DPO updates are one call in both drivers, so no fused step
can beat the host loop by more than host / (lora + dpo). Models are randomly initialised: this measures speed, not
learning. Prints figures; not a test.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

from emac_jax.envs.alfworld.data import data_root
from emac_jax.envs.tabletop.skills import SKILL_STEPS
from emac_jax.experiments.pipeline import matmul_precision
from emac_jax.testing import ALFWORLD_IMAGE_SIZE, DISCRETE_METRICS, SETTINGS, tiny_emac
from emac_jax.train.emac import make_emac
from host_loop import HOST_LOOP_PARTS, make_emac_host_loop  # beside this script


# the same-run check's tolerance: the two drivers' projections may differ by at most this share of the update
SAME_RUN_TOLERANCE = 1e-2
TABLETOP_ONLY = ("blocks", "image_size", "skill", "max_skill_steps")  # setting keys the twin does not use


def _block(tree):
    return jax.block_until_ready(tree)


def median_seconds(step, state, key, iters: int) -> float:
    """Median seconds per iteration over `iters` chained iterations of `step`, which must have been called before
    (compiled): main has run each driver twice by then, and on a GPU a warm-up call of the host loop at 64
    environments would cost most of a minute more."""
    times = []
    for i in range(1, iters + 1):
        t = time.perf_counter()
        state, _ = _block(step(state, jax.random.fold_in(key, i)))
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def check_same_run(fused, host, state, key):
    """Both drivers from one state and key: the discrete outcomes match and the projections agree closely.

    Returns (max |fused - host|, max |fused - start|) over the projection: the second says the update is not empty."""
    sf, mf = fused(state, key)
    sh, mh = host(state, key)
    mf, mh = jax.device_get(mf), jax.device_get(mh)
    for k in DISCRETE_METRICS:
        if not np.isclose(mf[k], mh[k], atol=1e-6):
            raise SystemExit(f"the fused step and the host loop disagree on {k}: {mf[k]} vs {mh[k]}")
    gap = lambda x, y: max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))  # noqa: E731
                           for a, b in zip(jax.tree.leaves(x.vlm.trainable), jax.tree.leaves(y.vlm.trainable)))
    moved, diff = gap(sf, state), gap(sf, sh)
    if moved == 0.0:
        raise SystemExit("the fused step did not move the projection: nothing to compare the host loop's update with")
    if diff > SAME_RUN_TOLERANCE * moved:
        raise SystemExit(f"the fused step and the host loop reach projections {diff:.2e} apart, more than "
                         f"{SAME_RUN_TOLERANCE:.0%} of the update ({moved:.2e}): rounding rivals the learning signal "
                         f"(matmul precision {jax.config.jax_default_matmul_precision or 'default'}; "
                         "JAX_DEFAULT_MATMUL_PRECISION=highest is the experiments' GPU default).")
    return diff, moved


def time_pieces(host, state, key, iters: int):
    """Mean seconds per host iteration by part of the iteration (every call waited on), over `iters` iterations, and
    `between calls`: the rest of the iteration's wall time, the host's own slicing and stacking of the pytrees that
    pass from one call to the next (eager JAX ops, one per leaf, environment and step)."""
    timings, wall = {}, 0.0
    for i in range(iters):
        t = time.perf_counter()
        state, _ = _block(host(state, jax.random.fold_in(key, 100 + i), timings=timings))
        wall += time.perf_counter() - t
    parts = {part: timings.get(part, 0.0) / iters for part in HOST_LOOP_PARTS}
    parts["between calls"] = max(wall / iters - sum(parts.values()), 0.0)
    return parts


def print_pieces(parts: dict, host_seconds: float) -> float:
    """The per-part table; returns the bound host / (lora + dpo) that one-call updates set on the ratio."""
    total = sum(parts.values())
    print("| host loop part | ms/iteration | share |")
    print("|---|---:|---:|")
    for part, sec in parts.items():
        print(f"| {part} | {sec * 1e3:.1f} | {sec / total:.0%} |")
    print(f"| the iteration (waiting on every call) | {total * 1e3:.1f} | 100% |")
    cap = host_seconds / (parts["lora"] + parts["dpo"])
    print(f"bound on fused_vs_host_loop from the LoRA and DPO updates: host {host_seconds * 1e3:.1f} ms / "
          f"(lora + dpo) {(parts['lora'] + parts['dpo']) * 1e3:.1f} ms = {cap:.1f}", flush=True)
    return cap


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="the tiny setting (this CPU, under 10 minutes)")
    ap.add_argument("--iters", type=int, default=3, help="timed iterations per driver (after one warm-up)")
    ap.add_argument("--json", default="", help="also write the figures to this JSON file")
    ap.add_argument("--num-envs", type=int, default=0,
                    help="environments per iteration (default: the setting's, 16); the host loop's time grows with it")
    ap.add_argument("--domain", default="tamp", choices=("tamp", "push", "manipulation", "alfworld"),
                    help="the world: a tabletop domain (MJX physics and camera) or the ALFWorld twin (no physics)")
    ap.add_argument("--pieces", type=int, default=0, metavar="N",
                    help="then time N host iterations by part of the iteration (rollout, retrospection, lora, dpo)")
    args = ap.parse_args(argv)
    name = "quick" if args.quick else "small"
    setting = dict(SETTINGS[name])
    if args.num_envs < 0:
        ap.error(f"--num-envs must be positive; got {args.num_envs}")
    if args.iters < 1:
        ap.error(f"--iters must be 1 or more timed iterations; got {args.iters}")
    if args.pieces < 0:
        ap.error(f"--pieces must be a count of iterations, 0 or more; got {args.pieces}")
    setting["num_envs"] = args.num_envs or setting["num_envs"]
    alf = args.domain == "alfworld"
    if alf:
        try:
            data_root()
        except ValueError as e:
            ap.error(f"--domain alfworld plays real valid_seen games: {e}")
    precision = matmul_precision()  # the experiments' policy: full float32 on a GPU
    cfg, senv, kw = tiny_emac(name, domain=args.domain, iterations=8, buffer_capacity=256,
                              num_envs=setting["num_envs"])
    # MJX steps per skill: the controller's control steps, each n_substeps physics steps
    physics_per_skill = 0 if alf else (SKILL_STEPS + senv.config.skill.settle) * senv.config.n_substeps
    scene = (f"the ALFWorld twin, {len(senv.games)} valid_seen games at {ALFWORLD_IMAGE_SIZE} px" if alf else
             f"{args.domain}, {setting['blocks']} blocks at {setting['image_size']} px")
    init, fused = make_emac(cfg, senv, **kw)
    _, host = make_emac_host_loop(cfg, senv, **kw)
    fused = jax.jit(fused)
    state0 = jax.jit(init)(jax.random.key(1))
    key = jax.random.key(2)
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}, matmul precision {precision}), "
          f"setting: {name} "
          f"(VLM {setting['vision']}, {setting['num_envs']} envs x {setting['horizon']} skills, {scene})", flush=True)

    t = time.perf_counter()
    _block(fused(state0, key))
    fused_compile = time.perf_counter() - t
    t = time.perf_counter()
    _block(host(state0, key))
    host_compile = time.perf_counter() - t
    print(f"first call (compile + one iteration): fused {fused_compile:.1f} s, host loop {host_compile:.1f} s",
          flush=True)
    diff, moved = check_same_run(fused, host, state0, key)
    print(f"same run: discrete metrics equal; projection max |fused - host| after one iteration: {diff:.2e} "
          f"(it moved by up to {moved:.2e}; tolerance {SAME_RUN_TOLERANCE:.0%} of that)", flush=True)

    rows = {}
    for label, step in (("fused", fused), ("host loop", host)):
        sec = median_seconds(step, state0, key, args.iters)  # each driver has run twice already
        skills = setting["num_envs"] * setting["horizon"]
        rows[label] = dict(seconds_per_iteration=sec, iterations_per_s=1.0 / sec, skills_per_s=skills / sec,
                           physics_steps_per_s=skills * physics_per_skill / sec)
        print(f"{label:9s}: {sec * 1e3:9.1f} ms/iteration, {1.0 / sec:8.2f} iterations/s, "
              f"{skills / sec:9.1f} skills/s, {skills * physics_per_skill / sec:10.1f} physics steps/s", flush=True)
    ratio = rows["host loop"]["seconds_per_iteration"] / rows["fused"]["seconds_per_iteration"]
    out = dict(device=jax.devices()[0].device_kind, backend=jax.default_backend(), setting=name, domain=args.domain,
               scene=scene, **{k: v for k, v in setting.items() if not (alf and k in TABLETOP_ONLY)},
               matmul_precision=precision, fused_compile_s=fused_compile, host_compile_s=host_compile,
               projection_max_diff=diff, projection_max_move=moved, rows=rows, fused_vs_host_loop=ratio)
    if args.pieces:
        parts = time_pieces(host, state0, key, args.pieces)
        out.update(host_pieces_s=parts, pieces_iterations=args.pieces,
                   bound_from_updates=print_pieces(parts, rows["host loop"]["seconds_per_iteration"]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    print(f"| driver ({setting['num_envs']} envs) | ms/iteration | iterations/s | skills/s |")
    print("|---|---:|---:|---:|")
    for label, r in rows.items():
        print(f"| {label} | {r['seconds_per_iteration'] * 1e3:.1f} | {r['iterations_per_s']:.2f} | "
              f"{r['skills_per_s']:.1f} |")
    print(f"fused_vs_host_loop: {ratio:.1f}")


if __name__ == "__main__":
    main()
