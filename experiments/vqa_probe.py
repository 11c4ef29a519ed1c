"""Can the VLM learn to see? Embodied VQA (TAMP q1-q4) trained on fresh scenes every step, scored on held-out scenes.

    python experiments/vqa_probe.py                                       # the CPU default's models, 300 steps
    python experiments/vqa_probe.py --settings small:64:vision,small:64:all --steps 3000 --seconds 150 --scenes 64

Each setting `vision preset : image size : trained part [: steps]` ("vision": ViT + Q-Former + projection, as stage B trains
today; "all": the VLM's LM too) starts from a fresh vision side over the stage-A LM of the CPU default (built, or
read from `--workdir`'s cache; `--lm DIR`: a saved expert LM instead, e.g. a pretrain run's `base/expert`), draws `--scenes` new scenes x 4 questions every step inside the jitted step (no
fixed pool to memorise; `--pool N` trains on N fixed scenes instead; `--save DIR` writes each trained VLM for
`--config.stage_b.init_from`), and is scored every `--every` steps on `--held`
held-out scenes x 4 questions in distribution (3-5 blocks) and out of it (6-8), and on the in-distribution
questions with a blank image ("blind": what the question's text alone answers). Prints the curve; `--out` writes it
as JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402


def run_setting(name, c, envs, lm_params, a):
    from emac_jax import optim
    from emac_jax.agents import vqa
    from emac_jax.experiments import pipeline
    from emac_jax.losses import token_cross_entropy
    from emac_jax.nn import VLM, get_preset, init_vlm
    from emac_jax.train import stages

    vision, size, part, *steps = name.split(":")
    size, steps = int(size), int(steps[0]) if steps else a.steps
    c.env.image_size = size
    e = dataclasses.replace(envs, train=pipeline.make_env(c, tuple(c.env.id_objects)),
                            ood=pipeline.make_env(c, tuple(c.env.ood_objects)))
    base = get_preset(vision, vit={"image_size": size})
    cfg = dataclasses.replace(base, lm=pipeline.build_models(c, e).vlm_config.lm)
    model = VLM(cfg)
    _, params = init_vlm(cfg, jax.random.key(3))
    params = stages.with_lm_params(params, lm_params)
    space, fams = e.world.space, vqa.DOMAIN_FAMILIES["tamp"]
    train, frozen = optim.partition(params, stages.TRAINABLE["vision"] if part == "vision" else ".*")
    tx = optim.adamw(a.lr, steps, steps // 20, weight_decay=0.0, clip_norm=1.0)
    opt = tx.init(train)
    pool = vqa.vqa_dataset(e.train, jax.random.key(21), a.pool, 4) if a.pool else None

    def batch(key):
        if pool is None:
            return vqa.vqa_batch(e.train, key, a.scenes, 4)
        return jax.tree.map(lambda x: x[jax.random.randint(key, (a.scenes,), 0, a.pool)], pool)

    @jax.jit
    def step(train, opt, key):
        ex, ok = vqa.vqa_examples(space, batch(key))
        mask = ex.response & ex.attention & ok[:, None]

        def loss_fn(t):
            logits = model.apply({"params": optim.combine(t, frozen)}, ex.image, ex.tokens, ex.attention)
            return token_cross_entropy(logits, ex.tokens, mask, shift=True)

        loss, g = jax.value_and_grad(loss_fn)(train)
        u, opt = tx.update(g, opt, train)
        return optax.apply_updates(train, u), opt, loss

    n = a.held
    held = {"id": jax.jit(lambda k: vqa.vqa_batch(e.train, k, n, 4))(jax.random.key(999)),
            "ood": jax.jit(lambda k: vqa.vqa_batch(e.ood, k, n, 4))(jax.random.key(998))}
    # the same in-distribution questions with a blank image: what the text alone answers (the priors to beat)
    held["blind"] = held["id"].replace(image=held["id"].image * 0)
    acc = jax.jit(lambda t, hb: vqa.batch_accuracy(model, optim.combine(t, frozen), space, hb, fams))

    def score(t):
        return {d: {k: round(100 * float(v), 1) for k, v in acc(t, hb).items()} for d, hb in held.items()}

    curve = [{"step": 0, "loss": None, **score(train)}]
    print(name, "trainable", sum(x.size for x in jax.tree.leaves(train)), curve[-1], flush=True)
    t0, losses = time.perf_counter(), []
    for i in range(steps):
        train, opt, loss = step(train, opt, jax.random.key(10_000 + i))
        losses.append(loss)
        last = i + 1 == steps or time.perf_counter() - t0 > a.seconds
        if (i + 1) % a.every == 0 or last:
            row = {"step": i + 1, "loss": round(float(np.mean(jax.device_get(losses[-a.every:]))), 4),
                   "time_s": round(time.perf_counter() - t0, 1), **score(train)}
            curve.append(row)
            print(name, row, flush=True)
        if last:
            break
    if a.save:
        from emac_jax.hub import save_params

        save_params(os.path.join(a.save, name.replace(":", "_")), optim.combine(train, frozen),
                    {"setting": name, "curve_last": curve[-1]})
    return curve


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--settings", default="tiny:32:vision")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--seconds", type=float, default=1e9, help="stop a setting after this long")
    p.add_argument("--scenes", type=int, default=16, help="scenes per step (4 questions each)")
    p.add_argument("--pool", type=int, default=0, help="0: fresh scenes every step; N: N fixed scenes")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--every", type=int, default=100)
    p.add_argument("--workdir", default="runs/rt1_tamp")
    p.add_argument("--held", type=int, default=128, help="held-out scenes per distribution (4 questions each)")
    p.add_argument("--save", default="", help="a folder: each setting's trained VLM params as safetensors")
    p.add_argument("--lm", default="", help="the frozen LM: '' = the CPU default's stage A (built in --workdir), or "
                   "a hub.save_params folder of the expert LM (e.g. a pretrain run's base/expert)")
    p.add_argument("--out", default="")
    a = p.parse_args(argv)
    from emac_jax.experiments import pipeline
    from emac_jax.experiments.configs import rt1_tamp

    c = rt1_tamp.get_config("cpu")
    c.base = "scratch"
    envs = pipeline.make_envs(c)
    models = pipeline.build_models(c, envs)
    if a.lm:
        from emac_jax.experiments.base_models import template
        from emac_jax.hub import load_params

        lm_params = load_params(a.lm, template(models, "expert"))
    else:
        _, lm_params, _ = pipeline.build_lms(c, envs, models, a.workdir)
    out = {"args": vars(a), "device": str(jax.devices()[0].device_kind), "settings": {}}
    for name in a.settings.split(","):
        out["settings"][name] = run_setting(name, c, envs, lm_params, a)
        if a.out:
            with open(a.out, "w") as f:
                json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
