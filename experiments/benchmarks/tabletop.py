"""Benchmark of the MJX tabletop environments (prints figures; not a timed test).

    python experiments/benchmarks/tabletop.py --quick          # this CPU, < 5 min
    python experiments/benchmarks/tabletop.py --batch 8192     # a GPU
    python experiments/benchmarks/tabletop.py --batch 8192 --impl warp   # MJX on MuJoCo Warp (needs warp-lang)

Figures: physics steps/s of the env's `step` against raw `mjx.step` on the same scene and batch (overhead
ratio = env / raw), skill steps/s of the skill env, camera frames/s, the scripted experts' task success
(TAMP p1/p2; push and manipulation without --quick) and the camera's segmentation IoU against MuJoCo's
renderer (when an OpenGL backend, e.g. MUJOCO_GL=osmesa, is available).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "osmesa")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import mjx  # noqa: E402

from emac_jax.envs import tabletop  # noqa: E402
from emac_jax.envs.tabletop import camera, experts, layout  # noqa: E402
from emac_jax.envs.tabletop.env import WARP_CONTACTS_PER_SCENE  # noqa: E402


def seconds_per_call(fn, x, iters):
    """Seconds per call of `fn`, chained `iters` times after one untimed call from `x` (which compiles it)."""
    y = fn(x)
    jax.block_until_ready(y)
    t = time.perf_counter()
    for _ in range(iters):
        y = fn(y)
    jax.block_until_ready(y)
    return (time.perf_counter() - t) / iters


def impl_config(impl: str, batch: int) -> dict:
    """Env config keys for MJX implementation `impl` at `batch` vmapped scenes (Warp's contact buffer is shared by
    the batch: `WARP_CONTACTS_PER_SCENE` contacts per scene)."""
    return dict(impl="warp", naconmax=WARP_CONTACTS_PER_SCENE * batch) if impl == "warp" else {}


def physics_rate(domain: str, batch: int, iters: int, impl: str = "jax"):
    env = tabletop.make(domain, **impl_config(impl, batch))
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    state = jax.jit(jax.vmap(env.reset))(keys)
    act = jnp.zeros((batch, 4))
    env_step = jax.jit(jax.vmap(env.step))
    n = env.config.n_substeps
    model = env.mjx_model

    def raw(d):
        return jax.lax.scan(lambda d, _: (mjx.step(model, d), None), d, None, length=n)[0]

    raw_step = jax.jit(jax.vmap(raw))
    # Alternate the two and keep the best of 3 rounds each (the machine may be shared).
    dt_env = dt_raw = float("inf")
    for _ in range(3):
        dt_env = min(dt_env, seconds_per_call(lambda s: env_step(s, act), state, iters))
        dt_raw = min(dt_raw, seconds_per_call(raw_step, state.pipeline_state, iters))
    env_rate, raw_rate = batch * n / dt_env, batch * n / dt_raw
    print(f"[{domain}] {impl}, batch {batch}: env {env_rate:,.0f} physics steps/s, raw mjx.step {raw_rate:,.0f}/s, "
          f"overhead ratio {env_rate / raw_rate:.2f}", flush=True)
    return env, state


def camera_rate(env, state, batch: int, size: int, iters: int):
    cam = camera.make_camera(env.mj_model, "main", size)
    d = state.pipeline_state
    f = jax.jit(jax.vmap(lambda p, m, cp, cm: camera.render(cam, p, m, cp, cm)))
    args = (d.geom_xpos, d.geom_xmat, d.cam_xpos, d.cam_xmat)
    jax.block_until_ready(f(*args))
    t = time.perf_counter()
    for _ in range(iters):
        out = f(*args)
    jax.block_until_ready(out)
    rate = batch * iters / (time.perf_counter() - t)
    print(f"[camera] {size}x{size}, batch {batch}: {rate:,.0f} frames/s (RGB + depth + segmentation)")


def skill_and_expert(domain: str, batch: int, episodes_rounds: int, impl: str = "jax"):
    senv = tabletop.make_skill_env(domain, **impl_config(impl, batch))
    reset, step = jax.jit(jax.vmap(senv.reset)), jax.jit(jax.vmap(senv.step))
    policy = jax.jit(jax.vmap(lambda s: experts.expert_action(senv, s)))
    s = reset(jax.random.split(jax.random.PRNGKey(1), batch))
    a = policy(s)
    jax.block_until_ready(step(s, a))
    t = time.perf_counter()
    jax.block_until_ready(step(s, a))
    dt = time.perf_counter() - t
    print(f"[{domain}] skill env ({impl}), batch {batch}: {batch / dt:,.1f} skill steps/s "
          f"({senv.config.skill.settle + 96} control steps x {senv.config.n_substeps} physics steps each)")
    fam_all, won_all = [], []
    for r in range(episodes_rounds):
        s = reset(jax.random.split(jax.random.PRNGKey(100 + r), batch))
        won = np.zeros(batch, bool)
        for _ in range(senv.config.max_skill_steps):
            live = np.asarray(s.done) == 0
            if not live.any():
                break
            s = step(s, policy(s))
            won |= live & np.asarray(s.info["task_success"])
        fam_all.append(np.asarray(senv.tasks.rows)[np.asarray(s.info["task"]), 0])
        won_all.append(won)
    fam, won = np.concatenate(fam_all), np.concatenate(won_all)
    names = {"tamp": ("p1", "p2"), "push": ("task1", "task2", "task3"), "manipulation": ("skill",)}[domain]
    parts = [f"{nm} {won[fam == k].mean() * 100:.1f}% of {np.sum(fam == k)}" for k, nm in enumerate(names)
             if np.sum(fam == k)]
    print(f"[{domain}] scripted expert success: " + ", ".join(parts))


def segmentation_iou(scenes: int, size: int):
    spec = tabletop.domains.scene_spec("manipulation")
    model, info = tabletop.scene.build_scene(spec)
    cfg = tabletop.default_config("manipulation")
    try:
        r = mujoco.Renderer(model, size, size)
    except Exception as e:  # noqa: BLE001
        print(f"[camera] IoU skipped: MuJoCo renderer unavailable ({e})")
        return
    r.enable_segmentation_rendering()
    cam = camera.make_camera(model, "main", size)
    f = jax.jit(lambda p, m, cp, cm: camera.render(cam, p, m.reshape(-1, 3, 3), cp, cm.reshape(-1, 3, 3)))
    sample = jax.jit(lambda k: layout.sample_layout(k, jnp.asarray(model.qpos0), info, cfg))
    ious, agree = [], []
    for k in range(scenes):
        qpos, bowl, _ = sample(jax.random.PRNGKey(k))
        d = mujoco.MjData(model)
        d.qpos[:] = np.asarray(qpos)
        d.mocap_pos[info.bowl_mocap] = np.asarray(bowl)
        mujoco.mj_forward(model, d)
        r.update_scene(d, camera="main")
        ref = r.render()[..., 0]
        seg = np.asarray(f(d.geom_xpos, d.geom_xmat, d.cam_xpos, d.cam_xmat)[2])
        agree.append(np.mean(seg == ref))
        for g in np.unique(ref):
            if g >= 0 and np.sum(ref == g) >= 20:
                ious.append(np.sum((seg == g) & (ref == g)) / np.sum((seg == g) | (ref == g)))
    r.close()
    print(f"[camera] segmentation vs mujoco.Renderer, {scenes} scenes at {size}px: mean per-geom IoU "
          f"{np.mean(ious):.4f} (min {np.min(ious):.4f}), pixel agreement {np.mean(agree):.4f}")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true", help="small batches, TAMP only; < 5 min on a CPU")
    p.add_argument("--batch", type=int, default=None, help="physics and camera batch")
    p.add_argument("--skill-batch", type=int, default=None)
    p.add_argument("--rounds", type=int, default=None, help="expert rounds of skill-batch episodes")
    p.add_argument("--domains", default=None, help="comma list for the skill/expert figures")
    p.add_argument("--no-iou", action="store_true")
    p.add_argument("--impl", default="jax", choices=("jax", "warp"),
                   help="MJX's implementation for the physics, skill and expert figures (warp needs warp-lang)")
    args = p.parse_args()
    if args.impl == "warp":
        try:
            import warp
        except ImportError:
            p.error("--impl warp runs MJX on MuJoCo Warp, which needs NVIDIA's warp-lang: pip install -e '.[warp]'")
        warp.config.quiet = True  # no line per loaded kernel
    batch = args.batch or (64 if args.quick else 1024)
    sbatch = args.skill_batch or (16 if args.quick else 256)
    rounds = args.rounds or (1 if args.quick else 4)
    domains = (args.domains or ("tamp" if args.quick else "tamp,push,manipulation")).split(",")
    print(f"devices: {jax.devices()}", flush=True)
    env, state = physics_rate("tamp", batch, 5 if args.quick else 20, args.impl)
    camera_rate(env, state, batch, 64, 3 if args.quick else 20)
    if not args.quick:
        camera_rate(env, state, max(batch // 8, 1), 224, 5)
        for dom in ("push", "manipulation"):
            physics_rate(dom, batch, 10, args.impl)
    if not args.no_iou:
        segmentation_iou(5 if args.quick else 20, 96)
    for dom in domains:
        skill_and_expert(dom, sbatch, rounds, args.impl)


if __name__ == "__main__":
    main()
