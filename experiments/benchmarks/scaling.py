"""Scaling of the sharded EMAC+ step over the devices of one host (issue #9): weak and strong scaling.

    python experiments/benchmarks/scaling.py                      # every visible device (2, 4, 8 GPUs: NCCL)
    XLA_FLAGS=--xla_force_host_platform_device_count=8 JAX_PLATFORMS=cpu \
        python experiments/benchmarks/scaling.py --quick          # the same code path on 8 fake CPU devices

The sharded program is `jax.vmap(step)` of `train.emac.make_emac` over members (seeds, sweep settings) with the
member axis on the mesh's data axis (`train.sharding`): each device runs its share of the members; members never
communicate, so the run of each member must equal its one-device run. The script checks that (discrete metrics
equal, the trained projection within 1e-4) for every device count before it reports a time.

- strong scaling: a fixed global number of members (`--per-device` x the largest device count) over 1, 2, 4, ...
  devices; efficiency = t(1 device) / (n x t(n devices));
- weak scaling: `--per-device` members on each of n devices; efficiency = t(1 device) / t(n devices).

Fake CPU devices share this machine's cores, so their times show the code path, not a speed-up. Models are
randomly initialised: this measures speed and equality, not learning. Prints figures; not a test.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from core import print_table  # noqa: E402

from emac_jax.testing import DISCRETE_METRICS, SETTINGS, tiny_emac  # noqa: E402
from emac_jax.train import sharding  # noqa: E402
from emac_jax.train.emac import make_emac  # noqa: E402

MAX_MEMBERS = 1024


def device_counts(n_max: int, quick: bool) -> list[int]:
    counts = [n for n in (1, 2, 4, 8, 16) if n <= n_max]
    if n_max not in counts:
        counts.append(n_max)
    return [counts[0], counts[-1]] if quick and len(counts) > 2 else counts


def run_members(init, step, n_dev: int, members: int, iters: int):
    """(compile + first-iteration s, median s/iteration, host copy of (states, metrics) after the first iteration)."""
    mesh = sharding.data_mesh(jax.devices()[:n_dev])
    # member i has the same seed and key in every run (one split of MAX_MEMBERS, sliced)
    seeds = jax.random.split(jax.random.key(11), MAX_MEMBERS)[:members]
    keys = jax.random.split(jax.random.key(12), MAX_MEMBERS)[:members]
    states = sharding.shard_leading(jax.jit(jax.vmap(init))(seeds), mesh)
    many = sharding.jit_sharded(jax.vmap(step), mesh, leading_axes=2)
    t = time.perf_counter()
    states, metrics = jax.block_until_ready(many(states, sharding.shard_leading(keys, mesh)))
    first = time.perf_counter() - t
    after_one = jax.device_get((states.vlm.trainable, metrics))
    times = []
    for i in range(iters):
        k = sharding.shard_leading(jax.vmap(lambda k: jax.random.fold_in(k, i + 1))(keys), mesh)
        t = time.perf_counter()
        states, metrics = jax.block_until_ready(many(states, k))
        times.append(time.perf_counter() - t)
    return first, float(np.median(times)), after_one


def max_difference(ref, got, members: int) -> float:
    """Largest |projection difference| of the first `members` members; raises on a discrete metric mismatch."""
    (p_ref, m_ref), (p_got, m_got) = ref, got
    for k in DISCRETE_METRICS:
        a, b = np.asarray(m_ref[k])[:members], np.asarray(m_got[k])
        if not np.array_equal(a, b):
            raise SystemExit(f"scaling: metric {k} differs from the one-device run: {a} vs {b}")
    worst = 0.0
    for a, b in zip(jax.tree.leaves(p_ref), jax.tree.leaves(p_got)):
        a, b = np.asarray(a)[:members], np.asarray(b)
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
        worst = max(worst, float(np.max(np.abs(a - b))) if a.size else 0.0)
    return worst


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--setting", default="quick", choices=sorted(SETTINGS), help="emac_jax.testing setting")
    ap.add_argument("--per-device", type=int, default=2, help="members (seeds) per device")
    ap.add_argument("--iters", type=int, default=3, help="timed iterations after the first")
    ap.add_argument("--quick", action="store_true", help="only 1 device and all devices; the tiny setting")
    ap.add_argument("--json", default="")
    args = ap.parse_args(argv)
    setting = "tiny" if args.quick and args.setting == "quick" else args.setting
    cfg, env, kw = tiny_emac(setting, iterations=8, buffer_capacity=64)
    init, step = make_emac(cfg, env, **kw)
    devices = jax.devices()
    counts = device_counts(len(devices), args.quick)
    glob = args.per_device * counts[-1]
    print(f"devices: {len(devices)} x {devices[0].device_kind} ({jax.default_backend()}); setting {setting} "
          f"({SETTINGS[setting]['num_envs']} envs x {SETTINGS[setting]['horizon']} skills per member); "
          f"device counts {counts}; strong scaling over {glob} members, weak {args.per_device} per device", flush=True)

    rows, ref = [], None
    for mode in ("strong", "weak"):
        for n in counts:
            members = glob if mode == "strong" else args.per_device * n
            if mode == "weak" and n == counts[-1]:
                rows.append({**next(r for r in rows if r["mode"] == "strong" and r["devices"] == n), "mode": "weak"})
                continue
            first, sec, out = run_members(init, step, n, members, args.iters)
            if ref is None:  # strong scaling on one device: every member of every later run is compared to it
                ref = out
            diff = max_difference(ref, out, members)
            rows.append(dict(mode=mode, devices=n, members=members, first_call_s=round(first, 2),
                             s_per_iteration=round(sec, 4), members_per_s=round(members / sec, 2),
                             max_diff_vs_one_device=float(f"{diff:.3g}")))
            print(json.dumps(rows[-1]), flush=True)
    for mode in ("strong", "weak"):
        base = next(r for r in rows if r["mode"] == mode and r["devices"] == counts[0])
        for r in rows:
            if r["mode"] == mode:
                scale = r["devices"] / counts[0] if mode == "strong" else 1.0
                r["efficiency"] = round(base["s_per_iteration"] / (scale * r["s_per_iteration"]), 3)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(device=devices[0].device_kind, backend=jax.default_backend(), setting=setting,
                           rows=rows), f, indent=1)
    print_table(rows, ["mode", "devices", "members", "s_per_iteration", "members_per_s", "efficiency",
                       "max_diff_vs_one_device", "first_call_s"])


if __name__ == "__main__":
    main()
