"""What moves the tabletop physics' speed, and what each change does to the dynamics (prints figures; not a test).

    python experiments/benchmarks/physics_variants.py                          # this CPU: batch 64, ~13 min
    python experiments/benchmarks/physics_variants.py --batch 8192,32768       # a GPU

Raw `mjx.step` on one scene (the env's own `n_substeps` per call, as `tabletop.py` times it) under variants of the
model's solver options, all compiled first and then timed in `--rounds` rounds that go over every variant in turn
(each keeps its best round), so their ratios to `base` (the scene as the environments build it) are comparable even
on a machine whose speed drifts. Beside the speed, two figures say how far a variant
moves the dynamics away from `base`, from the same start states (`reset`'s scenes, stacks included):

  * `rest drift`: the largest displacement of any object after `--sim-steps` physics steps with no action (a
    solver that under-resolves contacts lets stacks sink or slide);
  * `kicked vs base`: the objects get a random velocity (the same for every variant), and after `--sim-steps` the
    largest and the mean distance of an object from where `base` put it.

Variants: base, cg (conjugate gradient instead of Newton), it2 / it1 (2 or 1 solver iterations instead of 4),
elliptic (elliptic friction cones: 3 rows per contact instead of the pyramid's 4), sparse (sparse Jacobian),
noeq (equality constraints off: the grasp welds; a bound on what their rows cost, not a usable scene) and warp
(the same model under MJX's MuJoCo Warp implementation, `mjx.put_model(m, impl="warp")`: needs the `warp-lang`
package, which `pip install warp-lang` adds; its own collision pipeline, without `max_geom_pairs`). The
scene's constraint rows (efc) and contacts are printed first. (Contacts off is not offered: that variant's step
did not return on this CPU within 10 minutes.)
"""

from __future__ import annotations

import argparse
import copy
import functools
import json
import os
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from tabletop import seconds_per_call  # noqa: E402  (the sibling benchmark's timer)

from emac_jax.envs import tabletop  # noqa: E402
from emac_jax.envs.tabletop.env import WARP_CONTACTS_PER_SCENE, warp_data  # noqa: E402

VARIANTS = {
    "base": lambda m: None,
    "cg": lambda m: setattr(m.opt, "solver", mujoco.mjtSolver.mjSOL_CG),
    "it2": lambda m: setattr(m.opt, "iterations", 2),
    "it1": lambda m: setattr(m.opt, "iterations", 1),
    "elliptic": lambda m: setattr(m.opt, "cone", mujoco.mjtCone.mjCONE_ELLIPTIC),
    "sparse": lambda m: setattr(m.opt, "jacobian", mujoco.mjtJacobian.mjJAC_SPARSE),
    "noeq": lambda m: setattr(m.opt, "disableflags", m.opt.disableflags | mujoco.mjtDisableBit.mjDSBL_EQUALITY),
    "warp": lambda m: None,  # the model as built, under MJX's Warp implementation (see `put_variant`)
}


def variant_model(mj_model: mujoco.MjModel, name: str) -> mujoco.MjModel:
    if name not in VARIANTS:
        raise ValueError(f"unknown variant {name!r}; choose from {', '.join(VARIANTS)}")
    m = copy.deepcopy(mj_model)
    VARIANTS[name](m)
    return m


def put_variant(mj_model: mujoco.MjModel, name: str):
    """(the variant's MjModel, its MJX model): `warp` puts the model under MJX's Warp implementation."""
    m = variant_model(mj_model, name)
    return m, mjx.put_model(m, impl="warp" if name == "warp" else None)


def warp_installed() -> bool:
    from mujoco.mjx import warp as mjx_warp

    return mjx_warp.WARP_INSTALLED


def restate(m: mujoco.MjModel, mm, d, batch: int):
    """`d`'s state (positions, velocities, mocap, active welds) in data made for model `mm` (a vmapped call over
    `batch` scenes), whose constraint arrays may have another size (elliptic cones have 3 rows per contact, not 4)
    or layout (Warp's), with `forward` run on it."""
    if mm.impl == mjx.Impl.WARP:  # Warp's contact buffer is shared by all the scenes of the batch
        fresh = warp_data(m, naconmax=batch * WARP_CONTACTS_PER_SCENE)
    else:
        fresh = mjx.make_data(mm)
    fresh = fresh.replace(qpos=d.qpos, qvel=d.qvel, mocap_pos=d.mocap_pos, mocap_quat=d.mocap_quat,
                          eq_active=d.eq_active, ctrl=d.ctrl)
    return mjx.forward(mm, fresh)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--domain", default="tamp", choices=("tamp", "push", "manipulation"))
    ap.add_argument("--batch", default="64", help="comma list of batch sizes to time (default 64)")
    ap.add_argument("--variants", default="base,cg,it2,it1,elliptic,sparse,noeq",
                    help=f"comma list from {', '.join(VARIANTS)} (base is always run first)")
    ap.add_argument("--iters", type=int, default=10, help="timed calls per round")
    ap.add_argument("--rounds", type=int, default=3, help="keep the best of this many rounds")
    ap.add_argument("--sim-steps", type=int, default=200,
                    help="physics steps for the dynamics figures (rounded down to a multiple of n_substeps)")
    ap.add_argument("--kick", type=float, default=0.3, help="largest random object speed for `kicked`, m/s")
    ap.add_argument("--json", default="", help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    try:
        batches = [int(b) for b in args.batch.split(",") if b]
    except ValueError:
        ap.error(f"--batch must be a comma list of integers; got {args.batch!r}")
    if not batches or min(batches) < 1:
        ap.error(f"--batch needs positive sizes; got {args.batch!r}")
    names = ["base"] + [v for v in args.variants.split(",") if v and v != "base"]
    for v in names:
        if v not in VARIANTS:
            ap.error(f"--variants: unknown variant {v!r}; choose from {', '.join(VARIANTS)}")
    if "warp" in names and not warp_installed():
        ap.error("--variants: warp needs NVIDIA's warp-lang package (MJX's Warp implementation runs on it): "
                 "pip install warp-lang, or leave warp out")
    if min(args.iters, args.rounds, args.sim_steps) < 1:
        ap.error("--iters, --rounds and --sim-steps must be 1 or more")
    if not args.kick > 0:
        ap.error(f"--kick is the largest random object speed in m/s and must be positive; got {args.kick}")

    env = tabletop.make(args.domain)
    n = env.config.n_substeps
    obj = np.asarray(env.info.obj_body)
    reset = jax.jit(jax.vmap(env.reset))

    # Dynamics figures, at a fixed batch of 64 start states (the same for every variant).
    dyn_batch = 64
    states = reset(jax.random.split(jax.random.PRNGKey(1), dyn_batch)).pipeline_state
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}); scene {args.domain}: nv "
          f"{env.mj_model.nv}, {len(obj)} objects, {states._impl.contact.dist.shape[1]} contacts, "
          f"{states._impl.efc_J.shape[1]} constraint rows; solver {env.mj_model.opt.solver} with "
          f"{env.mj_model.opt.iterations} iterations; {n} physics steps per env step", flush=True)
    kick = jax.random.uniform(jax.random.PRNGKey(2), (dyn_batch, len(obj), 3), minval=-args.kick, maxval=args.kick)
    lin_vel = np.asarray(env.info.obj_dadr)[:, None] + np.arange(3)  # each object's linear velocity in qvel
    kicked_by = lambda v: states.replace(qvel=states.qvel.at[:, lin_vel].set(v))  # noqa: E731
    kicked = kicked_by(kick)
    timing_starts = [reset(jax.random.split(jax.random.PRNGKey(0), b)).pipeline_state for b in batches]
    calls = max(args.sim_steps // n, 1)  # the dynamics run calls * n physics steps
    results, steps, starts, base_end, floor = [], [], [], None, None
    for name in names:
        m, mm = put_variant(env.mj_model, name)
        # One program per variant for both figures: n_substeps physics steps (what `tabletop.py` times as raw
        # `mjx.step`), called again and again from the host for the dynamics (cheaper than compiling a long scan).
        step = jax.jit(jax.vmap(lambda d: jax.lax.scan(lambda d, _: (mjx.step(mm, d), None), d, None, length=n)[0]))
        to_variant = {b: jax.jit(jax.vmap(functools.partial(restate, m, mm, batch=b))) for b in {dyn_batch, *batches}}

        def pos(d):
            d = to_variant[dyn_batch](d)
            for _ in range(calls):
                d = step(d)
            return d.xpos[:, obj]

        drift = float(jnp.max(jnp.linalg.norm(pos(states) - states.xpos[:, obj], axis=-1)))
        end = pos(kicked)
        if base_end is None:  # base: also the chaos floor, the same kick made larger by one part in a million
            base_end = end
            gap = jnp.linalg.norm(pos(kicked_by(kick * (1 + 1e-6))) - base_end, axis=-1)
            floor = dict(max_mm=float(jnp.max(gap)) * 1e3, mean_mm=float(jnp.mean(gap)) * 1e3)
        gap = jnp.linalg.norm(end - base_end, axis=-1)
        row = dict(variant=name, rest_drift_mm=drift * 1e3, kicked_max_mm=float(jnp.max(gap)) * 1e3,
                   kicked_mean_mm=float(jnp.mean(gap)) * 1e3, steps_per_s={})
        print(f"[{name}] rest drift {row['rest_drift_mm']:.2f} mm, kicked vs base max {row['kicked_max_mm']:.2f} mm, "
              f"mean {row['kicked_mean_mm']:.3f} mm", flush=True)
        results.append(row)
        steps.append(step)
        starts.append([to_variant[b](d) for b, d in zip(batches, timing_starts)])
        jax.block_until_ready(step(starts[-1][0]))  # compiled before any timing starts

    # Speed: the rounds go over every variant in turn, so a machine that slows down or speeds up part of the way
    # through does so for all of them alike; each keeps its best round.
    best = [[float("inf")] * len(batches) for _ in names]
    for r in range(args.rounds):
        for i, name in enumerate(names):
            for j, b in enumerate(batches):
                best[i][j] = min(best[i][j], seconds_per_call(steps[i], starts[i][j], args.iters))
        print(f"round {r + 1} of {args.rounds}: " + ", ".join(
            f"{name} {batches[0] * n / best[i][0]:,.0f}" for i, name in enumerate(names)) +
            f" physics steps/s at batch {batches[0]} (best so far)", flush=True)
    for row, sec in zip(results, best):
        row["steps_per_s"] = {b: b * n / t for b, t in zip(batches, sec)}

    print(f"chaos floor (base, the kick larger by 1e-6): kicked vs base max {floor['max_mm']:.2f} mm, mean "
          f"{floor['mean_mm']:.3f} mm: differences near it are rounding amplified by contacts, not a change of model")
    base = results[0]["steps_per_s"]
    head = " | ".join(f"batch {b}: steps/s (x base)" for b in batches)
    print(f"\n| variant | {head} | rest drift, mm | kicked vs base, max / mean mm |")
    print("|---|" + "---:|" * len(batches) + "---:|---:|")
    for r in results:
        cells = " | ".join(f"{r['steps_per_s'][b]:,.0f} ({r['steps_per_s'][b] / base[b]:.2f})" for b in batches)
        print(f"| {r['variant']} | {cells} | {r['rest_drift_mm']:.2f} | "
              f"{r['kicked_max_mm']:.2f} / {r['kicked_mean_mm']:.3f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(device=jax.devices()[0].device_kind, domain=args.domain, sim_steps=calls * n,
                           kick=args.kick, chaos_floor=floor, results=results), f, indent=1)


if __name__ == "__main__":
    main()
