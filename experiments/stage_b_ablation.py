"""Why does the pretrain command's stage B not teach the VLM to see? Its own stage B, one part changed at a time.

    python experiments/stage_b_ablation.py --lm runs/base/expert --settings 0,1000 --vqa-steps 4000   # a GPU
    python experiments/stage_b_ablation.py --preset cpu --settings 0,60 --vqa-steps 100 --held 32       # smoke

Each setting `caption steps [: lm]` builds pi_ref's vision side the way `experiments.pretrain` does
(`pipeline.build_vision`'s stage B: `stages.build_stage_b` for that many caption steps, none for 0, then
`pipeline.vqa_tuning` on fresh scenes) over a frozen LM: `lm` = "base" (the default) the expert LM of `--lm` (a
`hub.save_params` folder, e.g. a pretrain run's `base/expert`), "a" this preset's stage A built in `--workdir`.
Every setting starts from the same vision init and trains `--vqa-steps` of the preset's VQA batch; it is scored on
`--held` held-out scenes x 4 questions in distribution and out of it (other keys than training's). Prints a row per
setting; `--out` writes them as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="gpu")
    p.add_argument("--settings", default="0,1000", help="comma-separated `caption_steps[:lm]`, lm in base|a")
    p.add_argument("--vqa-steps", type=int, default=4000)
    p.add_argument("--lm", default="", help="a hub.save_params folder of the expert LM (needed by lm=base)")
    p.add_argument("--held", type=int, default=256, help="held-out scenes per distribution (4 questions each)")
    p.add_argument("--workdir", default="runs/stage_b_ablation")
    p.add_argument("--out", default="")
    a = p.parse_args(argv)

    from emac_jax.agents import vqa
    from emac_jax.experiments import pipeline
    from emac_jax.experiments.base_models import template
    from emac_jax.experiments.configs import pretrain
    from emac_jax.hub import load_params
    from emac_jax.nn import init_vlm
    from emac_jax.train import stages

    c = pretrain.get_config(a.preset)
    c.stage_b.vqa_steps = a.vqa_steps
    envs = pipeline.make_envs(c)
    models = pipeline.build_models(c, envs)
    lms = {}

    def frozen_lm(which):
        if which not in lms:
            if which == "base":
                if not a.lm:
                    raise SystemExit("stage_b_ablation: lm=base needs --lm DIR (a saved expert LM).")
                lms[which] = load_params(a.lm, template(models, "expert"))
            elif which == "a":
                lms[which] = pipeline.build_lms(c, envs, models, a.workdir)[1]
            else:
                raise SystemExit(f"stage_b_ablation: lm={which!r}; valid: base, a.")
        return lms[which]

    space, fams = envs.world.space, vqa.DOMAIN_FAMILIES["tamp"]
    def scorer(senv):
        return jax.jit(lambda prm, k: vqa.vqa_accuracy(models.vlm, prm, space, senv, k, num_scenes=a.held,
                                                       per_scene=4, families=fams))

    score = {"id": scorer(envs.train), "ood": scorer(envs.ood)}
    out = {"args": vars(a), "device": str(jax.devices()[0].device_kind), "rows": []}
    for setting in a.settings.split(","):
        steps, *rest = setting.split(":")
        steps, which = int(steps), (rest[0] if rest else "base")
        _, params = init_vlm(models.vlm_config, jax.random.key(c.seed + 3))
        params = stages.with_lm_params(params, frozen_lm(which))
        wd = os.path.join(a.workdir, f"cap{steps}_{which}_vqa{a.vqa_steps}")
        t0 = time.perf_counter()
        cap = {}
        if steps:
            b = c.stage_b
            sb = stages.build_stage_b(envs.train, models.vlm, params, envs.spec,
                                      stages.stage_b_config(steps=steps, batch_size=b.batch_size,
                                                            num_envs=b.num_envs, num_steps=b.num_steps,
                                                            learning_rate=b.learning_rate,
                                                            warmup_steps=steps // 10, seed=c.seed),
                                      os.path.join(wd, "stages"), progress=False)
            params, cap = sb.params, {"caption_loss": round(sb.metrics["caption_loss"], 4)}
        params, m = pipeline.vqa_tuning(c, envs, models, params, wd)
        row = {"setting": setting, "lm": which, "caption_steps": steps, "vqa_steps": a.vqa_steps, **cap,
               "vqa_loss": round(float(m.get("loss", float("nan"))), 4), "time_s": round(time.perf_counter() - t0, 1)}
        for d, k in (("id", 999), ("ood", 998)):
            row[d] = {f: round(100 * float(v), 1) for f, v in score[d](params, jax.random.key(k)).items()}
        out["rows"].append(row)
        print(json.dumps(row), flush=True)
        if a.out:
            with open(a.out, "w") as f:
                json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
