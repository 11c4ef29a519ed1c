"""The tabletop camera of another commit against this one: frames/s of both and how many output elements differ.

    python experiments/benchmarks/camera_ab.py --rev 33db38e                       # this CPU: 64 px x 64, 224 px x 4
    python experiments/benchmarks/camera_ab.py --rev 33db38e --sizes 64:8192,224:1024 --ref-precision highest

`--rev` names any commit whose `emac_jax/envs/tabletop/camera.py` has the same API (`make_camera`, `render`); it
is read with `git show` and loaded beside the working tree's camera. Both render the same TAMP states (reset, then
`--steps` random end-effector actions), jitted and vmapped, best of 5 calls each. The counts compare this commit's
outputs (at JAX's default matmul precision, as the environments run) with the other's at `--ref-precision`
(`highest` gives the other camera full float32 on a GPU, whose default is TF32).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", ".."))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from emac_jax.envs.tabletop import camera, make  # noqa: E402


def load_camera(rev: str):
    """The camera module of commit `rev`, loaded under the name `camera_<rev>`."""
    root = os.path.join(os.path.dirname(__file__), "..", "..")
    try:
        src = subprocess.run(["git", "show", f"{rev}:emac_jax/envs/tabletop/camera.py"], cwd=root, check=True,
                             capture_output=True, text=True).stdout
    except subprocess.CalledProcessError as e:
        raise SystemExit(f"--rev {rev}: git show failed ({e.stderr.strip()}); pass a commit of this repository")
    path = os.path.join(tempfile.mkdtemp(), f"camera_{rev}.py")
    with open(path, "w") as f:
        f.write(src)
    name = f"camera_{rev}"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def states(env, batch: int, steps: int):
    st = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), batch))
    step = jax.jit(jax.vmap(env.step))
    for i in range(steps):
        st = step(st, jax.random.uniform(jax.random.PRNGKey(i + 1), (batch, 4), minval=-1, maxval=1))
    d = st.pipeline_state
    return d.geom_xpos, d.geom_xmat, d.cam_xpos, d.cam_xmat


def timed(mod, env, size: int, args, precision: str):
    cam = mod.make_camera(env.mj_model, "main", size)
    with jax.default_matmul_precision(precision):
        f = jax.jit(jax.vmap(lambda p, m, cp, cm: mod.render(cam, p, m, cp, cm)))
        out = jax.block_until_ready(f(*args))
        best = float("inf")
        for _ in range(5):
            t = time.perf_counter()
            out = jax.block_until_ready(f(*args))
            best = min(best, time.perf_counter() - t)
    return [np.asarray(x) for x in out], args[0].shape[0] / best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rev", required=True, help="the other commit (e.g. 33db38e, the camera before its rewrite)")
    ap.add_argument("--sizes", default="64:64,224:4", help="comma list of size:batch")
    ap.add_argument("--steps", type=int, default=5, help="random actions after reset (so the blocks move)")
    ap.add_argument("--ref-precision", default="default", choices=("default", "high", "highest"),
                    help="matmul precision for the other commit's camera")
    args = ap.parse_args(argv)
    other, env = load_camera(args.rev), make("tamp")
    print(f"device: {jax.devices()[0].device_kind}; {args.rev} at {args.ref_precision} precision against this "
          f"commit's camera at the default", flush=True)
    rows = []
    for item in args.sizes.split(","):
        try:
            size, batch = (int(x) for x in item.split(":"))
        except ValueError:
            raise SystemExit(f"--sizes: {item!r} is not size:batch (e.g. 64:8192)")
        a = states(env, batch, args.steps)
        ref, r_old = timed(other, env, size, a, args.ref_precision)
        out, r_new = timed(camera, env, size, a, "default")
        diff = [int((x != y).sum()) for x, y in zip(out, ref)]
        rows.append((size, batch, r_old, r_new, diff, ref[1].size))
        print(f"{size}x{size} batch {batch}: {args.rev} {r_old:,.0f} frames/s, this {r_new:,.0f} "
              f"({r_new / r_old:.1f}x); "
              f"differing rgb/depth/seg elements {diff[0]}/{diff[1]}/{diff[2]}", flush=True)
    print(f"| camera | batch | {args.rev}, frames/s | this commit, frames/s | speed-up | differing rgb / depth / seg |")
    print("|---|---:|---:|---:|---:|---|")
    for size, batch, r_old, r_new, diff, n in rows:
        print(f"| {size}x{size} | {batch} | {r_old:,.0f} | {r_new:,.0f} | {r_new / r_old:.1f}x | "
              f"{diff[0]} / {diff[1]} / {diff[2]} of {3 * n:,} / {n:,} / {n:,} |")


if __name__ == "__main__":
    main()
