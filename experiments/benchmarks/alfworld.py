"""Steps per second of the ALFWorld twin over batch sizes, and of the real engine on the same games.

    ALFWORLD_DATA=/path/to/alfworld python experiments/benchmarks/alfworld.py [--quick]

Three twin modes, each a jitted `lax.scan` of vmapped steps with random admissible commands:
  symbolic  - rules and admissible mask (engine.symbolic_step);
  text      - plus the observation's text tokens (env.step without pixels);
  image     - plus the 64x64 egocentric image (env.step).
The real engine (textworld PddlEnv + AlfredDemangler, needs the `conformance` extra) plays random admissible
commands on the same games. The last line is `ratio_vs_textworld: <twin text-mode best steps/s / real steps/s>`.
`--quick` finishes in under 5 minutes on a 2-core CPU. On a CPU the batch is split over one XLA host device per
core (`--host-devices`, default every core the process may use; 1 for one device). Prints figures; not a test.
"""

from __future__ import annotations

import argparse
import os
import random
import sys
import time

# This file is named alfworld.py: keep its folder off sys.path so `import alfworld` finds the real package.
sys.path = [p for p in sys.path if os.path.abspath(p or ".") != os.path.dirname(os.path.abspath(__file__))]


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--data", default=os.environ.get("ALFWORLD_DATA"))
    ap.add_argument("--batches", default="", help="comma-separated batch sizes (default per --quick)")
    ap.add_argument("--modes", default="symbolic,text,image",
                    help="comma-separated twin modes to time (symbolic, text, image); the ratio needs text")
    ap.add_argument("--host-devices", type=int, default=_cores(),
                    help="CPU runs: split the batch over this many XLA host devices, one per core (default: every "
                         "core; 1 runs one device)")
    return ap


# XLA reads its host device count when jax starts: parse --host-devices before importing it.
if __name__ == "__main__" and os.environ.get("JAX_PLATFORMS", "cpu") == "cpu":
    _n_host = _parser().parse_known_args()[0].host_devices
    if _n_host > 1:
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                   f" --xla_force_host_platform_device_count={_n_host}").strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402


def _games(root, n):
    from emac_jax.envs.alfworld import filtered_games
    return filtered_games(root, "valid_seen")[:n]


def _make_run(games, mode, n_steps):
    """jit(vmap(run one env for n_steps)) over the engine's pure functions (no Brax needed)."""
    from emac_jax.envs.alfworld.commands import Layout, admissible_mask
    from emac_jax.envs.alfworld.engine import game_step, init_game, symbolic_step
    from emac_jax.envs.alfworld.render import render_image

    layout, spec, size = Layout(games.limits), games.text, games.limits.image_size

    a_bits = max(1, int(np.ceil(np.log2(layout.num_actions))))
    hi_mask = np.uint32((0xFFFFFFFF << a_bits) & 0xFFFFFFFF)

    def sample(key, adm):
        """A uniformly random admissible id, cheaply: every id gets a hashed 32-bit draw (murmur3's finaliser of
        its index mixed with the step's key), its low bits replaced by the id, and the largest among the
        admissible ids wins (uniform up to ties in the high bits, of probability ~n^2 / 2^(33 - a_bits) among n
        admissible ids). One elementwise pass and one max over the A ids: no prefix sum, no threefry in the loop."""
        k = jax.random.key_data(key).astype(jnp.uint32).reshape(-1)
        h = jnp.arange(adm.shape[0], dtype=jnp.uint32) * np.uint32(0x9E3779B9) ^ k[0]
        h = (h ^ (h >> 16)) * np.uint32(0x85EBCA6B)
        h = (h ^ (h >> 13) ^ k[-1]) * np.uint32(0xC2B2AE35)
        h = h ^ (h >> 16)
        draw = (h & hi_mask) | jnp.arange(adm.shape[0], dtype=jnp.uint32)
        return (jnp.max(jnp.where(adm, draw, 0)) & ~hi_mask).astype(jnp.int32)

    def one(scene, key):
        gs = init_game(scene)
        adm = admissible_mask(scene, gs, layout)

        def body(c, k):
            gs, adm, acc = c
            a = sample(k, adm)
            if mode == "symbolic":
                gs, adm, _ = symbolic_step(scene, gs, a, layout, adm=adm)
                return (gs, adm, acc + gs.won), None
            gs, text, n, adm, _ = game_step(scene, gs, a, spec, layout, adm=adm)
            acc = acc + n + jnp.sum(text)  # consume every token (no dead-code elimination)
            if mode == "image":
                acc = acc + jnp.sum(render_image(scene, gs, size=size).astype(jnp.int32))
            return (gs, adm, acc), None
        (gs, _, acc), _ = jax.lax.scan(body, (gs, adm, jnp.int32(0)), jax.random.split(key, n_steps))
        return acc

    return jax.jit(jax.vmap(one))


def bench_twin(games, mode, batch, n_steps, repeats=5, budget_s=10.0):
    """Steps/s of `batch` envs (best of `repeats` timed runs, this machine's timings being noisy, or of 2 once the
    runs took `budget_s`), the batch split over the local devices (on a CPU: its cores, see --host-devices)."""
    idx = jnp.arange(batch) % len(games)
    scenes = jax.tree.map(lambda x: x[idx], games.scenes)
    run = _make_run(games, mode, n_steps)
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    devices = jax.local_devices()
    if len(devices) > 1 and batch % len(devices) == 0:
        sharding = jax.sharding.NamedSharding(jax.sharding.Mesh(np.asarray(devices), ("batch",)),
                                              jax.sharding.PartitionSpec("batch"))
        scenes, keys = jax.device_put((scenes, keys), sharding)
    jax.block_until_ready(run(scenes, keys))  # compile
    best, spent, n = float("inf"), 0.0, 0
    while n < repeats and (n < 2 or spent < budget_s):  # slow configurations stop after 2 runs
        t = time.perf_counter()
        jax.block_until_ready(run(scenes, keys))
        dt = time.perf_counter() - t
        best, spent, n = min(best, dt), spent + dt, n + 1
    return batch * n_steps / best


def bench_real(paths, n_steps):
    from emac_jax.envs.alfworld.conformance import RealEngine
    rng = random.Random(0)
    steps, spent, loads = 0, 0.0, []
    for p in paths:
        t = time.perf_counter()
        eng = RealEngine(p)
        _, adm, _ = eng.reset()
        loads.append(time.perf_counter() - t)
        t = time.perf_counter()
        for _ in range(n_steps):
            _, adm, _, done = eng.step(rng.choice(adm))
            steps += 1
            if done:
                break
        spent += time.perf_counter() - t
        eng.close()
    return steps / spent, float(np.mean(loads))


def main(argv=None):
    args = _parser().parse_args(argv)
    if not args.data:
        sys.exit("set ALFWORLD_DATA (the folder holding json_2.1.1/) or pass --data")
    from emac_jax.envs.alfworld import load_games
    from emac_jax.envs.alfworld.conformance import real_engine_available

    paths = _games(args.data, 64)
    games = load_games(paths)
    batches = [int(b) for b in args.batches.split(",")] if args.batches else (
        [1, 64, 256, 1024, 8192] if args.quick else [1, 16, 64, 256, 1024, 4096, 8192])
    n_steps = 20 if args.quick else 50
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}) x {len(jax.local_devices())}, "
          f"games: {len(paths)}, steps per run: {n_steps}")
    best = {}
    modes = [m for m in args.modes.split(",") if m]
    unknown = sorted(set(modes) - {"symbolic", "text", "image"})
    if unknown:
        sys.exit(f"--modes: unknown mode(s) {unknown}; choose from symbolic, text, image")
    for mode in modes:
        for b in batches:
            if args.quick and mode == "image" and b > 1024:
                continue
            sps = bench_twin(games, mode, b, n_steps)
            best[mode] = max(best.get(mode, 0.0), sps)
            print(f"twin {mode:8s} batch {b:6d}: {sps:12.0f} steps/s", flush=True)
    if "text" not in best:
        print("ratio_vs_textworld: not measured (--modes has no text)")
    elif real_engine_available():
        real_sps, load_s = bench_real(paths[: 5 if args.quick else 10], 40 if args.quick else 100)
        print(f"real engine: {real_sps:.1f} steps/s (random admissible), {load_s:.2f} s per game load")
        print(f"ratio_vs_textworld: {best['text'] / real_sps:.0f}")
    else:
        print("real engine not importable (pip install 'emac_jax[conformance]'); using 16 steps/s "
              "(ALFWorld README's figure for this machine)")
        print(f"ratio_vs_textworld: {best['text'] / 16.0:.0f}")


if __name__ == "__main__":
    main()
